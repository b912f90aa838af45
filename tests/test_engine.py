"""The trainer's device programs (sonnet_jax/train/program.py): built and jitted once per Engine, the
stacked train state donated to the epoch (XLA aliases it to the new state, the caller's copy is gone),
and the frozen FoldData holding the arrays and the scalers fitted on training windows only."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.windows import build_windows
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train import folddata
from sonnet_jax.train.engine import Engine
from sonnet_jax.train.folds import epoch_batches, plan_folds
from tests.toy_model import Toy


@pytest.fixture
def windows(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    cache = build_windows(root, tmp_path / "cache", fps=5.0)
    return load_windows(cache, FeatureSpec.from_drop(("speaking",), fps=5.0))


def _epoch_args(eng, w, k=2, steps=2):
    plans = plan_folds(w.session, seed=0)[:k]
    st = jax.tree_util.tree_map(
        lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *[eng.init_fold(p.fold_id, p.train_idx) for p in plans]
    )
    scs = [eng.fit_scaler(p.train_idx) for p in plans]
    sc = tuple(jnp.asarray(np.stack([s[i] for s in scs])) for i in (0, 1))
    B = eng.tcfg.batch_size
    idx = np.stack([epoch_batches(p, seed=0, epoch=0, batch_size=B)[:steps] for p in plans], 1)
    return st, sc, idx, np.ones(idx.shape[:2], bool), [p.fold_id for p in plans], [0] * k


@pytest.mark.parametrize("driver", ["scan", "loop"])
def test_the_epoch_donates_the_train_state(windows, driver):
    """The compiled epoch (or step) aliases its state input to its state output, and a call deletes the
    caller's state buffers (XLA wrote the new state into them); the loss and the new state are live."""
    w, spec = windows
    run, exe = resolve("tiny", "triplet-sonnet", {"train.batch_size": 8, "exec.epoch_driver": driver})
    eng = Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)
    st, sc, idx, active, fold_ids, epochs = _epoch_args(eng, w)
    new, loss = eng.run_epoch(st, sc, idx, active, fold_ids, epochs)
    name = "epoch" if driver == "scan" else "step"
    (compiled,) = [v for k, v in eng._cache.items() if k[0] == name]
    assert "input_output_alias" in compiled.as_text()
    leaves = jax.tree_util.tree_leaves(st)
    assert leaves and all(a.is_deleted() for a in leaves)  # every leaf of the state, class weights included
    assert not any(a.is_deleted() for a in jax.tree_util.tree_leaves(new)) and np.isfinite(np.asarray(loss)).all()
    assert not any(a.is_deleted() for a in sc)  # the scaler is read, not donated
    with pytest.raises(ValueError, match="deleted or donated"):
        eng.run_epoch(st, sc, idx, active, fold_ids, epochs)


def test_the_programs_are_jitted_once_and_compiled_once_per_shape(windows):
    """The programs are built with the Engine; epochs of the same shapes reuse one executable, a new
    slot count compiles one more."""
    w, spec = windows
    run, exe = resolve("tiny", "triplet-sonnet", {"train.batch_size": 8})
    eng = Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=False)
    epoch = eng.programs.epoch
    st, sc, idx, active, fold_ids, epochs = _epoch_args(eng, w)
    for _ in range(3):
        st, _ = eng.run_epoch(st, sc, idx, active, fold_ids, epochs)
    assert eng.programs.epoch is epoch and [k[0] for k in eng._cache] == ["epoch"]
    one = _epoch_args(eng, w, k=1)
    eng.run_epoch(*one)
    assert [k[0] for k in eng._cache] == ["epoch", "epoch"]


def test_fold_data_is_frozen_and_fits_training_windows_only(windows):
    """load_fold_data: one scaler per plan, fitted on its training windows (never its test session's);
    the object is read only."""
    w, spec = windows
    run, _ = resolve("tiny", "triplet-tcn", {"train.scale": "minmax"})
    plans = plan_folds(w.session, seed=0)
    data = folddata.load_fold_data(w, spec, run, plans[:2])
    assert set(data.scalers) == {p.fold_id for p in plans[:2]}
    x = np.asarray(w.x)
    for p in plans[:2]:
        lo, hi = data.scalers[p.fold_id]
        np.testing.assert_array_equal(lo, x[p.train_idx].min(axis=(0, 2)))
        np.testing.assert_array_equal(hi, x[p.train_idx].max(axis=(0, 2)))
        assert not np.array_equal(lo, x[np.concatenate([p.train_idx, p.test_idx])].min(axis=(0, 2)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        data.scale = False
    with pytest.raises(TypeError):
        data.scalers[99] = data.scalers[plans[0].fold_id]
    # a fold outside the plans is fitted by the same function when asked
    p = plans[2]
    np.testing.assert_array_equal(data.scaler(p.fold_id, p.train_idx)[0], x[p.train_idx].min(axis=(0, 2)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["couplet-sonnet", "triplet-tcn"])
def test_a_folds_init_is_the_models_init_of_its_key_in_one_program(windows, name):
    """init_fold's variables are the model's own init (run op by op here) of the fold's key, and a
    second fold reuses the one compiled init program (no trace of the model's layers again)."""
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train import engine as E

    w, spec = windows
    run, exe = resolve("tiny", name, {"data.fps": 5.0})
    eng = Engine(get_model(name), run, spec, np.asarray(w.x), w.bite, w.label, exe=exe)
    E._jitted_init.cache_clear()
    got = eng.init_fold(3)
    key = jax.random.fold_in(jax.random.fold_in(eng.base_key, 3), 0x1417)
    want = eng.model.init(key, run.model, spec, **eng.model_kw)
    assert jax.tree_util.tree_structure(want["params"]) == jax.tree_util.tree_structure(got.params)
    for a, b in zip(jax.tree_util.tree_leaves(want["params"]), jax.tree_util.tree_leaves(got.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)
    for a, b in zip(jax.tree_util.tree_leaves(want["batch_stats"]), jax.tree_util.tree_leaves(got.batch_stats)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    fn = E._jitted_init(eng.model, run.model, spec, tuple(sorted(eng.model_kw.items())))
    traced = fn._cache_size()
    other = eng.init_fold(4)
    assert fn._cache_size() == traced == 1
    assert not np.array_equal(np.asarray(other.params["out"]["kernel"]), np.asarray(got.params["out"]["kernel"]))
