"""Grid batching: a (gamma, lr) grid trained in one batched program with the folded bite rows must
equal each point trained alone with the literal gamma repeat (same seed: same batches, inits and
dropout keys), in parameters, validation losses and test metrics."""

import json

import jax
import numpy as np
import pytest

from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.windows import build_windows
from sonnet_jax.models.registry import get_model
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.engine import Engine, evaluate_folds
from sonnet_jax.train.folded_gamma import fold_bite_rows, foldable, unfold_bite_rows
from sonnet_jax.train.folds import GridPoint, plan_folds
from sonnet_jax.train.scheduler import train_folds

GRID = [GridPoint(1, 3e-3), GridPoint(6, 1e-3), GridPoint(6, 3e-3)]


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    from tests.conftest import make_sessions

    root = tmp_path_factory.mktemp("grid") / "sessions"
    make_sessions(root)
    cache = build_windows(root, root.parent / "cache", fps=5.0)
    return load_windows(cache, FeatureSpec.from_drop(("speaking", "face"), fps=5.0))


def test_fold_unfold_roundtrip():
    rng = np.random.default_rng(0)
    k = rng.normal(size=(5 + 2 * 4, 3)).astype(np.float32)
    params = {"out": {"kernel": k, "bias": np.zeros(3, np.float32)}}
    f = fold_bite_rows(params, "out", 4)
    assert f["out"]["kernel"].shape == (7, 3)
    np.testing.assert_allclose(f["out"]["kernel"][-2:], k[5:].reshape(4, 2, 3).sum(0), rtol=1e-6)
    # unfolding the untouched sum gives back the literal init exactly (up to rounding)
    back = unfold_bite_rows(f, "out", 4, params)
    np.testing.assert_allclose(back["out"]["kernel"], k, rtol=1e-5, atol=1e-6)
    # a moved sum spreads its change evenly over the copies
    moved = {"out": {"kernel": f["out"]["kernel"].at[-2:].add(4.0), "bias": params["out"]["bias"]}}
    np.testing.assert_allclose(
        unfold_bite_rows(moved, "out", 4, params)["out"]["kernel"][5:], k[5:] + 1.0, rtol=1e-5, atol=1e-5
    )
    # gamma 0: no bite rows in the literal layout, two zero rows folded
    z = fold_bite_rows({"out": {"kernel": k[:5], "bias": params["out"]["bias"]}}, "out", 0)
    np.testing.assert_array_equal(z["out"]["kernel"][-2:], 0.0)


def _tiny(name, **sets):
    return resolve("tiny", name, {"data.fps": 5.0, **sets})


def test_literal_engine_refuses_a_gamma_grid(windows):
    w, spec = windows
    run, exe = _tiny("triplet-tcn")
    eng = Engine(get_model("triplet-tcn"), run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)
    with pytest.raises(ValueError, match="folded_bite"):
        train_folds(eng, plan_folds(w.session, seed=0)[:1], n_slots=2, points=GRID[:2])


def test_folding_needs_an_optimiser_that_moves_equal_gradient_copies_alike():
    """The folding precondition checks the optimiser itself: the trainer's (Adam x schedule x the
    slot's lr), Adam and SGD with momentum move equal-gradient copies alike; weight decay, which
    reads the parameters, does not."""
    import optax

    from sonnet_jax.train.folded_gamma import moves_copies_alike
    from sonnet_jax.train.step import make_optimizer

    run, _ = _tiny("triplet-tcn", **{"train.lr_schedule": "exponential"})
    assert moves_copies_alike(make_optimizer(run.train))
    assert moves_copies_alike(optax.adam(1e-3)) and moves_copies_alike(optax.sgd(0.1, momentum=0.9))
    assert not moves_copies_alike(optax.adamw(1e-3, weight_decay=0.1))
    assert not moves_copies_alike(optax.add_decayed_weights(1e-2))


def test_folding_needs_no_l2_on_the_bite_layer(windows):
    """L2 on the SoNNET's hidden Dense layers (model.l2_dense with model.l2 > 0) breaks the folded-gamma
    equivalence: the folded engine refuses it, and the sweep groups such points per gamma."""
    from sonnet_jax.sweep.config import Point
    from sonnet_jax.sweep.runners import grid_groups

    w, spec = windows
    ref, exe = _tiny("couplet-sonnet", **{"model.l2_dense": True})
    assert "l2_dense" in foldable(ref)
    assert (
        foldable(_tiny("couplet-sonnet")[0]) is None
        and foldable(_tiny("couplet-tcn", **{"model.l2_dense": True})[0]) is None
    )
    with pytest.raises(ValueError, match="folding precondition"):
        Engine(
            get_model("couplet-sonnet"),
            ref,
            spec,
            np.asarray(w.x),
            w.bite,
            w.label,
            exe=exe,
            scale=False,
            folded_bite=True,
        )
    pts = [
        Point(f"p{i}", {"model": "couplet-sonnet", "model.gamma": g, "train.lr": lr, "model.l2_dense": True}, i)
        for i, (g, lr) in enumerate([(1, 1e-3), (1, 3e-3), (4, 1e-3), (4, 3e-3)])
    ]
    assert [[p.name for p in g] for g in grid_groups(pts, "tiny")] == [["p0", "p1"], ["p2", "p3"]]
    plain = [Point(p.name, {k: v for k, v in p.params.items() if k != "model.l2_dense"}, p.index) for p in pts]
    assert [[p.name for p in g] for g in grid_groups(plain, "tiny")] == [["p0", "p1", "p2", "p3"]]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-tcn", "couplet-sonnet"])
def test_grid_batched_equals_literal_points(windows, name):
    w, spec = windows
    sets = {
        "train.max_epochs": 3,
        "train.patience": 3,
        "train.batch_size": 16,
        "train.class_weight": "balanced",
        "train.prior_bias": True,
    }
    run, exe = _tiny(name, **sets)
    plans = plan_folds(w.session, seed=0)
    x = np.asarray(w.x)
    scale = "tcn" in name
    # SoNNET: eval-mode BN reads running means of noisy biases (below); 5.0e-3 measured
    vtol = 1e-4 if "tcn" in name else 1e-2
    grid_eng = Engine(get_model(name), run, spec, x, w.bite, w.label, exe=exe, scale=scale, folded_bite=True)
    # 5 slots for 12 tasks: refills and compaction mix points inside one batch
    res, curves = train_folds(grid_eng, plans, n_slots=5, points=GRID)
    assert [r.task for r in res] == sorted((h, p.fold_id) for h in range(len(GRID)) for p in plans)
    grid_metrics, grid_probs = evaluate_folds(grid_eng, res, n_slots=5)
    for h, hp in enumerate(GRID):
        run_h, _ = _tiny(name, **sets, **{"model.gamma": hp.gamma, "train.lr": hp.lr})
        eng = Engine(get_model(name), run_h, spec, x, w.bite, w.label, exe=exe, scale=scale)
        ref, ref_curves = train_folds(eng, plans, n_slots=len(plans))
        ref_metrics, ref_probs = evaluate_folds(eng, ref, n_slots=len(plans))
        mine = [r for r in res if r.point == h]
        assert all(r.hyper == hp for r in mine)
        for a, b in zip(mine, ref):
            assert a.plan.fold_id == b.plan.fold_id and a.best_epoch == b.best_epoch
            assert a.best_val_loss == pytest.approx(b.best_val_loss, rel=vtol, abs=1e-5)
            la, lb = jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)
            assert [x.shape for x in la] == [x.shape for x in lb]  # literal layout: 2 * gamma bite rows
            if "tcn" in name:
                # Parameters only for the TCN: the SoNNET wiring has biases whose gradient is float
                # noise (BN -> maxpool -> BN in training mode: bn_b3 of the Couplet, bn_cr1 of the
                # Triplet; conv/dense biases before ReLU -> pool -> BN nearly so), which Adam scales up
                # to full steps, so any change of float order moves them without changing the
                # function (docs/models.md). Predictions are the oracle there.
                for u, v in zip(la, lb):
                    np.testing.assert_allclose(u, v, rtol=2e-3, atol=2e-4)
        sl = slice(h * len(plans), (h + 1) * len(plans))
        for pa, pb in zip(grid_probs[sl], ref_probs):
            # SoNNET noise biases: 2.05e-3 and 3.3e-3 measured, at two float orders of the same model's gradient
            np.testing.assert_allclose(pa, pb, atol=6e-3)
        for a, b in zip(grid_metrics[sl], ref_metrics):
            assert a["session"] == b["session"]
            for m in ("accuracy", "f1", "nmcc"):
                assert a[m] == pytest.approx(b[m], abs=1e-6)
        vl = sorted((c["fold_id"], c["epoch"], c["val_loss"]) for c in curves if c["point"] == h)
        vr = sorted((c["fold_id"], c["epoch"], c["val_loss"]) for c in ref_curves)
        assert [v[:2] for v in vl] == [v[:2] for v in vr]
        np.testing.assert_allclose([v[2] for v in vl], [v[2] for v in vr], rtol=vtol, atol=1e-5)
    # the points really differ (the grid is not one model trained three times)
    assert grid_metrics[0]["nmcc"] != grid_metrics[len(plans)]["nmcc"] or not np.allclose(
        res[0].variables["params"]["out"]["bias"], res[len(plans)].variables["params"]["out"]["bias"]
    )


# ------------------------------------------------------------------------------------------------
# the sweep driver: grid points of one model as one batched job, same table, resumable
# ------------------------------------------------------------------------------------------------
class Killed(Exception):
    pass


def _sweep_cfg(cache):
    from sonnet_jax import sweep as S

    return S.sweep_from_dict(
        {
            "name": "gb",
            "preset": "tiny",
            "data": {"source": str(cache)},
            "grid": {"model": ["triplet-tcn", "always-feed"], "gamma": [1, 4], "lr": [3e-3, 1e-3]},
            "options": {"max_epochs": 3, "patience": 3},
        }
    )


@pytest.fixture(scope="module")
def sweep_cache(tmp_path_factory):
    from tests.conftest import make_sessions

    root = tmp_path_factory.mktemp("gbsweep")
    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


@pytest.mark.slow
def test_sweep_batches_grid_same_table_and_resumes(sweep_cache, tmp_path, monkeypatch):
    import pandas as pd

    import sonnet_jax.train.runners as run_mod
    from sonnet_jax import sweep as S

    calls = {"grid": 0, "loso": 0}
    import sonnet_jax.sweep.runners as sweep_run  # the sweep calls the runs through its own module

    real_grid, real_loso = sweep_run.run_loso_grid, sweep_run.run_loso

    def spy_grid(*a, **k):
        calls["grid"] += 1
        return real_grid(*a, **k)

    def spy_loso(*a, **k):
        calls["loso"] += 1
        return real_loso(*a, **k)

    monkeypatch.setattr(sweep_run, "run_loso_grid", spy_grid)
    monkeypatch.setattr(sweep_run, "run_loso", spy_loso)
    batched = S.run_sweep(_sweep_cfg(sweep_cache), tmp_path / "batched", quiet=True)
    assert not batched["failed"] and len(batched["ran"]) == 5
    assert calls == {"grid": 1, "loso": 1}  # 4 TCN points in one job, always-feed alone
    calls.update(grid=0, loso=0)
    single = S.run_sweep(_sweep_cfg(sweep_cache), tmp_path / "single", quiet=True, batch_grid=False)
    assert calls == {"grid": 0, "loso": 5} and not single["failed"] and len(single["ran"]) == 5
    key = ["point", "session"]
    a = S.read_results(tmp_path / "batched").sort_values(key).reset_index(drop=True)
    b = S.read_results(tmp_path / "single").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(a[key + ["best_epoch", "epochs"]], b[key + ["best_epoch", "epochs"]])
    for m in ("accuracy", "f1", "nmcc"):
        np.testing.assert_allclose(a[m], b[m], atol=1e-6)
    np.testing.assert_allclose(a["val_loss"], b["val_loss"], rtol=1e-4)
    for p in batched["points"]:  # each point's run dir is what run_loso writes
        ca = json.loads((tmp_path / "batched" / "points" / p.name / "config.json").read_text())
        cb = json.loads((tmp_path / "single" / "points" / p.name / "config.json").read_text())
        for c in (ca, cb):
            c.pop("versions"), c.pop("cache")
        assert ca == cb

    # killed mid-group (after the second epoch's resume checkpoint), restarted: same table, nothing lost
    real_save = run_mod.RunDir.save_state
    n = {"saves": 0}

    def save_then_die(self, state):
        real_save(self, state)
        n["saves"] += 1
        if n["saves"] == 2:
            raise Killed

    monkeypatch.setattr(run_mod.RunDir, "save_state", save_then_die)
    first = S.run_sweep(_sweep_cfg(sweep_cache), tmp_path / "killed", quiet=True)
    assert len(first["failed"]) == 4 and n["saves"] == 2
    groups = list((tmp_path / "killed" / "groups").iterdir())
    assert len(groups) == 1 and (groups[0] / "state" / "LATEST.json").exists()
    monkeypatch.setattr(run_mod.RunDir, "save_state", real_save)
    again = S.run_sweep(_sweep_cfg(sweep_cache), tmp_path / "killed", quiet=True)
    assert not again["failed"] and sorted(again["ran"]) == sorted(p["point"] for p in first["failed"])
    c = S.read_results(tmp_path / "killed").sort_values(key).reset_index(drop=True)
    pd.testing.assert_frame_equal(c[key + ["best_epoch", "epochs"]], a[key + ["best_epoch", "epochs"]])
    np.testing.assert_allclose(c["nmcc"], a["nmcc"], atol=1e-6)
    np.testing.assert_allclose(c["val_loss"], a["val_loss"], rtol=1e-4)
    assert not (groups[0] / "state").exists()  # the group's resume state goes when it completes
