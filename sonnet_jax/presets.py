"""The presets: a RunConfig and ExecConfig per model, and :func:`resolve`, which turns (preset, model,
overrides) into the (RunConfig, ExecConfig) a command runs.

``tiny`` for tests, ``quick`` for the demo, ``paper`` for the paper's text, ``reference`` for the
reference code as its job scripts ran it, ``reference-as-ran`` for that code with its hidden
behaviours (:data:`AS_RAN`), one :class:`Preset` each in :data:`PRESETS`: a RunConfig plus
per-model overrides (in the override syntax of :mod:`sonnet_jax.overrides`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from sonnet_jax.config import (
    ALL_MODELS,
    NEURAL_MODELS,
    ConfigError,
    DataConfig,
    ExecConfig,
    ModelConfig,
    RunConfig,
    TrainConfig,
    check_choice,
)
from sonnet_jax.overrides import apply_overrides


@dataclass(frozen=True)
class Preset:
    """A RunConfig and ExecConfig for every model, with per-model overrides (model name -> {key: value})."""

    run: RunConfig
    exec: ExecConfig
    per_model: dict = field(default_factory=dict)
    doc: str = ""


_TINY_MODEL = ModelConfig(w=1 / 16, gamma=4, tcn_filters=4, tcn_kernel=3, tcn_dilations=(1, 2))
# the linear baselines keep the paper's gamma at the small presets (their design matrix is scaled)
_LINEAR = {"model.gamma": 100}

# The quick SoNNETs train at lr 3e-3: at 1e-3 about half of the demo's SoNNET folds were still
# improving at a 20-epoch cap; at 3e-3 every fold stops early within 30 epochs (docs/demo.md). The
# TCNs keep lr 1e-3 (3e-3 did not shorten them); their slowest demo fold stops after 54 epochs.
_QUICK_SONNET = {"train.lr": 3e-3}

PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        RunConfig(
            DataConfig(fps=2.5, drop=("face",), synth="tiny"),
            _TINY_MODEL,
            TrainConfig(batch_size=16, max_epochs=3, patience=2),
        ),
        ExecConfig(eval_batch=64),
        per_model={"svm": _LINEAR, "logistic-sgd": _LINEAR},
        doc="tests: a few small sessions, tiny widths, 3 epochs",
    ),
    # XLA's CPU convolutions cost about the same for 1-16 channels and scale with the T x F map, so
    # the quick preset shrinks the map (2.5 fps: 15 frames; no face keypoints: 33 of 173 columns) as
    # well as the filters. Its training recipe is not the paper's: a 2-core box cannot afford 30
    # epochs of batch 128 at lr 1e-4; lr 1e-3 with class-balanced BCE and the output bias at the
    # training prior keeps the small models from collapsing to "always feed" (docs/models.md). Every
    # neural model trains at batch 32 with patience 4 and a 60-epoch cap, which early stopping on
    # validation loss ends every fold of the demo before.
    "quick": Preset(
        RunConfig(
            DataConfig(fps=2.5, drop=("face",), synth="quick"),
            ModelConfig(w=0.125, gamma=10, tcn_filters=16),
            TrainConfig(lr=1e-3, batch_size=32, max_epochs=60, patience=4, prior_bias=True, class_weight="balanced"),
        ),
        ExecConfig(eval_batch=256),
        per_model={
            "svm": _LINEAR,
            "logistic-sgd": _LINEAR,
            "triplet-sonnet": _QUICK_SONNET,
            "couplet-sonnet": _QUICK_SONNET,
        },
        doc="the demo: 2-core box, quick synthetic sessions, small widths",
    ),
    # The paper's text (section "Model Evaluation"): Adam lr 1e-4, batch 128, early stopping on
    # validation loss with patience 10, gamma 100, w = 2, 15 fps, L2 1e-4 on the SoNNET convs.
    "paper": Preset(
        RunConfig(DataConfig(fps=15.0), ModelConfig(), TrainConfig()),
        ExecConfig(eval_batch=256),
        doc="the paper's text",
    ),
    # The reference code as its job scripts ran it (empriselab/social-dining src/models/
    # interleaved_net.py, tcn_model.py, train_*.sbatch): Adam with ExponentialDecay(1e-3, 1000, 0.5)
    # (continuous), batch 128, patience 10 on validation loss, the checkpoint of the best validation
    # F1, seed 42, and no L2: every SoNNET conv and both hidden Dense layers carry an l2(l2_value)
    # regulariser, but PazNet's l2_value defaults to 0 and the call that builds it does not pass the
    # script's --l2_value (1e-4, used in file names only); the TCN has none (errata variant l2-arg:
    # what 1e-4 would have done).
    "reference": Preset(
        RunConfig(
            DataConfig(fps=15.0),
            ModelConfig(l2=0.0, l2_dense=True),
            TrainConfig(
                lr=1e-3,
                lr_schedule="exponential",
                lr_decay_steps=1000,
                lr_decay_rate=0.5,
                checkpoint_criterion="val_f1",
                seed=42,
            ),
        ),
        ExecConfig(eval_batch=256),
        doc="the reference code as run",
    ),
}

# The reference code's behaviours beyond its arguments (shared/reference/models.md), each a setting in
# its reference position: the TCN runs' (src/models/tcn_model.py) and the SoNNET runs'
# (src/models/interleaved_net.py) differ; the rest is Keras' own (val_loss, get_f1, Adam, --epoch).
AS_RAN = {
    "common": {
        "train.val_loss_l2": True,
        "train.checkpoint_f1": "batch-mean",
        "train.adam_eps": 1e-7,
        "train.max_epochs": 1000,
    },
    "tcn": {
        "train.validation": "test-session",
        "train.scaler_granularity": "frame-column",
        "train.scaler_fit": "all",
        "train.val_split": "reference",
    },
    "sonnet": {"data.bite_alignment": "reference", "train.val_split": "reference"},
    # the linear baselines (src/models/ml_models.py): a MinMaxScaler per (diner, frame, column) fitted
    # on all windows, the bite features once and raw, SGDClassifier's defaults (no validation share),
    # 30 fps windows (organize_data is called without the 15 fps flag): needs a 30 fps window cache
    "baseline": {
        "train.scale": "minmax",
        "train.scaler_fit": "all",
        "train.scale_bite": False,
        "model.gamma": 1,
        "model.svm_early_stopping": False,
        "data.fps": 30.0,
    },
}

# What each switch reproduces, in a few words (the report's one-line summary; README "Differences
# from the reference pipeline" has the long form with each behaviour's file).
AS_RAN_DOC = {
    "train.validation": "TCNs stopped and checkpointed on the test session",
    "train.scaler_granularity": "TCN scaler per (frame, column)",
    "train.scaler_fit": "scaler fitted on all windows (TCNs, linear baselines)",
    "train.val_split": "80/20 splits replayed from seed 42",
    "train.scale": "baselines min-max scaled",
    "train.scale_bite": "baselines' bite features unscaled",
    "model.gamma": "baselines' bite features once",
    "model.svm_early_stopping": "baselines without a validation share",
    "data.fps": "baselines at 30 fps",
    "data.bite_alignment": "SoNNETs given other windows' bite features",
    "train.val_loss_l2": "L2 in the validation loss (0 as run)",
    "train.checkpoint_f1": "batch-mean F1 checkpoint",
    "train.adam_eps": "Keras' Adam epsilon",
    "train.max_epochs": "1000-epoch cap",
}


def as_ran_settings(model: str) -> dict:
    """The switches that turn `model` at the reference preset into the reference code as it ran."""
    if model in ("svm", "logistic-sgd"):
        return dict(AS_RAN["baseline"])
    kind = "tcn" if "tcn" in model else ("sonnet" if "sonnet" in model else None)
    return {**AS_RAN["common"], **(AS_RAN[kind] if kind else {})} if model in NEURAL_MODELS else {}


_REF = PRESETS["reference"]
PRESETS["reference-as-ran"] = Preset(
    apply_overrides(_REF.run, _REF.exec, AS_RAN["common"])[0],
    _REF.exec,
    per_model={
        m: {k: v for k, v in as_ran_settings(m).items() if k not in AS_RAN["common"]}
        for m in NEURAL_MODELS + ("svm", "logistic-sgd")
    },
    doc="the reference code as it ran: `reference` plus its hidden test-session selection, bite slip, "
    "all-window per-frame TCN scaler, replayed 80/20 splits, batch-mean F1, Keras' Adam eps and epoch "
    "cap, and the baselines' all-window min-max scaler, raw bite features, SGD defaults and 30 fps",
)
PRESET_NAMES = tuple(PRESETS)


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose from {list(PRESETS)}")
    return PRESETS[name]


def resolve(preset: str, model: str, sets=()) -> tuple[RunConfig, ExecConfig]:
    """The (RunConfig, ExecConfig) of `model` at `preset` with overrides `sets` applied last."""
    p = get_preset(preset)
    check_choice("model", "name", model, ALL_MODELS)
    run = replace(p.run, model=replace(p.run.model, name=model))
    run, exe = apply_overrides(run, p.exec, p.per_model.get(model, {}))
    return apply_overrides(run, exe, sets)


def check_model_name(run: RunConfig, model: str) -> None:
    """ConfigError when ``model.name`` was overridden (``--set model.name``) to another model than the
    one the command was asked for (``--model``): that one would be trained under the asked model's
    name (runs and reports label it by ``--model``)."""
    if run.model.name != model:
        raise ConfigError(
            f"model.name={run.model.name!r} contradicts --model {model}: choose the model with --model, "
            "not with --set model.name"
        )
