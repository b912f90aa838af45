"""Settings: every field of every section is reachable by one override syntax and reaches what it
controls (the compiled step, the model, the data path or the scheduler); presets; the run key."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax import config as C
from sonnet_jax.config import ConfigError, ExecConfig, RunConfig, run_key
from sonnet_jax.overrides import apply_overrides, canonical_key, describe_keys, override
from sonnet_jax.presets import PRESETS, resolve
from tests.conftest import tiny_cache, tiny_run


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory.mktemp("cfgdata"))


_run = tiny_run


# ------------------------------------------------------------------------------------ the probes
# Each probe maps (cache, RunConfig, ExecConfig) -> something the project's own code computes from
# them (the windows read, the folds planned, the layers built, the compiled step's update, the
# programs compiled and their jaxprs, the scheduler's stopping, the saves made, the files written);
# overriding the field with the alternative value must change it. A probe hands the whole configs
# to project code and never reads a setting itself: test_every_override_reaches_what_it_controls
# fails a probe that does (_no_read_back).
def _engine(cache, run, exe):
    from sonnet_jax.train.runners import load_run_data, make_engine

    w, spec = load_run_data(cache, run)
    return make_engine(run, exe, spec, w), w, spec


def _scheduler(cache, run, exe):
    """The scheduler of the run's folds (as `loso` plans them) with its first fold in one slot."""
    from sonnet_jax.train.runners import fold_plans
    from sonnet_jax.train.scheduler import SlotRun

    eng, w, _ = _engine(cache, run, exe)
    sched = SlotRun(eng, fold_plans(w, run), None)
    sched.start(sched.tasks[:1], 1)
    return eng, sched


def _model_shapes(cache, run, exe):
    """The parameter shapes of a fold's model as the engine builds it."""
    eng, _, _ = _engine(cache, run, exe)
    return jax.tree_util.tree_map(lambda a: a.shape, eng.init_fold(0).params)


def _first_update(cache, run, exe):
    """The first three optimiser steps of the first fold through the compiled epoch program, on the
    batches, scaler and fold state the scheduler gives it: the batch indices, the parameter change,
    the batch statistics and the training loss."""
    eng, sched = _scheduler(cache, run, exe)
    idx, active, fold_ids, epochs = sched.epoch_inputs()
    before = jax.tree_util.tree_map(np.asarray, sched.st.params)  # run_epoch donates the state
    new, loss = eng.run_epoch(sched.st, sched.scaler, idx[:3], active[:3], fold_ids, epochs)
    d = jax.tree_util.tree_map(lambda a, b: np.asarray(a - b).ravel(), new.params, before)
    stats = [np.asarray(x).ravel() for x in jax.tree_util.tree_leaves(new.batch_stats)]
    return (
        idx.shape,
        np.concatenate(jax.tree_util.tree_leaves(d)).tolist(),
        np.concatenate(stats).tolist() if stats else [],
        np.asarray(loss).tolist(),
    )


def _schedule(cache, run, exe):
    """The learning-rate multiplier of the engine's optimiser (its schedule) at three step counts."""
    from sonnet_jax.train.step import lr_multiplier

    return [float(lr_multiplier(run.train)(t)) for t in (0, 500, 2000)]


def _plans(cache, run, exe):
    from sonnet_jax.train.runners import fold_plans, load_run_data

    w, _ = load_run_data(cache, run)
    return [(p.test_session, tuple(p.train_idx[:50]), tuple(p.val_idx[:50])) for p in fold_plans(w, run)]


def _windows(cache, run, exe):
    from sonnet_jax.train.runners import load_run_data

    w, spec = load_run_data(cache, run)
    return (len(w), spec.groups, spec.frames, spec.use_bite)


VAL_HISTORY = [(0.7, 0.5), (0.72, 0.8), (0.71, 0.6), (0.73, 0.85), (0.74, 0.9), (0.75, 0.2), (0.76, 0.1)]


def _stopping(cache, run, exe):
    """The scheduler's early stopping and kept epoch on a fixed validation history: the epoch it
    ends the fold at and the epoch whose parameters it keeps."""
    _, sched = _scheduler(cache, run, exe)
    for e, (vl, f1) in enumerate(VAL_HISTORY):
        if sched.record(np.zeros(1), np.array([vl]), np.array([f1])):
            res = sched.finish(0)
            return (e, res.best_epoch, res.epochs_run)
    return (None, sched.book[next(iter(sched.book))].best_epoch, len(VAL_HISTORY))


def _init_state(cache, run, exe):
    eng, w, _ = _engine(cache, run, exe)
    st = eng.init_fold(0, np.arange(len(w))[:20])
    return (
        np.asarray(st.params["out"]["bias"]).tolist(),
        np.asarray(st.class_w).tolist(),
        np.asarray(st.params["dense1"]["kernel"][:3, 0]).tolist(),
    )


def _scaler(cache, run, exe):
    """The input scaler the scheduler fits for the first fold."""
    _, sched = _scheduler(cache, run, exe)
    return [np.asarray(a).ravel()[:40].tolist() for a in sched.scaler]


def _epoch_plan(cache, run, exe):
    """The bytes XLA plans for one fold's compiled epoch of two steps (compile only)."""
    eng, _, _ = _engine(cache, run, exe)
    return eng.epoch_memory_bytes(1, 2)


def _ray_request(cache, run, exe):
    """The CPUs and memory a Ray fold-chunk task of the run's first fold would ask for on two nodes of
    8 CPUs and 16 GiB (sonnet_jax/sweep/ray_loso.py: what ray_fold_runner passes to Ray)."""
    from sonnet_jax.sweep.ray_loso import task_request
    from sonnet_jax.train.runners import fold_plans

    eng, w, _ = _engine(cache, run, exe)
    nodes = [{"cpus": 8, "memory": 16 * 2**30}] * 2
    r = task_request(eng, exe, 1, fold_plans(w, run)[:1], nodes=nodes)
    return (r["cpus_per_task"], r["memory"], r["tasks_per_node"])


def _baseline(cache, run, exe):
    """A baseline's per-fold scores and first test probabilities as `loso` computes them."""
    from sonnet_jax.train.runners import fold_plans, load_run_data, run_baseline

    w, spec = load_run_data(cache, run)
    per_fold, probs = run_baseline(run, w, spec, fold_plans(w, run)[:2])
    return [sorted(f.items()) for f in per_fold], np.round(probs[0][:30], 6).tolist()


_TRACES: dict = {}


def _loso_trace(cache, run, exe):
    """A whole `loso` run in a fresh folder, watched: every program the engine compiles (name, input
    shapes and dtypes, the primitives of its jaxpr and their dtypes), the resume-state saves, the
    per-fold epochs; or the error the run stops with. Memoised per (cache, run, exe)."""
    import tempfile
    from unittest import mock

    from sonnet_jax.train.engine import Engine
    from sonnet_jax.train.rundir import RunDir
    from sonnet_jax.train.runners import run_loso

    key = (str(cache), run, exe)
    if key in _TRACES:
        return _TRACES[key]
    programs, saves, seen = [], [], set()
    real_compiled, real_save = Engine._compiled, RunDir.save_state

    def compiled(self, name, fn, *args):
        shapes = tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves(args))
        if (name, shapes) in seen:  # a program already compiled: the real cache answers
            return real_compiled(self, name, fn, *args)
        seen.add((name, shapes))
        jaxpr = jax.make_jaxpr(fn)(*args)
        prims = set()

        def walk(j):
            for eqn in j.eqns:
                prims.add((eqn.primitive.name, tuple(sorted({str(v.aval.dtype) for v in eqn.outvars}))))
                if eqn.primitive.name == "ffi_call":  # a native conv: its target and scalar attributes
                    attrs = tuple((k, int(v)) for k, v in eqn.params["attributes"] if isinstance(v, (int, np.integer)))
                    prims.add(("ffi:" + eqn.params["target_name"], attrs))
                for v in eqn.params.values():
                    for sub in v if isinstance(v, (tuple, list)) else (v,):
                        inner = sub if hasattr(sub, "eqns") else getattr(sub, "jaxpr", None)
                        if hasattr(inner, "eqns"):
                            walk(inner)

        walk(jaxpr.jaxpr)
        programs.append((name, shapes, tuple(sorted(prims))))
        return real_compiled(self, name, fn, *args)

    def save_state(self, state):
        saves.append(sorted(state["book"].items()))
        return real_save(self, state)

    with tempfile.TemporaryDirectory() as tmp:
        with mock.patch.object(Engine, "_compiled", compiled), mock.patch.object(RunDir, "save_state", save_state):
            try:
                run_loso(cache, run, Path(tmp) / "r", exe, quiet=True)
                epochs = Path(tmp, "r", "per_fold.csv").read_text()
            except ValueError as e:
                programs, epochs = [], f"{type(e).__name__}: {e}"
    out = {"programs": sorted(set(programs)), "saves": len(saves), "per_fold": epochs}
    _TRACES[key] = out
    return out


def _programs(cache, run, exe):
    """The programs the engine compiled in a `loso` run (or the error it stopped with)."""
    t = _loso_trace(cache, run, exe)
    return t["programs"] or t["per_fold"]


def _saves(cache, run, exe):
    """How many resume states a `loso` run saved."""
    return _loso_trace(cache, run, exe)["saves"]


def _prepared_data(cache, run, exe):
    """The files the sweep's data step writes for a sweep at the run's data settings: the folders,
    the synthetic sessions' digest, the window cache's frame rate and windows."""
    import hashlib
    import tempfile

    from sonnet_jax.sweep.config import sweep_from_dict
    from sonnet_jax.sweep.data import prepare_data

    opts = {f"data.{k}": v for k, v in run.to_dict()["data"].items()}  # the whole section, as a sweep file has it
    cfg = sweep_from_dict({"name": "x", "preset": "tiny", "grid": {"model": ["svm"]}, "options": opts})
    with tempfile.TemporaryDirectory() as tmp:
        c = prepare_data(cfg, Path(tmp), quiet=True)
        man = json.loads((c / "manifest.json").read_text())
        synth = sorted(p for p in Path(tmp, "data").iterdir() if p.name.startswith("synth-"))
        digest = hashlib.sha256(b"".join(f.read_bytes() for f in sorted(synth[0].rglob("*")) if f.is_file()))
        names = sorted(p.name for p in Path(tmp, "data").iterdir())
        return (names, digest.hexdigest(), man["fps"], man["n_windows"])


def _val_scores(cache, run, exe):
    """Fold 0's validation loss and F1 at init as the scheduler computes them (bites, L2, F1 mode)."""
    from sonnet_jax.train.runners import fold_plans

    eng, w, _ = _engine(cache, run, exe)
    p = fold_plans(w, run)[0]
    one = eng.init_fold(p.fold_id, p.train_idx, test_idx=p.test_idx)
    st = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], one)
    sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
    v = np.asarray(p.val_idx)[None]
    loss, f1 = eng.validation_scores(st, sc, v, np.ones_like(v, bool))
    return [float(loss[0]), float(f1[0])]


def _scaler_fit(cache, run, exe):
    """Fold 0's min-max scaler as the trainer fits it."""
    from sonnet_jax.train.runners import fold_plans

    eng, w, _ = _engine(cache, run, exe)
    lo, hi = eng.fit_scaler(fold_plans(w, run)[0].train_idx)
    return [lo.shape, np.asarray(lo).ravel()[:40].tolist(), np.asarray(hi).ravel()[:40].tolist()]


PROBES = {
    "data.fps": (2.5, _prepared_data),
    "data.drop": (["face", "gaze"], _windows),
    "data.synth": ("quick", _prepared_data),
    "data.synth_seed": (3, _prepared_data),
    "data.test_sessions": (["02"], _plans),
    "data.exclude_sessions": (["01"], _windows),
    "model.name": ("couplet-sonnet", _model_shapes),
    "model.w": (0.125, _model_shapes),
    "model.gamma": (7, _model_shapes),
    "model.bite_scale": ([0.1, 2.0], _first_update),
    "model.bn_momentum": (0.5, _first_update),
    "model.dropout": (0.5, _first_update),
    "model.l2": (0.01, _first_update),
    "model.l2_dense": (True, _first_update),
    "model.tcn_filters": (5, _model_shapes),
    "model.tcn_kernel": (2, _model_shapes),
    "model.tcn_dilations": ([1, 3, 9], _model_shapes),
    "model.svm_alpha": (0.1, _baseline),
    "model.svm_early_stopping": (False, _baseline),
    "train.scale_bite": (False, _baseline),
    "train.lr": (3e-3, _first_update),
    "train.lr_schedule": ("exponential", _schedule),
    "train.lr_decay_steps": (10, _schedule),
    "train.lr_decay_rate": (0.9, _schedule),
    "train.batch_size": (4, _first_update),
    "train.max_epochs": (2, _stopping),
    "train.patience": (4, _stopping),
    "train.criterion": ("val_f1", _stopping),
    "train.checkpoint_criterion": ("val_f1", _stopping),
    "train.val_fraction": (0.5, _plans),
    "train.val_split": ("sessions", _plans),
    "train.scale": ("minmax", _scaler),
    "train.seed": (5, _init_state),
    "train.prior_bias": (True, _init_state),
    "train.class_weight": ("balanced", _init_state),
    "exec.strategy": ("sequential", _programs),
    "exec.fold_chunk": (2, _programs),
    "exec.memory_gib": (1e-6, _programs),
    "exec.epoch_driver": ("loop", _programs),
    "exec.conv_impl": ("lax", _programs),
    "exec.conv_precision": ("bfloat16", _programs),
    "exec.eval_batch": (8, _programs),
    "exec.checkpoint_every": (0, _saves),
    "exec.cpus_per_task": (3, _ray_request),
    "exec.task_memory_gib": (2.5, _ray_request),
    "exec.remat": ("full", _epoch_plan),
    "data.bite_alignment": ("reference", _val_scores),
    "train.validation": ("test-session", _plans),
    "train.scaler_granularity": ("frame-column", _scaler_fit),
    "train.scaler_fit": ("all", _scaler_fit),
    "train.val_loss_l2": (True, _val_scores),
    "train.checkpoint_f1": ("batch-mean", _val_scores),
    "train.adam_eps": (10.0, _first_update),
}
# settings whose base value the probe needs changed first (the tiny preset's value is the probe's "off")
_TCN = {"model.name": "triplet-tcn"}
# the probes that run a whole `loso` watch its programs and saves, which one epoch per fold shows as
# well as the tiny preset's three
_ONE_EPOCH = {"train.max_epochs": 1}
BASE = {
    **{k: _ONE_EPOCH for k, (_, probe) in PROBES.items() if probe in (_programs, _saves)},
    "train.lr_decay_steps": {"train.lr_schedule": "exponential"},
    "train.lr_decay_rate": {"train.lr_schedule": "exponential"},
    "model.l2_dense": {"model.l2": 0.5},
    "model.svm_alpha": {"model.name": "svm"},
    "model.svm_early_stopping": {"model.name": "svm"},
    "train.scale_bite": {"model.name": "svm"},
    "model.tcn_filters": _TCN,
    "model.tcn_kernel": _TCN,
    "model.tcn_dilations": _TCN,
    "train.patience": {"train.max_epochs": 10},
    "train.max_epochs": {"train.patience": 10},
    "train.criterion": {"train.max_epochs": 10},
    "train.checkpoint_criterion": {"train.max_epochs": 10},
    "train.scaler_granularity": {"train.scale": "minmax"},
    "train.scaler_fit": {"train.scale": "minmax"},
    "train.val_loss_l2": {"model.l2": 0.05},
    "train.checkpoint_f1": {"train.batch_size": 4},
}


class ReadBack(AssertionError):
    pass


@contextlib.contextmanager
def _no_read_back():
    """Inside: reading a field of a settings section from this test module (a probe reading its
    setting back, or taking a value to hand on itself) raises ReadBack; project code reads freely."""
    here = __file__
    names = {cls: {f.name for f in dataclasses.fields(cls)} for cls in C.SECTIONS.values()}
    saved = {cls: cls.__dict__.get("__getattribute__") for cls in names}

    def guard(cls):
        def __getattribute__(self, name):
            if name in names[cls] and sys._getframe(1).f_code.co_filename == here:
                raise ReadBack(f"a probe read {cls.__name__}.{name} itself")
            return object.__getattribute__(self, name)

        return __getattribute__

    for cls in names:
        cls.__getattribute__ = guard(cls)
    try:
        yield
    finally:
        for cls, old in saved.items():
            if old is None:
                del cls.__getattribute__
            else:
                cls.__getattribute__ = old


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
    with _no_read_back():
        a, b = _observed(probe, cache, run0, exe0), _observed(probe, cache, run1, exe1)
    assert not _equal(a, b), f"{key}={alt!r} changed nothing: {a!r}"


_OBSERVED: dict = {}


def _observed(probe, cache, run, exe):
    """probe(cache, run, exe), computed once per (probe, cache, run, exe): the fields that share a
    base configuration share its observation (the configs are frozen, so equal keys mean equal runs)."""
    key = (probe.__name__, str(cache), run, exe)
    if key not in _OBSERVED:
        _OBSERVED[key] = probe(cache, run, exe)
    return _OBSERVED[key]


def test_a_probe_that_reads_its_setting_back_is_refused(cache):
    run, exe = _run()
    with _no_read_back(), pytest.raises(ReadBack, match="TrainConfig.lr"):
        (lambda c, r, e: r.train.lr)(cache, run, exe)
    with _no_read_back(), pytest.raises(ReadBack, match="ExecConfig.checkpoint_every"):
        (lambda c, r, e: bool(e.checkpoint_every))(cache, run, exe)
    with _no_read_back(), pytest.raises(ReadBack, match="DataConfig.fps"):
        (lambda c, r, e, name="fps": getattr(r.data, name))(cache, run, exe)
    with _no_read_back():  # project code reads the settings it is handed
        assert _windows(cache, run, exe)[2] == 30
    assert run.train.lr > 0  # and outside, the guard is gone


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
    assert canonical_key("batch-size") == "train.batch_size"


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
    assert set(PRESETS) == {"tiny", "quick", "paper", "reference", "reference-as-ran"}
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
    # the demo's neural models: batch 32, early stopping within a 60-epoch cap; the SoNNETs at lr 3e-3
    assert (quick.train.batch_size, quick.train.max_epochs, quick.train.patience, quick.train.lr) == (32, 60, 4, 3e-3)
    tcn = resolve("quick", "triplet-tcn")[0].train
    assert tcn == dataclasses.replace(quick.train, lr=1e-3)
    assert resolve("quick", "couplet-sonnet")[0].train == quick.train
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve("huge", "svm")


def test_run_key_is_the_run_config_alone():
    run, exe = resolve("tiny", "triplet-tcn")
    other_exec = dataclasses.replace(exe, strategy="sequential", fold_chunk=3, conv_impl="im2col")
    assert run_key(run) == run_key(RunConfig.from_dict(json.loads(json.dumps(run.to_dict()))))
    assert other_exec != exe  # exec settings are not part of the key: nothing to compare them with
    assert run_key(run) != run_key(override(run, "train.lr=0.5"))
    # a baseline's key ignores what it does not read
    svm, _ = resolve("tiny", "svm")
    assert run_key(svm) == run_key(override(svm, "train.lr=0.5", "model.w=3")) != run_key(override(svm, "gamma=3"))
    af, _ = resolve("tiny", "always-feed")
    assert run_key(af) == run_key(override(af, "gamma=3", "train.seed=9")) != run_key(override(af, "drop=gaze"))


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
        run_loso(cache, override(run, "gamma=3"), tmp_path / "r", exe, quiet=True)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(OutputError, match="not a sonnet-jax run"):
        run_loso(cache, run, tmp_path / "mine", exe, quiet=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_describe_keys_lists_every_field_with_its_doc():
    text = describe_keys()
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
