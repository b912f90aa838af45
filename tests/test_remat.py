"""exec.remat (sonnet_jax/models/sonnet.py: remat_block): the SoNNET conv blocks recomputed in the
backward pass train the same function (equal weights, BN statistics and losses after the same steps)
through another compiled program that XLA plans in fewer bytes; ``auto`` turns it on where one fold's
step would not fit the memory budget, and a paper fold then plans within 8 GiB."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec


def _engine(tiny_data, remat: str, model="triplet-sonnet", **sets):
    from sonnet_jax.train.runners import load_run_data, make_engine

    _, cache = tiny_data
    run, exe = resolve("tiny", model, {"data.fps": 5.0, "exec.remat": remat, "model.dropout": 0.2, **sets})
    w, spec = load_run_data(cache, run)
    return make_engine(run, exe, spec, w), w, run


def _steps(eng, w, run):
    """Three optimiser steps of the first fold through the compiled epoch: the new state and losses."""
    import jax.numpy as jnp

    from sonnet_jax.train.folds import epoch_batches
    from sonnet_jax.train.runners import fold_plans

    p = fold_plans(w, run)[0]
    st = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], eng.init_fold(p.fold_id, p.train_idx))
    sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
    bt = epoch_batches(p, seed=0, epoch=0, batch_size=run.train.batch_size)[:3]
    act = np.ones((len(bt), 1), bool)
    args = (st, sc, eng.x, eng.bite, eng.y, jnp.asarray(bt[:, None]), jnp.asarray(act))
    text = eng.programs.epoch.lower(*args, jnp.zeros(1, jnp.int32), jnp.zeros(1, jnp.int32)).as_text("hlo")
    new, loss = eng.run_epoch(st, sc, bt[:, None], act, [p.fold_id], [0])
    return new, np.asarray(loss), text


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["conv", "full"])
def test_remat_trains_the_same_function_through_another_program(tiny_data, mode):
    base, w, run = _engine(tiny_data, "off")
    other, _, _ = _engine(tiny_data, mode)
    assert (base.remat, other.remat) == ("off", mode)
    n0, l0, t0 = _steps(base, w, run)
    n1, l1, t1 = _steps(other, w, run)
    assert t1 != t0  # another program (test_remat_plans_fewer_bytes: what it changes)
    np.testing.assert_allclose(l1, l0, rtol=1e-5, atol=1e-6)
    moved = 0.0
    for a, b, c in zip(*(jax.tree_util.tree_leaves(t) for t in (n0.params, n1.params, base.init_fold(0).params))):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6)
        moved = max(moved, float(np.abs(np.asarray(a)[0] - np.asarray(c)).max()))
    assert moved > 1e-6  # the steps changed the weights: equal weights are not two untouched inits
    for a, b in zip(jax.tree_util.tree_leaves(n0.batch_stats), jax.tree_util.tree_leaves(n1.batch_stats)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_remat_plans_fewer_bytes(tiny_data):
    """XLA's own plan of one fold's epoch (compile only) at a batch where the activations dominate:
    keeping a block's inputs only (full) < also its conv's output (conv) < everything (off)."""
    sets = {"train.batch_size": 64, "model.w": 0.5}
    plans = {m: _engine(tiny_data, m, **sets)[0].epoch_memory_bytes(1, 2) for m in ("off", "conv", "full")}
    assert plans["full"] < plans["conv"] < 0.75 * plans["off"], plans


@pytest.mark.slow
def test_paper_fold_plans_within_8_gib_under_auto_on_a_16_gb_node():
    """One paper-recipe Triplet-SoNNET fold step (w = 2, B = 128, 90 x 173 windows), compiled only:
    without remat XLA plans more than 8 GiB; with a 16 GB node's budget (60 %) auto picks a remat
    mode and the same step plans within 8 GiB."""
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train.engine import Engine

    run, _ = resolve("paper", "triplet-sonnet")
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(160, 3, spec.frames, spec.width)).astype(np.float32)
    bite, y = rng.uniform(0, 3, size=(160, 2)).astype(np.float32), (rng.uniform(size=160) < 0.4).astype(np.int32)
    plans = {}
    for remat in ("off", "auto"):
        exe = resolve("paper", "triplet-sonnet", {"exec.remat": remat, "exec.memory_gib": 0.6 * 16e9 / 2**30})[1]
        eng = Engine(get_model("triplet-sonnet"), run, spec, x, bite, y, exe=exe, scale=False)
        plans[eng.remat] = eng.epoch_memory_bytes(1, 1)
    assert set(plans) == {"off", "full"}
    # 6.2 GiB: with the process (about 0.9 GB) and a few sessions' windows, under 8 GB resident
    assert plans["full"] <= 7 * 2**30 and plans["off"] > 8 * 2**30, {k: v / 2**30 for k, v in plans.items()}


def test_auto_remat_follows_the_memory_budget():
    from sonnet_jax.train.memory import resolve_remat, sonnet_fold_bytes

    run, exe = resolve("paper", "triplet-sonnet", {"exec.memory_gib": 64})
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    need = sonnet_fold_bytes(run, spec)
    assert 8 * 2**30 < need < 32 * 2**30  # a paper fold's step: XLA plans about 15 GB
    assert resolve_remat(run, exe, spec) == "off"
    assert resolve_remat(run, resolve("paper", "triplet-sonnet", {"exec.memory_gib": 9})[1], spec) == "full"
    tcn, exe8 = resolve("paper", "triplet-tcn", {"exec.memory_gib": 1})
    assert resolve_remat(tcn, exe8, spec) == "off"  # only the SoNNET's blocks are checkpointed
