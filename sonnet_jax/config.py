"""Every experiment setting as data: the sections of a run, their checks, and the run key.

A run is described by a :class:`RunConfig` of three frozen sections, and executed under an
:class:`ExecConfig`:

- ``data``  (:class:`DataConfig`): window frame rate, dropped feature groups, which sessions;
- ``model`` (:class:`ModelConfig`): the model and its hyperparameters;
- ``train`` (:class:`TrainConfig`): optimiser, schedule, batches, early stopping, splits, seed;
- ``exec``  (:class:`ExecConfig`): how the work is laid out on this machine (folds batched or one
  after another, fold chunk, memory budget, epoch driver, convolution implementation and
  precision, evaluation batch, checkpoint interval). Not part of a run's identity: a run resumes,
  and a sweep point is the same point, under any ExecConfig.

The RunConfig is the identity of a run (``run_key``): ``config.json`` records it, resume compares
it, a sweep point is named by it and an exported bundle carries it. Fields a model does not read
(an SVM's learning rate, always feed's everything) are reset to their defaults by
:meth:`RunConfig.canonical`, so two configs that train the same thing have the same key. Values
from TOML, JSON or the command line are parsed by the field's type (:func:`coerce`: tuples from
comma-separated text; non-finite numbers are refused).

The presets are :mod:`sonnet_jax.presets`; the ``KEY=VALUE`` override syntax is
:mod:`sonnet_jax.overrides`. Pure Python (no JAX): the robot runtime validates a bundle's model
config with :class:`ModelConfig` itself.

Adding a hyperparameter = one field (with its doc comment) in one dataclass below; the CLI, sweep
files, config.json and the run key pick it up. The trainer or data path that reads it is the only
other place to touch.
"""

from __future__ import annotations

import hashlib
import json
import math
import typing
from dataclasses import dataclass, field, fields, replace
from typing import Any

from sonnet_jax.arch import MODEL_NAMES as NEURAL_MODELS
from sonnet_jax.ops import IMPLS, PRECISIONS
from sonnet_jax.spec import DROPPABLE

BASELINE_MODELS = ("svm", "logistic-sgd", "always-feed")
ALL_MODELS = NEURAL_MODELS + BASELINE_MODELS
MAX_W = 64.0  # the largest SoNNET filter scale model.w (the bundle runtime accepts the same range)
CRITERIA = ("val_loss", "val_f1")
REMAT_MODES = ("auto", "off", "conv", "full")


class ConfigError(ValueError):
    """A bad setting: the message names the key and what is allowed."""


def _finite(section: str, **values: float) -> None:
    for k, v in values.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{section}.{k} must be a finite number, got {v!r}")


def check_choice(section: str, key: str, v: str, allowed) -> None:
    if v not in allowed:
        raise ConfigError(f"{section}.{key} must be one of {list(allowed)}, got {v!r}")


# ---------------------------------------------------------------------------------------------------
# the sections
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DataConfig:
    fps: float = 15.0  # window frame rate (6 s windows: 90 frames at 15 fps)
    drop: tuple[str, ...] = ()  # feature groups left out (speaking, gaze, body_face, bite, face)
    synth: str = "paper"  # synthetic generator preset when the data source is "synth"
    synth_seed: int = 0  # synthetic generator seed
    test_sessions: tuple[str, ...] = ()  # only these LOSO folds (empty: one fold per session)
    exclude_sessions: tuple[str, ...] = ()  # sessions left out of the run entirely
    # "aligned": every window gets its own bite features. "reference": the reference's index slip
    # (src/models/interleaved_net.py, the fold's train/val split): the bite array of all windows, in
    # the reference's order (all positives, then all negatives), indexed with fold-relative indices,
    # so the k-th training/validation window of a fold gets the bite features of the k-th window
    # overall; test windows keep their own (sonnet_jax/data/windows.py: reference_bite_source)
    bite_alignment: str = "aligned"  # "aligned" | "reference" (the SoNNET runs' bite slip, see above)

    def __post_init__(self):
        _finite("data", fps=self.fps)
        if self.fps <= 0:
            raise ConfigError(f"data.fps must be > 0, got {self.fps}")
        object.__setattr__(self, "drop", tuple(sorted(set(self.drop) - {"none", ""})))
        bad = sorted(set(self.drop) - set(DROPPABLE))
        if bad:
            raise ConfigError(f"data.drop: unknown feature group(s) {bad}; choose from {sorted(DROPPABLE)}")
        for key in ("test_sessions", "exclude_sessions"):
            ids = tuple(_session_id(s, f"data.{key}") for s in getattr(self, key))
            object.__setattr__(self, key, ids)
        if self.synth_seed < 0:
            raise ConfigError(f"data.synth_seed must be >= 0, got {self.synth_seed}")
        check_choice("data", "bite_alignment", self.bite_alignment, ("aligned", "reference"))


def _session_id(s, key: str) -> str:
    s = str(s).strip()
    if s.isdigit() and len(s) <= 2:
        return f"{int(s):02d}"
    raise ConfigError(f"{key}: session ids are 1-2 digit numbers like 09, got {s!r}")


@dataclass(frozen=True)
class ModelConfig:
    name: str = "triplet-sonnet"  # one of ALL_MODELS
    w: float = 2.0  # SoNNET filter scale: filters round(32w), round(16w), round(8w)
    gamma: int = 100  # bite-feature repeat (SoNNET, TCN, SVM, logistic SGD)
    bite_scale: tuple[float, ...] = (1.0, 1.0)  # multipliers on (time since last bite [s], bites) before the repeat
    bn_momentum: float = 0.99  # BN running-average momentum (Keras default)
    dropout: float = 0.05
    l2: float = 1e-4  # L2 factor on SoNNET conv kernels and biases (Keras l2: l2 * sum w^2; TCNs have none)
    l2_dense: bool = False  # also on the SoNNET's two hidden Dense layers (the reference code)
    tcn_filters: int = 50
    tcn_kernel: int = 7
    tcn_dilations: tuple[int, ...] = (1, 2, 4, 8)
    svm_alpha: float = 1e-4  # SGD regularisation of the linear baselines (scikit-learn alpha)
    # linear baselines: SGDClassifier's early stopping on a val_fraction share of the training windows;
    # false: SGDClassifier's default (no validation share, stop on the training loss), the reference's
    svm_early_stopping: bool = True  # linear baselines: SGD early stopping (false: sklearn's default, the reference's)

    def __post_init__(self):
        check_choice("model", "name", self.name, ALL_MODELS)
        _finite(
            "model", w=self.w, bn_momentum=self.bn_momentum, dropout=self.dropout, l2=self.l2, svm_alpha=self.svm_alpha
        )
        if self.w <= 0 or self.gamma < 0 or not (0.0 <= self.dropout < 1.0) or self.l2 < 0 or self.svm_alpha <= 0:
            raise ConfigError(
                f"model: need w > 0, gamma >= 0, 0 <= dropout < 1, l2 >= 0, svm_alpha > 0 "
                f"(got w={self.w}, gamma={self.gamma}, dropout={self.dropout}, l2={self.l2}, "
                f"svm_alpha={self.svm_alpha})"
            )
        if not 0.0 <= self.bn_momentum < 1.0:
            raise ConfigError(f"model.bn_momentum must be in [0, 1), got {self.bn_momentum}")
        if self.w > MAX_W:
            raise ConfigError(
                f"model.w must be in (0, {MAX_W:g}] (SoNNET filters round(32w), round(16w), round(8w): "
                f"{MAX_W:g} gives {round(32 * MAX_W)}/{round(16 * MAX_W)}/{round(8 * MAX_W)}), got {self.w:g}"
            )
        if self.tcn_filters < 1 or self.tcn_kernel < 1 or not self.tcn_dilations or min(self.tcn_dilations) < 1:
            raise ConfigError(
                f"model: TCN filters, kernel and dilations must be >= 1, got {self.tcn_filters}, "
                f"{self.tcn_kernel}, {self.tcn_dilations}"
            )
        object.__setattr__(self, "tcn_dilations", tuple(int(d) for d in self.tcn_dilations))
        bs = tuple(float(v) for v in self.bite_scale)
        if len(bs) != 2 or not all(math.isfinite(v) and v > 0 for v in bs):
            raise ConfigError(f"model.bite_scale must be two positive finite numbers, got {self.bite_scale!r}")
        object.__setattr__(self, "bite_scale", bs)

    @property
    def neural(self) -> bool:
        return self.name in NEURAL_MODELS


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-4  # Adam learning rate (the schedule's initial value)
    lr_schedule: str = "constant"  # "constant" | "exponential": lr * decay_rate ** (step / decay_steps)
    lr_decay_steps: int = 1000  # exponential schedule: steps per factor decay_rate (continuous)
    lr_decay_rate: float = 0.5
    batch_size: int = 128
    max_epochs: int = 200
    patience: int = 10  # epochs without improvement of `criterion` before a fold stops
    criterion: str = "val_loss"  # early stopping: "val_loss" (lower) | "val_f1" (higher)
    checkpoint_criterion: str = "val_loss"  # which epoch's parameters a fold keeps: "val_loss" | "val_f1"
    val_fraction: float = 0.2
    # validation windows: "random" (a val_fraction share of the training windows), "sessions" (whole
    # training sessions) or "reference": the reference's 80/20 splits replayed exactly (numpy's global
    # stream seeded with train.seed, one KFold(10, shuffle=True) over all windows, then per fold in
    # session order train_test_split(test_size=val_fraction) of the fold's windows, positives first;
    # sonnet_jax/train/folds.py: reference_splits)
    val_split: str = "random"  # "random" | "sessions" | "reference" (the reference's splits replayed)
    scale: str = "auto"  # "none" | "minmax" | "auto" (minmax for TCNs, none for SoNNETs, standard for linear baselines)
    # linear baselines: the bite columns scaled like the window columns (false: raw, as the reference's
    # ml_models.py); neural models never scale them
    scale_bite: bool = True  # linear baselines: scale the bite columns (false: raw, the reference's)
    seed: int = 0
    prior_bias: bool = False  # start the output bias at the logit of the fold's training positive rate
    class_weight: str = "none"  # "none" | "balanced": BCE weights 0.5/p, 0.5/(1-p) from training labels
    # "split": early stopping and the kept checkpoint watch the validation windows (val_split).
    # "test-session": they watch the fold's TEST session, as the reference's TCN did
    # (src/models/tcn_model.py: fit(..., validation_data=(test_inp, y_test))); training windows unchanged
    validation: str = "split"  # "split" | "test-session" (the TCN runs' selection on the test session)
    # min-max scaler columns: "column" (one min/max per diner slot and feature column) | "frame-column"
    # (one per diner slot, frame and column: the reference TCN's MinMaxScaler on video.reshape(N, -1))
    scaler_granularity: str = "column"  # "column" | "frame-column" (the TCN runs' per (frame, column) scaler)
    # windows the scaler is fitted on: "train" (the fold's) | "all" (the reference TCN's, test session included)
    scaler_fit: str = "train"  # "train" | "all" (the TCN runs' fit on every window)
    # validation loss includes the L2 penalty (Keras' val_loss). The reference's L2 factor was 0 (its
    # l2 argument never reached the model), so under `reference` and `reference-as-ran` (model.l2 = 0)
    # this changes nothing for either model; TCNs have no L2 at all
    val_loss_l2: bool = False  # validation loss includes the L2 penalty (Keras' val_loss; 0 as the reference ran)
    # validation F1 (checkpoint / val_f1 criterion): "global" (over all validation windows) | "batch-mean"
    # (the reference's get_f1: per batch of batch_size windows on rounded predictions, averaged over batches)
    checkpoint_f1: str = "global"  # "global" | "batch-mean" (the reference's batch-averaged get_f1)
    adam_eps: float = 1e-8  # Adam epsilon (optax's default); the reference: Keras' 1e-7

    def __post_init__(self):
        _finite("train", lr=self.lr, lr_decay_rate=self.lr_decay_rate, val_fraction=self.val_fraction)
        check_choice("train", "lr_schedule", self.lr_schedule, ("constant", "exponential"))
        check_choice("train", "criterion", self.criterion, CRITERIA)
        check_choice("train", "checkpoint_criterion", self.checkpoint_criterion, CRITERIA)
        check_choice("train", "val_split", self.val_split, ("random", "sessions", "reference"))
        check_choice("train", "scale", self.scale, ("none", "minmax", "auto"))
        check_choice("train", "class_weight", self.class_weight, ("none", "balanced"))
        check_choice("train", "validation", self.validation, ("split", "test-session"))
        check_choice("train", "scaler_granularity", self.scaler_granularity, ("column", "frame-column"))
        check_choice("train", "scaler_fit", self.scaler_fit, ("train", "all"))
        check_choice("train", "checkpoint_f1", self.checkpoint_f1, ("global", "batch-mean"))
        _finite("train", adam_eps=self.adam_eps)
        if self.adam_eps <= 0:
            raise ConfigError(f"train.adam_eps must be > 0, got {self.adam_eps}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"train.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.lr <= 0 or not 0 < self.lr_decay_rate <= 1 or self.lr_decay_steps < 1:
            raise ConfigError(
                f"train: need lr > 0, 0 < lr_decay_rate <= 1, lr_decay_steps >= 1 (got {self.lr}, "
                f"{self.lr_decay_rate}, {self.lr_decay_steps})"
            )
        if self.batch_size < 2 or self.max_epochs < 1 or self.patience < 1 or self.seed < 0:
            raise ConfigError(
                f"train: need batch_size >= 2, max_epochs >= 1, patience >= 1, seed >= 0 (got "
                f"{self.batch_size}, {self.max_epochs}, {self.patience}, {self.seed})"
            )


@dataclass(frozen=True)
class ExecConfig:
    strategy: str = "vmap"  # "vmap" (folds batched) | "sequential" (one fold after another)
    fold_chunk: int = 0  # folds trained at once; 0 = as many as fit in memory_gib
    memory_gib: float = 0.0  # memory budget of the fold chunking (0 = 60 % of this machine's RAM)
    epoch_driver: str = "auto"  # "scan" (an epoch in one program) | "loop" (jitted step per batch) | "auto"
    conv_impl: str = "auto"  # "auto" | "lax" | "im2col" | "onednn" | "winograd_native" (ops/conv.py)
    conv_precision: str = "float32"  # "float32" | "bfloat16" (oneDNN mixed precision; needs native bf16)
    eval_batch: int = 256  # windows per fold and evaluation call
    checkpoint_every: int = 1  # epochs between resume checkpoints (0 = never)
    # Ray backend: CPUs a fold-chunk task asks for, and the XLA and OpenMP threads it runs with
    # (0 = derived: each node runs as many tasks as its memory holds and shares its CPUs among them)
    cpus_per_task: int = 0  # Ray: CPUs (and threads) per task; 0 = from the task's memory estimate and the nodes
    task_memory_gib: float = 0.0  # Ray: memory a task asks for; 0 = XLA's plan of its epoch + its windows + 1 GiB
    # rematerialisation of the SoNNET conv blocks in the backward pass (jax.checkpoint): "off"; "conv"
    # (keep each conv's output, recompute ReLU and BN); "full" (keep each block's output, recompute the
    # convs too); "auto" ("full" where one fold's step would not fit memory_gib / this machine, else "off")
    remat: str = "auto"  # "auto" | "off" | "conv" | "full" (SoNNET conv blocks recomputed in the backward pass)

    def __post_init__(self):
        check_choice("exec", "strategy", self.strategy, ("vmap", "sequential"))
        check_choice("exec", "epoch_driver", self.epoch_driver, ("auto", "scan", "loop"))
        check_choice("exec", "conv_impl", self.conv_impl, ("auto",) + IMPLS)
        check_choice("exec", "conv_precision", self.conv_precision, PRECISIONS)
        check_choice("exec", "remat", self.remat, REMAT_MODES)
        _finite("exec", memory_gib=self.memory_gib, task_memory_gib=self.task_memory_gib)
        if self.cpus_per_task < 0 or self.task_memory_gib < 0:
            raise ConfigError(
                f"exec: need cpus_per_task >= 0 and task_memory_gib >= 0 (0 = derived), got "
                f"{self.cpus_per_task} and {self.task_memory_gib}"
            )
        if self.fold_chunk < 0 or self.memory_gib < 0 or self.eval_batch < 1 or self.checkpoint_every < 0:
            raise ConfigError("exec: need fold_chunk >= 0, memory_gib >= 0, eval_batch >= 1, checkpoint_every >= 0")


SECTIONS = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "exec": ExecConfig}
# The model and train fields a baseline reads (every data field counts); neural models read all.
_LINEAR_READS = frozenset(
    {
        "model.gamma",
        "model.svm_alpha",
        "model.svm_early_stopping",
        "train.seed",
        "train.val_fraction",
        "train.val_split",
        "train.scale",
        "train.scaler_fit",
        "train.scale_bite",
    }
)
READS = {"always-feed": frozenset(), "svm": _LINEAR_READS, "logistic-sgd": _LINEAR_READS}


def reads(model: str, key: str) -> bool:
    """Whether `model` reads setting `key` (canonical "section.field"); exec settings always apply."""
    s = key.split(".", 1)[0]
    return model not in READS or s in ("data", "exec") or key in READS[model]


@dataclass(frozen=True)
class RunConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return {s: _section_dict(getattr(self, s)) for s in ("data", "model", "train")}

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        return cls(**{s: _section_from_dict(SECTIONS[s], d.get(s, {}), s) for s in ("data", "model", "train")})

    def canonical(self) -> "RunConfig":
        """The same run with every field its model does not read reset to the default."""
        name = self.model.name
        if name in READS:
            used = READS[name]
            parts = {}
            for s in ("model", "train"):
                cls = SECTIONS[s]
                keep = {f.name: getattr(getattr(self, s), f.name) for f in fields(cls) if f"{s}.{f.name}" in used}
                parts[s] = cls(**({"name": name} if s == "model" else {}), **keep)
            data = replace(self.data, bite_alignment=DataConfig.bite_alignment)  # a trainer switch
            return RunConfig(data, parts["model"], parts["train"])
        return self

    def key(self) -> str:
        return run_key(self)


def _section_dict(obj) -> dict:
    return {f.name: (list(v) if isinstance(v := getattr(obj, f.name), tuple) else v) for f in fields(obj)}


def _section_from_dict(cls, d: dict, section: str):
    if not isinstance(d, dict):
        raise ConfigError(f"{section}: expected a table of fields, got {d!r}")
    names = {f.name for f in fields(cls)}
    bad = sorted(set(d) - names)
    if bad:
        raise ConfigError(f"{section}: unknown field(s) {bad}; fields are {sorted(names)}")
    return cls(**{k: coerce(cls, k, v, f"{section}.{k}") for k, v in d.items()})


def run_key(cfg: RunConfig) -> str:
    """sha256 of the canonical RunConfig: the identity of a run."""
    text = json.dumps(cfg.canonical().to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def coerce(cls, name: str, value: Any, where: str):
    """A TOML/JSON/CLI value for field `name` of `cls`, converted to the field's type."""
    hint = typing.get_type_hints(cls)[name]
    origin = typing.get_origin(hint)
    try:
        if origin is tuple:
            (inner, *_) = typing.get_args(hint)
            if isinstance(value, str):
                items = [x.strip() for x in value.replace("+", ",").split(",") if x.strip()]
            elif isinstance(value, (list, tuple)):
                items = list(value)
            else:
                raise ConfigError(f"{where}: expected a list or comma-separated text, got {value!r}")
            return tuple(_scalar(inner, x, where) for x in items)
        return _scalar(hint, value, where)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{where}: {e}") from None


def _scalar(t, value: Any, where: str):
    if t is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return value.lower() in ("true", "1", "yes", "on")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if t is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, str):
            value = value.strip()
            if not value.lstrip("-").isdigit():
                raise ConfigError(f"{where}: expected an integer, got {value!r}")
            return int(value)
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, int):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if t is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
        if not math.isfinite(v):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return v
    if t is str:
        if not isinstance(value, (str, int)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected text, got {value!r}")
        return str(value)
    raise TypeError(f"unsupported field type {t}")
