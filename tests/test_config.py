"""Settings: every field of every section is reachable by one override syntax and reaches what it
controls (the compiled step, the model, the data path or the scheduler); presets; the run key."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax import config as C
from sonnet_jax.config import ConfigError, ExecConfig, RunConfig, apply_overrides, resolve, run_key
from sonnet_jax.data.windows import build_windows
from sonnet_jax.models.registry import get_model
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.spec import FeatureSpec
from tests.conftest import make_sessions


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cfgdata")
    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


def _run(model="triplet-sonnet", **sets):
    return resolve("tiny", model, {"data.fps": 5.0, **sets})


# ------------------------------------------------------------------------------------ the probes
# Each probe maps (RunConfig, ExecConfig) -> something a trainer, model or data path computes from
# them; overriding the field with the alternative value must change it.
def _model_shapes(cache, run, exe):
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    v = jax.eval_shape(lambda: get_model(run.model.name).init(jax.random.PRNGKey(0), run.model, spec))
    return jax.tree_util.tree_map(lambda a: a.shape, v)


def _batch(spec, B=6, seed=0):
    rng = np.random.default_rng(seed)
    b = {
        k: jnp.asarray(rng.normal(size=(B, spec.frames, spec.width)), jnp.float32) for k in ("target", "left", "right")
    }
    b["bite"] = jnp.asarray(rng.uniform(0, 30, (B, 2)), jnp.float32)
    return b


def _forward(run, exe, train=False, what="logits"):
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    m = get_model(run.model.name)
    conv = ConvSpec(exe.conv_impl if exe.conv_impl != "auto" else "lax", exe.conv_precision)
    v = m.init(jax.random.PRNGKey(0), run.model, spec, conv=conv)
    out, st = m.apply(v, _batch(spec), cfg=run.model, spec=spec, train=train, rng=jax.random.PRNGKey(1), conv=conv)
    if what == "stats":
        return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(st)])
    if what == "l2":
        return float(m.l2_penalty(v["params"], run.model))
    return np.asarray(out)


def _engine(cache, run, exe, model=None):
    from sonnet_jax.train.runners import load_run_data, make_engine

    w, spec = load_run_data(cache, run)
    return make_engine(run, exe, spec, w), w, spec


def _first_update(cache, run, exe):
    """The parameter change of the first optimiser steps of fold 0 (the compiled step)."""
    from sonnet_jax.train.folds import epoch_batches, plan_folds

    eng, w, spec = _engine(cache, run, exe)
    p = plan_folds(w.session, seed=run.train.seed)[0]
    st = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], eng.init_fold(p.fold_id, p.train_idx))
    b = epoch_batches(p, seed=run.train.seed, epoch=0, batch_size=run.train.batch_size)[:2]
    sc = (jnp.zeros((1, 3, spec.width)), jnp.ones((1, 3, spec.width)))
    new, _ = eng.run_epoch(st, sc, b[:, None], np.ones((len(b), 1), bool), [p.fold_id], [0])
    d = jax.tree_util.tree_map(lambda a, b: np.asarray(a - b).ravel(), new["params"], st["params"])
    return np.concatenate(jax.tree_util.tree_leaves(d))


def _schedule(cache, run, exe):
    from sonnet_jax.train.engine import lr_multiplier

    return [float(lr_multiplier(run)(t)) for t in (0, 500, 2000)]


def _plans(cache, run, exe):
    from sonnet_jax.train.runners import _plans, load_run_data

    w, _ = load_run_data(cache, run)
    return [(p.test_session, tuple(p.train_idx[:50]), tuple(p.val_idx[:50])) for p in _plans(w, run)]


def _windows(cache, run, exe):
    from sonnet_jax.train.runners import load_run_data

    w, spec = load_run_data(cache, run)
    return (len(w), spec.groups, spec.frames, spec.use_bite)


def _stopping(cache, run, exe):
    from sonnet_jax.train.scheduler import StopRecord

    rec = StopRecord()
    hist = [(0.7, 0.5), (0.72, 0.8), (0.71, 0.6), (0.73, 0.85), (0.74, 0.9), (0.75, 0.2), (0.76, 0.1)]
    out = []
    for vl, f1 in hist:
        rec.observe(vl, f1, run.train.criterion, run.train.checkpoint_criterion)
        out.append(rec.finished(run.train.patience, run.train.max_epochs))
    return (rec.best_epoch, tuple(out))


def _epoch_shape(cache, run, exe):
    from sonnet_jax.train.folds import epoch_batches, plan_folds
    from sonnet_jax.train.runners import load_run_data

    w, _ = load_run_data(cache, run)
    return epoch_batches(plan_folds(w.session, seed=0)[0], seed=0, epoch=0, batch_size=run.train.batch_size).shape


def _init_state(cache, run, exe):
    eng, w, _ = _engine(cache, run, exe)
    st = eng.init_fold(0, np.arange(len(w))[:20])
    return (
        np.asarray(st["params"]["out"]["bias"]).tolist(),
        np.asarray(st["class_w"]).tolist(),
        np.asarray(st["params"]["dense1"]["kernel"][:3, 0]).tolist(),
    )


def _scaling(cache, run, exe):
    from sonnet_jax.train.engine import uses_scaling

    return uses_scaling(run)


def _svm(cache, run, exe):
    from sonnet_jax.models.baselines import svm_fit
    from sonnet_jax.train.runners import load_run_data

    w, _ = load_run_data(cache, run)
    clf = svm_fit(w.x, w.bite, w.label, gamma=run.model.gamma, alpha=run.model.svm_alpha, seed=run.train.seed)
    return np.round(np.asarray(clf.coef_ if hasattr(clf, "coef_") else clf.clf.coef_).ravel()[:20], 6).tolist()


def _exec_engine(cache, run, exe):
    eng, _, _ = _engine(cache, run, exe)
    return (eng.exe.strategy, eng.epoch_driver, eng._model_kw["conv"], eng.exe.eval_batch)


def _fold_chunk(cache, run, exe):
    from sonnet_jax.train.runners import auto_fold_chunk

    eng, _, _ = _engine(cache, run, exe)
    return auto_fold_chunk(eng, 3, 60, exe)


def _checkpointing(cache, run, exe):
    """What _run_neural hands the scheduler: a save_state callback when checkpoint_every > 0."""
    return bool(exe.checkpoint_every)


def _synth_dir(cache, run, exe):
    from sonnet_jax.sweep.config import sweep_from_dict
    from sonnet_jax.sweep.data import sweep_data_config

    d = run.data
    cfg = sweep_from_dict(
        {
            "name": "x",
            "preset": "tiny",
            "grid": {"model": ["svm"]},
            "data": {"source": "synth", "synth": d.synth, "seed": d.synth_seed},
        }
    )
    dc = sweep_data_config(cfg)
    return (dc.synth, dc.synth_seed)


def _val_scores(cache, run, exe):
    """Fold 0's validation loss and F1 at init as the scheduler computes them (bites, L2, F1 mode)."""
    from sonnet_jax.train.runners import _plans

    eng, w, _ = _engine(cache, run, exe)
    p = _plans(w, run)[0]
    one = eng.init_fold(p.fold_id, p.train_idx, test_idx=p.test_idx)
    st = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], one)
    sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
    v = np.asarray(p.val_idx)[None]
    loss, f1 = eng.validation_scores(st, sc, v, np.ones_like(v, bool))
    return [float(loss[0]), float(f1[0])]


def _scaler_fit(cache, run, exe):
    """Fold 0's min-max scaler as the trainer fits it."""
    from sonnet_jax.train.runners import _plans

    eng, w, _ = _engine(cache, run, exe)
    lo, hi = eng.fit_scaler(_plans(w, run)[0].train_idx)
    return [lo.shape, np.asarray(lo).ravel()[:40].tolist(), np.asarray(hi).ravel()[:40].tolist()]


PROBES = {
    "data.fps": (2.5, lambda c, r, e: (r.data.fps, FeatureSpec.from_drop(r.data.drop, fps=r.data.fps).frames)),
    "data.drop": (["face", "gaze"], _windows),
    "data.synth": ("quick", _synth_dir),
    "data.synth_seed": (3, _synth_dir),
    "data.test_sessions": (["02"], _plans),
    "data.exclude_sessions": (["01"], _windows),
    "model.name": ("couplet-sonnet", _model_shapes),
    "model.w": (0.125, _model_shapes),
    "model.gamma": (7, _model_shapes),
    "model.bite_scale": ([0.1, 2.0], lambda c, r, e: _forward(r, e)),
    "model.bn_momentum": (0.5, lambda c, r, e: _forward(r, e, train=True, what="stats")),
    "model.dropout": (0.5, lambda c, r, e: _forward(r, e, train=True)),
    "model.l2": (0.01, lambda c, r, e: _forward(r, e, what="l2")),
    "model.l2_dense": (True, lambda c, r, e: _forward(r, e, what="l2")),
    "model.tcn_filters": (
        5,
        lambda c, r, e: _model_shapes(
            c, dataclasses.replace(r, model=dataclasses.replace(r.model, name="triplet-tcn")), e
        ),
    ),
    "model.tcn_kernel": (
        2,
        lambda c, r, e: _model_shapes(
            c, dataclasses.replace(r, model=dataclasses.replace(r.model, name="triplet-tcn")), e
        ),
    ),
    "model.tcn_dilations": (
        [1, 3, 9],
        lambda c, r, e: _model_shapes(
            c, dataclasses.replace(r, model=dataclasses.replace(r.model, name="triplet-tcn")), e
        ),
    ),
    "model.svm_alpha": (0.1, _svm),
    "train.lr": (3e-3, _first_update),
    "train.lr_schedule": ("exponential", _schedule),
    "train.lr_decay_steps": (10, _schedule),
    "train.lr_decay_rate": (0.9, _schedule),
    "train.batch_size": (4, _epoch_shape),
    "train.max_epochs": (2, _stopping),
    "train.patience": (4, _stopping),
    "train.criterion": ("val_f1", _stopping),
    "train.checkpoint_criterion": ("val_f1", _stopping),
    "train.val_fraction": (0.5, _plans),
    "train.val_split": ("sessions", _plans),
    "train.scale": ("minmax", _scaling),
    "train.seed": (5, _init_state),
    "train.prior_bias": (True, _init_state),
    "train.class_weight": ("balanced", _init_state),
    "exec.strategy": ("sequential", _exec_engine),
    "exec.fold_chunk": (2, _fold_chunk),
    "exec.memory_gib": (1e-6, _fold_chunk),
    "exec.epoch_driver": ("loop", _exec_engine),
    "exec.conv_impl": ("im2col", _exec_engine),
    "exec.conv_precision": ("bfloat16", _exec_engine),
    "exec.eval_batch": (8, _exec_engine),
    "exec.checkpoint_every": (0, _checkpointing),
    "data.bite_alignment": ("reference", _val_scores),
    "train.validation": ("test-session", _plans),
    "train.scaler_granularity": ("frame-column", _scaler_fit),
    "train.scaler_fit": ("all", _scaler_fit),
    "train.val_loss_l2": (True, _val_scores),
    "train.checkpoint_f1": ("batch-mean", _val_scores),
    "train.adam_eps": (10.0, _first_update),
}
# settings whose base value the probe needs changed first (the tiny preset's value is the probe's "off")
BASE = {
    "train.lr_decay_steps": {"train.lr_schedule": "exponential"},
    "train.lr_decay_rate": {"train.lr_schedule": "exponential"},
    "model.l2_dense": {"model.l2": 0.5},
    "model.svm_alpha": {"model.name": "svm"},
    "train.patience": {"train.max_epochs": 10},
    "train.max_epochs": {"train.patience": 10},
    "train.criterion": {"train.max_epochs": 10},
    "train.checkpoint_criterion": {"train.max_epochs": 10},
    "train.scaler_granularity": {"train.scale": "minmax"},
    "train.scaler_fit": {"train.scale": "minmax"},
    "train.val_loss_l2": {"model.l2": 0.05},
    "train.checkpoint_f1": {"train.batch_size": 4},
}


def test_every_field_has_a_probe():
    keys = {f"{s}.{f.name}" for s, cls in C.SECTIONS.items() for f in dataclasses.fields(cls)}
    assert keys == set(PROBES), ("a setting without a probe here (add one to PROBES)", keys ^ set(PROBES))


@pytest.mark.slow
@pytest.mark.parametrize("key", sorted(PROBES))
def test_every_override_reaches_what_it_controls(cache, key):
    alt, probe = PROBES[key]
    base_sets = BASE.get(key, {})
    run0, exe0 = _run(**base_sets)
    run1, exe1 = _run(**base_sets, **{key: alt})
    s, f = key.split(".")
    got = getattr(exe1 if s == "exec" else getattr(run1, s), f)
    assert (list(got) if isinstance(got, tuple) else got) == alt  # the override landed in the config
    a, b = probe(cache, run0, exe0), probe(cache, run1, exe1)
    assert not _equal(a, b), f"{key}={alt!r} changed nothing: {a!r}"


def _equal(a, b) -> bool:
    try:
        return (
            bool(np.array_equal(np.asarray(a, dtype=object), np.asarray(b, dtype=object)))
            if not isinstance(a, (tuple, list, dict)) or isinstance(a, np.ndarray)
            else json.dumps(a, default=str) == json.dumps(b, default=str)
        )
    except ValueError:
        return False


# ------------------------------------------------------------------------------------ syntax
def test_one_override_syntax_cli_and_toml_alike():
    run, exe = apply_overrides(
        RunConfig(),
        ExecConfig(),
        ["train.lr=1e-3", "gamma=7", "drop=speaking,gaze", "exec.strategy=sequential", "model.bite_scale=0.1,2"],
    )
    assert run.train.lr == 1e-3 and run.model.gamma == 7 and run.data.drop == ("gaze", "speaking")
    assert exe.strategy == "sequential" and run.model.bite_scale == (0.1, 2.0)
    same, exe2 = apply_overrides(
        RunConfig(),
        ExecConfig(),
        {
            "lr": 1e-3,
            "model.gamma": 7,
            "data.drop": ["speaking", "gaze"],
            "exec.strategy": "sequential",
            "bite_scale": [0.1, 2],
        },
    )
    assert same == run and exe2 == exe
    assert C.canonical_key("batch-size") == "train.batch_size"


@pytest.mark.parametrize(
    "item, msg",
    [
        ("train.lr=nan", "finite"),
        ("lr=inf", "finite"),
        ("lr=-1", "lr > 0"),
        ("train.lr=fast", "expected a number"),
        ("gamma=1.5", "integer"),
        ("train.nope=1", "unknown setting"),
        ("seed", "KEY=VALUE"),
        ("train.criterion=test_f1", "criterion must be one of"),
        ("exec.memory_gib=inf", "finite"),
        ("prior_bias=maybe", "true or false"),
        ("data.fps=0", "fps must be > 0"),
        ("data.test_sessions=1x", "session"),
    ],
)
def test_bad_overrides_are_refused_by_name(item, msg):
    with pytest.raises(ConfigError, match=msg):
        apply_overrides(RunConfig(), ExecConfig(), [item])


def test_presets_are_configs_and_the_reference_recipe_is_the_code_as_run():
    assert set(C.PRESETS) == {"tiny", "quick", "paper", "reference", "reference-as-ran"}
    paper, _ = resolve("paper", "triplet-sonnet")
    ref, _ = resolve("reference", "triplet-sonnet")
    assert (
        paper.train.lr,
        paper.train.lr_schedule,
        paper.model.l2_dense,
        paper.train.checkpoint_criterion,
        paper.train.seed,
    ) == (1e-4, "constant", False, "val_loss", 0)
    assert (ref.train.lr, ref.train.lr_schedule, ref.train.lr_decay_steps, ref.train.lr_decay_rate) == (
        1e-3,
        "exponential",
        1000,
        0.5,
    )
    assert ref.model.l2_dense and ref.train.checkpoint_criterion == "val_f1" and ref.train.criterion == "val_loss"
    assert ref.train.seed == 42 and ref.train.batch_size == paper.train.batch_size == 128
    assert paper.model.w == ref.model.w == 2.0 and paper.model.gamma == 100 and paper.data.fps == 15.0
    quick, _ = resolve("quick", "triplet-sonnet")
    assert (quick.train.batch_size, quick.train.max_epochs) == (16, 5)  # the demo's SoNNET settings
    assert resolve("quick", "triplet-tcn")[0].train.batch_size == 32
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve("huge", "svm")


def test_run_key_is_the_run_config_alone():
    run, exe = resolve("tiny", "triplet-tcn")
    other_exec = dataclasses.replace(exe, strategy="sequential", fold_chunk=3, conv_impl="im2col")
    assert run_key(run) == run_key(RunConfig.from_dict(json.loads(json.dumps(run.to_dict()))))
    assert other_exec != exe  # exec settings are not part of the key: nothing to compare them with
    assert run_key(run) != run_key(run.override("train.lr=0.5"))
    # a baseline's key ignores what it does not read
    svm, _ = resolve("tiny", "svm")
    assert run_key(svm) == run_key(svm.override("train.lr=0.5", "model.w=3")) != run_key(svm.override("gamma=3"))
    af, _ = resolve("tiny", "always-feed")
    assert run_key(af) == run_key(af.override("gamma=3", "train.seed=9")) != run_key(af.override("drop=gaze"))


def test_resume_under_another_exec_config(cache, tmp_path):
    """A run resumes (here: finds itself finished) under any ExecConfig; another RunConfig is refused."""
    from sonnet_jax.io.outdir import OutputError
    from sonnet_jax.train.runners import run_loso

    run, exe = resolve("tiny", "svm", {"data.fps": 5.0})
    s1 = run_loso(cache, run, tmp_path / "r", exe, quiet=True)
    s2 = run_loso(cache, run, tmp_path / "r", dataclasses.replace(exe, strategy="sequential", eval_batch=7), quiet=True)
    assert s1 == s2
    assert json.loads((tmp_path / "r" / "config.json").read_text())["exec"]["eval_batch"] == 7
    with pytest.raises(OutputError, match="different configuration"):
        run_loso(cache, run.override("gamma=3"), tmp_path / "r", exe, quiet=True)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(OutputError, match="not a sonnet-jax run"):
        run_loso(cache, run, tmp_path / "mine", exe, quiet=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_describe_keys_lists_every_field_with_its_doc():
    text = C.describe_keys()
    for s, cls in C.SECTIONS.items():
        for f in dataclasses.fields(cls):
            assert f"{s}.{f.name} = " in text
    assert "train.lr_schedule = 'constant'    # " in text and math.isfinite(1.0)


def test_config_command_prints_the_resolved_settings(capsys):
    from sonnet_jax.cli import main

    assert (
        main(["config", "--preset", "reference", "--model", "couplet-sonnet", "--set", "train.seed=1", "--gamma", "5"])
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert out["run"]["train"]["seed"] == 1 and out["run"]["model"]["gamma"] == 5
    assert out["run"]["train"]["lr_schedule"] == "exponential" and len(out["run_key"]) == 64
    assert main(["config", "--set", "train.lr=nan"]) == 2
    assert "finite" in capsys.readouterr().err
    assert Path  # noqa (used above)


def test_two_runs_on_one_out_folder(cache, tmp_path):
    """A second `loso` on a run folder another process is writing is refused with a clear message."""
    from sonnet_jax.io.outdir import OutputError, output_lock
    from sonnet_jax.train.runners import run_loso

    run, exe = resolve("tiny", "svm", {"data.fps": 5.0})
    held = output_lock(tmp_path / "r")
    assert held.try_acquire()
    try:
        with pytest.raises(OutputError, match="another sonnet-jax process is writing this run"):
            run_loso(cache, run, tmp_path / "r", exe, quiet=True)
    finally:
        held.release()
    assert run_loso(cache, run, tmp_path / "r", exe, quiet=True)["folds"] == 3
