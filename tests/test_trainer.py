import jax
import numpy as np
import pytest

from sonnet_jax.config import ConfigError
from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.windows import build_windows
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.engine import Engine, evaluate_folds
from sonnet_jax.train.folddata import fit_minmax
from sonnet_jax.train.folds import epoch_batches, plan_folds
from sonnet_jax.train.scheduler import train_folds
from tests.toy_model import Toy


@pytest.fixture
def windows(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    cache = build_windows(root, tmp_path / "cache", fps=5.0)
    return load_windows(cache, FeatureSpec.from_drop(("speaking",), fps=5.0))


def tiny(model="triplet-sonnet", **sets):
    """(RunConfig, ExecConfig) of `model` at the tiny preset with `sets` ({"train.lr": ...})."""
    return resolve("tiny", model, sets)


def _train(w, spec, strategy, n_slots, scale=False, **sets):
    run, exe = tiny(
        **{"exec.strategy": strategy, "train.max_epochs": 4, "train.patience": 2, "train.batch_size": 8, **sets}
    )
    eng = Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=scale)
    plans = plan_folds(w.session, seed=run.train.seed)
    res, curves = train_folds(eng, plans, n_slots=n_slots)
    per_fold, _ = evaluate_folds(eng, res, n_slots=n_slots)
    return res, curves, per_fold


def test_folds_never_see_their_test_session(windows):
    w, _ = windows
    plans = plan_folds(w.session, seed=0)
    assert [p.test_session for p in plans] == w.sessions
    for p in plans:
        assert set(w.session[p.test_idx]) == {p.test_session}
        assert p.test_session not in set(w.session[p.train_idx]) | set(w.session[p.val_idx])
        assert not set(p.train_idx) & set(p.val_idx)
        assert len(p.train_idx) + len(p.val_idx) + len(p.test_idx) == len(w)
        assert abs(len(p.val_idx) - 0.2 * (len(w) - len(p.test_idx))) <= 1
    sess = plan_folds(w.session, seed=0, val_split="sessions")
    for p in sess:
        assert not set(w.session[p.val_idx]) & set(w.session[p.train_idx])


def test_epoch_batches_cover_every_window(windows):
    w, _ = windows
    p = plan_folds(w.session, seed=0)[0]
    b0 = epoch_batches(p, seed=0, epoch=0, batch_size=8)
    b1 = epoch_batches(p, seed=0, epoch=1, batch_size=8)
    assert set(b0.ravel()) == set(p.train_idx) and b0.shape[1] == 8
    assert not np.array_equal(b0, b1)  # a fresh permutation each epoch
    np.testing.assert_array_equal(b0, epoch_batches(p, seed=0, epoch=0, batch_size=8))


@pytest.mark.slow
@pytest.mark.parametrize("scale", [False, True])
def test_vmap_equals_sequential(windows, scale):
    w, spec = windows
    rv, cv, mv = _train(w, spec, "vmap", n_slots=2, scale=scale)  # 2 slots: refill + compaction exercised
    rs, cs, ms = _train(w, spec, "sequential", n_slots=1, scale=scale)
    assert [r.plan.fold_id for r in rv] == [r.plan.fold_id for r in rs]
    for a, b in zip(rv, rs):
        assert a.best_epoch == b.best_epoch and a.epochs_run == b.epochs_run
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-5)
    for a, b in zip(mv, ms):
        for k in ("accuracy", "f1", "nmcc"):
            assert a[k] == pytest.approx(b[k], abs=1e-6)
    assert len(cv) == len(cs)


def test_scaler_sees_training_windows_only(windows):
    w, _ = windows
    p = plan_folds(w.session, seed=0)[0]
    x = np.array(w.x)
    lo, hi = fit_minmax(x, p.train_idx)
    x[p.test_idx] *= 1000.0
    x[p.val_idx] *= -1000.0
    lo2, hi2 = fit_minmax(x, p.train_idx)
    np.testing.assert_array_equal(lo, lo2)
    np.testing.assert_array_equal(hi, hi2)
    assert np.allclose(lo, x[p.train_idx].min(axis=(0, 2)))


@pytest.mark.slow
def test_early_stopping_keeps_best_and_stops(windows):
    w, spec = windows
    res, curves, _ = _train(w, spec, "vmap", n_slots=4)
    for r in res:
        c = [x for x in curves if x["fold_id"] == r.plan.fold_id]
        assert len(c) == r.epochs_run <= 4
        losses = [x["val_loss"] for x in c]
        assert r.best_epoch == int(np.argmin(losses))
        if r.epochs_run < 4:  # stopped early: patience epochs without improvement
            assert r.epochs_run - 1 - r.best_epoch == 2


class Killed(Exception):
    pass


@pytest.mark.slow
def test_killed_run_resumes_to_same_result(windows, tmp_path):
    from sonnet_jax.train.rundir import RunDir
    from sonnet_jax.train.scheduler import Progress

    w, spec = windows
    run, exe = tiny(**{"train.max_epochs": 4, "train.patience": 2, "train.batch_size": 8})
    plans = plan_folds(w.session, seed=0)

    def engine():
        return Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)

    ref, ref_curves = train_folds(engine(), plans, n_slots=2)

    rd = RunDir(tmp_path / "run")
    rd.path.mkdir()
    saves = {"n": 0}

    def save_then_die(state):
        rd.save_state(state)
        saves["n"] += 1
        if saves["n"] == 3:
            raise Killed

    with pytest.raises(Killed):
        train_folds(engine(), plans, n_slots=2, progress=Progress(on_fold_done=rd.save_fold, save_state=save_then_die))
    done = rd.load_done(plans)
    state = rd.load_state()
    assert state is not None and len(done) < len(plans)
    res, curves = train_folds(
        engine(),
        plans,
        n_slots=2,
        resume=state,
        done=done,
        progress=Progress(on_fold_done=rd.save_fold, save_state=rd.save_state),
    )
    assert [r.plan.fold_id for r in res] == [r.plan.fold_id for r in ref]
    for a, b in zip(res, ref):
        assert (a.best_epoch, a.epochs_run) == (b.best_epoch, b.epochs_run)
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            np.testing.assert_allclose(la, lb, rtol=1e-5, atol=1e-6)
    key = lambda c: (c["fold_id"], c["epoch"])
    assert sorted(map(key, curves)) == sorted(map(key, ref_curves))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["triplet-sonnet", "couplet-tcn"])
def test_vmap_equals_sequential_real_models_tiny(sessions_dir, tmp_path, name):
    from sonnet_jax.models.registry import get_model

    root, _, _ = sessions_dir
    cache = build_windows(root, tmp_path / "cache", fps=5.0)
    w, spec = load_windows(cache, FeatureSpec.from_drop(("speaking", "face"), fps=5.0))
    out = {}
    for strategy in ("vmap", "sequential"):
        run, exe = tiny(
            name,
            **{
                "exec.strategy": strategy,
                "train.max_epochs": 2,
                "train.patience": 2,
                "train.batch_size": 16,
                "data.fps": 5.0,
            },
        )
        eng = Engine(get_model(name), run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale="tcn" in name)
        plans = plan_folds(w.session, seed=0)
        res, _ = train_folds(eng, plans, n_slots=len(plans))
        out[strategy] = (res, *evaluate_folds(eng, res, n_slots=len(plans)))
    (rv, mv, pv), (rs, ms, ps) = out["vmap"], out["sequential"]
    for a, b in zip(rv, rs):
        assert a.best_epoch == b.best_epoch
        if "tcn" in name:
            for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
                np.testing.assert_allclose(la, lb, rtol=2e-3, atol=2e-4)
        # SoNNET: a few biases get only float noise as gradient (docs/models.md, "Biases with a noise
        # gradient") and random-walk differently under another float order; compare what they feed
        # (the test predictions), as tests/test_grid_batch.py does
    for a, b in zip(pv, ps):
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-3)
    for a, b in zip(mv, ms):
        assert a["accuracy"] == pytest.approx(b["accuracy"], abs=1e-6)


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_weights(windows):
    """A run is a function of its RunConfig and ExecConfig: the same seed twice gives byte-identical
    weights, stopping epochs and test probabilities; another train.seed gives other weights."""
    from sonnet_jax.models.registry import get_model

    w, spec = windows

    def run_once(seed):
        run, exe = tiny("triplet-tcn", **{"train.seed": seed, "train.max_epochs": 2, "train.batch_size": 16})
        eng = Engine(get_model("triplet-tcn"), run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)
        plans = plan_folds(w.session, seed=run.train.seed)
        res, _ = train_folds(eng, plans, n_slots=2)
        _, probs = evaluate_folds(eng, res, n_slots=2)
        return res, probs

    (ra, pa), (rb, pb), (rc, _) = run_once(0), run_once(0), run_once(1)
    for a, b in zip(ra, rb):
        assert (a.plan.fold_id, a.best_epoch, a.epochs_run) == (b.plan.fold_id, b.best_epoch, b.epochs_run)
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            assert np.asarray(la).tobytes() == np.asarray(lb).tobytes()
    for a, b in zip(pa, pb):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    kernel = lambda r: np.asarray(r.variables["params"]["out"]["kernel"])
    assert not np.array_equal(kernel(ra[0]), kernel(rc[0]))


@pytest.mark.slow
def test_scan_and_loop_epoch_drivers_agree(windows):
    w, spec = windows
    rl, _, ml = _train(w, spec, "vmap", n_slots=3, **{"exec.epoch_driver": "loop"})
    rs, _, ms = _train(w, spec, "vmap", n_slots=3, **{"exec.epoch_driver": "scan"})
    for a, b in zip(rl, rs):
        assert a.best_epoch == b.best_epoch
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            np.testing.assert_allclose(la, lb, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["triplet-sonnet", "couplet-tcn"])
def test_prior_bias_starts_at_the_training_positive_rate(windows, name):
    """prior_bias: out bias = logit(positive rate of the fold's training windows), nothing else moves."""
    from sonnet_jax.models.registry import get_model

    w, spec = windows
    engines = {
        pb: Engine(
            get_model(name),
            tiny(name, **{"train.prior_bias": pb})[0],
            spec,
            np.asarray(w.x),
            w.bite,
            w.label,
            scale=False,
        )
        for pb in (False, True)
    }
    y = np.asarray(w.label)
    train_idx = np.nonzero(y == 1)[0][:9].tolist() + np.nonzero(y == 0)[0][:3].tolist()  # rate 0.75
    plain, prior = engines[False].init_fold(3, train_idx), engines[True].init_fold(3, train_idx)
    assert float(prior.params["out"]["bias"][0]) == pytest.approx(np.log(0.75 / 0.25), rel=1e-6)
    assert float(plain.params["out"]["bias"][0]) != pytest.approx(np.log(3.0))
    # every other leaf is the same initialisation
    pa = jax.tree_util.tree_leaves_with_path(plain.params)
    pb_ = dict(jax.tree_util.tree_leaves_with_path(prior.params))
    for path, leaf in pa:
        if "out" not in jax.tree_util.keystr(path):
            np.testing.assert_array_equal(leaf, pb_[path])
    # no training indices (e.g. a template): the plain initialisation
    np.testing.assert_array_equal(engines[True].init_fold(3).params["out"]["bias"], plain.params["out"]["bias"])


@pytest.mark.slow
def test_balanced_class_weight_weights_the_loss(windows):
    """class_weight="balanced": per-fold (0.5/(1-p), 0.5/p) from the training labels; the step's loss
    is the weighted BCE; "none" keeps weight 1; validation loss weighted the same way."""
    from sonnet_jax.train.step import masked_mean_bce

    w, spec = windows
    y = np.asarray(w.label)
    train_idx = np.nonzero(y == 1)[0][:9].tolist() + np.nonzero(y == 0)[0][:3].tolist()  # p = 0.75
    engines = {
        cw: Engine(Toy, tiny(**{"train.class_weight": cw})[0], spec, np.asarray(w.x), w.bite, w.label, scale=False)
        for cw in ("none", "balanced")
    }
    st_b = engines["balanced"].init_fold(0, train_idx)
    np.testing.assert_allclose(st_b.class_w, [0.5 / 0.25, 0.5 / 0.75], rtol=1e-6)
    st_n = engines["none"].init_fold(0, train_idx)
    np.testing.assert_array_equal(st_n.class_w, [1.0, 1.0])
    xb = np.asarray(w.x[:8])
    yb = np.asarray(y[:8], np.float32)
    assert 0 < yb.sum() < 8
    key = jax.random.PRNGKey(0)
    sc = (np.zeros((3, spec.width), np.float32), np.ones((3, spec.width), np.float32))
    _, l_b = engines["balanced"].programs.fold_step(st_b, sc, xb, w.bite[:8], yb, key)
    _, l_n = engines["none"].programs.fold_step(st_n, sc, xb, w.bite[:8], yb, key)
    logits = np.asarray(
        Toy.apply(
            st_n.variables,
            engines["none"].programs.inputs(xb, w.bite[:8], sc),
            cfg=None,
            spec=spec,
            train=True,
            rng=key,
        )[0]
    )
    per = np.maximum(logits, 0) - logits * yb + np.log1p(np.exp(-np.abs(logits)))
    np.testing.assert_allclose(float(l_n), per.mean(), rtol=1e-5)
    np.testing.assert_allclose(float(l_b), (per * np.where(yb == 1, 0.5 / 0.75, 0.5 / 0.25)).mean(), rtol=1e-5)
    vb = masked_mean_bce(logits[None], yb[None], np.ones((1, 8)), np.asarray(st_b.class_w)[None])
    np.testing.assert_allclose(vb[0], float(l_b), rtol=1e-5)
    # with balanced weights the prior the loss sees is 0.5: prior_bias starts the bias at 0
    from sonnet_jax.models.registry import get_model

    eng = Engine(
        get_model("couplet-tcn"),
        tiny("couplet-tcn", **{"train.class_weight": "balanced", "train.prior_bias": True})[0],
        spec,
        np.asarray(w.x),
        w.bite,
        w.label,
        scale=False,
    )
    assert abs(float(eng.init_fold(0, train_idx).params["out"]["bias"][0])) < 1e-6
    with pytest.raises(ConfigError, match="class_weight"):
        tiny(**{"train.class_weight": "inverse"})


@pytest.mark.parametrize(
    "impl,driver,warns",
    [("lax", "auto", True), ("lax", "scan", True), ("lax", "loop", False), ("auto", "auto", False)],
)
def test_engine_warns_about_slow_conv_paths_in_the_cpu_scan(windows, impl, driver, warns):
    import warnings

    from sonnet_jax.models.registry import get_model

    w, spec = windows
    run, exe = tiny("couplet-sonnet", **{"exec.conv_impl": impl, "exec.epoch_driver": driver})
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        Engine(get_model("couplet-sonnet"), run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=False)
    hits = [r for r in rec if "20-50x slower inside a scan" in str(r.message)]
    assert bool(hits) == (warns and jax.default_backend() == "cpu")


def test_stop_record_separates_stopping_and_checkpoint_criteria():
    from sonnet_jax.train.scheduler import StopRecord

    # validation loss improves at epochs 0 and 2; F1 is best at epoch 1
    epochs = [(0.70, 0.50), (0.72, 0.80), (0.65, 0.60), (0.66, 0.55), (0.69, 0.52)]
    same, split = StopRecord(), StopRecord()
    for vl, f1 in epochs:
        same.observe(vl, f1, "val_loss", "val_loss")
        split.observe(vl, f1, "val_loss", "val_f1")
    assert same.best_epoch == 2 and same.best_val_loss == 0.65
    assert split.best_epoch == 1 and split.best_val_f1 == 0.80 and split.best_val_loss == 0.72
    assert same.bad == split.bad == 2 and split.finished(patience=2, max_epochs=10)
    assert not StopRecord(bad=1, epoch=3).finished(patience=2, max_epochs=10)
    assert StopRecord(epoch=10).finished(patience=2, max_epochs=10)


@pytest.mark.slow
def test_checkpoint_criterion_keeps_the_best_f1_epoch(windows):
    w, spec = windows
    res, curves, _ = _train(
        w,
        spec,
        "vmap",
        n_slots=4,
        **{"train.checkpoint_criterion": "val_f1", "train.max_epochs": 5, "train.patience": 5},
    )
    for r in res:
        c = [x for x in curves if x["fold_id"] == r.plan.fold_id]
        f1 = [x["val_f1"] for x in c]
        assert r.best_epoch == int(np.argmax(f1)) and r.best_val_f1 == pytest.approx(max(f1))
        assert [x["epoch"] for x in c if x["improved"]][-1] == r.best_epoch


@pytest.mark.slow
def test_non_finite_loss_stops_with_the_fold_and_epoch(windows):
    from sonnet_jax.train.scheduler import TrainingError

    w, spec = windows
    x = np.array(w.x)
    plans = plan_folds(w.session, seed=0)
    x[plans[1].train_idx[:3]] = np.inf  # a few bad windows in one fold's training data (not in fold 0's test)
    run, exe = tiny(**{"train.max_epochs": 2, "train.batch_size": 8})
    eng = Engine(Toy, run, spec, x, w.bite, w.label, exe=exe, scale=False)
    with pytest.raises(TrainingError, match=r"fold \d\d, epoch 0: the loss is not finite"):
        train_folds(eng, plans, n_slots=len(plans))


def test_exponential_schedule_scales_the_adam_step():
    """train.lr_schedule="exponential": step t moves -lr * decay_rate ** (t / decay_steps) times Adam's
    direction (Keras ExponentialDecay, continuous), the constant schedule -lr times it; lr is the
    slot's own (injected) learning rate."""
    import jax.numpy as jnp
    import optax

    from sonnet_jax.train.folds import GridPoint
    from sonnet_jax.train.step import make_optimizer, with_point

    run, _ = tiny(**{"train.lr_schedule": "exponential", "train.lr_decay_steps": 4, "train.lr_decay_rate": 0.5})
    const, _ = tiny()
    p = {"w": jnp.ones(3)}
    plain = optax.scale_by_adam(eps=run.train.adam_eps)
    txs = {"exp": make_optimizer(run.train), "const": make_optimizer(const.train)}
    states = {k: with_point(tx.init(p), GridPoint(1, 2.0)) for k, tx in txs.items()}
    s2 = plain.init(p)
    for t in range(10):
        g = {"w": jnp.asarray([0.1, -0.3, 0.7]) * (t + 1)}
        u2, s2 = plain.update(g, s2, p)
        u_exp, states["exp"] = txs["exp"].update(g, states["exp"], p)
        u_const, states["const"] = txs["const"].update(g, states["const"], p)
        np.testing.assert_allclose(u_exp["w"], -2.0 * u2["w"] * 0.5 ** (t / 4), rtol=1e-6)
        np.testing.assert_allclose(u_const["w"], -2.0 * u2["w"], rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("point", ["tmp", "arrays", "book", "rename", "pointer", "cleanup"])
def test_kill_at_every_state_write_point_resumes_to_the_same_result(windows, tmp_path, monkeypatch, point):
    """A kill while the resume state is written (at each of its write points) leaves a run that
    resumes to the uninterrupted result; a leftover partial state is ignored and removed."""
    from sonnet_jax.train import rundir as R
    from sonnet_jax.train.scheduler import Progress

    w, spec = windows
    run, exe = tiny(**{"train.max_epochs": 4, "train.patience": 2, "train.batch_size": 8})
    plans = plan_folds(w.session, seed=0)

    def engine():
        return Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)

    ref, _ = train_folds(engine(), plans, n_slots=2)
    rd = R.RunDir(tmp_path / "run")
    rd.path.mkdir()
    calls = {"n": 0}

    def hook(where):
        if where == point:
            calls["n"] += 1
            if calls["n"] == 2:  # the second save dies here
                raise Killed

    monkeypatch.setattr(R, "FAULT_HOOK", hook)
    with pytest.raises(Killed):
        train_folds(engine(), plans, n_slots=2, progress=Progress(on_fold_done=rd.save_fold, save_state=rd.save_state))
    monkeypatch.setattr(R, "FAULT_HOOK", None)
    state = rd.load_state()
    assert state is not None  # the first save is complete whatever the second left behind
    assert sorted(e.name for e in rd.state.iterdir()) == sorted(["LATEST.json", R.RunDir(rd.path)._latest_name()])
    res, _ = train_folds(
        engine(),
        plans,
        n_slots=2,
        resume=state,
        done=rd.load_done(plans),
        progress=Progress(on_fold_done=rd.save_fold, save_state=rd.save_state),
    )
    for a, b in zip(res, ref):
        assert (a.best_epoch, a.epochs_run) == (b.best_epoch, b.epochs_run)
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            np.testing.assert_allclose(la, lb, rtol=1e-5, atol=1e-6)


def test_slots_compact_once_a_third_is_idle(windows):
    """No task pending: the batch shrinks to the live tasks once they fill at most 2/3 of the slots."""
    from sonnet_jax.train.scheduler import COMPACT_AT, SlotRun

    w, spec = windows
    run, exe = tiny(**{"train.batch_size": 8})
    eng = Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)  # a scaler per fold
    plans = plan_folds(w.session, seed=0)
    assert len(plans) >= 4 and COMPACT_AT == 2 / 3
    sr = SlotRun(eng, plans[:4], None)
    sr.start([(0, p.fold_id) for p in plans[:4]], 4)
    sr.slots[0] = None  # 3 of 4 live: kept
    sr.compact()
    assert len(sr.slots) == 4 and np.shape(sr.scaler[0])[0] == 4
    sr = SlotRun(eng, plans[:3], None)
    sr.start([(0, p.fold_id) for p in plans[:3]], 3)
    sr.slots[1] = None  # 2 of 3 live (half the slots would still hold them): compacted, their rows kept
    keep = [np.asarray(sr.scaler[0][k]) for k in (0, 2)]
    assert not np.array_equal(*keep)
    sr.compact()
    assert sr.slots == [(0, plans[0].fold_id), (0, plans[2].fold_id)]
    for a, b in zip(keep, np.asarray(sr.scaler[0])):
        np.testing.assert_array_equal(a, b)
    sr.slots[0] = None  # 1 of 2 live
    sr.compact()
    assert sr.slots == [(0, plans[2].fold_id)]
