"""The reference code's hidden behaviours as named switches (shared/reference/models.md, "What the
reference code did beyond its arguments"): each one reaches the computation, the default never does it."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.metrics import f1_score
from sklearn.preprocessing import MinMaxScaler

from sonnet_jax import config as C
from sonnet_jax.config import run_key
from sonnet_jax.data.windows import reference_bite_source
from sonnet_jax.overrides import override
from sonnet_jax.presets import as_ran_settings, resolve
from tests.conftest import tiny_cache, tiny_run


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory.mktemp("refsw"))


_run = tiny_run


def _engine(cache, run, exe):
    from sonnet_jax.train.runners import fold_plans, load_run_data, make_engine

    w, spec = load_run_data(cache, run)
    return make_engine(run, exe, spec, w), w, fold_plans(w, run)


def _slot(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], tree)


# ------------------------------------------------------------------------------ preset
def test_reference_as_ran_is_reference_plus_every_switch(capsys):
    for m in C.NEURAL_MODELS:
        ref, _ = resolve("reference", m)
        ran, _ = resolve("reference-as-ran", m)
        assert run_key(ran) == run_key(override(ref, *(f"{k}={v}" for k, v in as_ran_settings(m).items())))
        assert ran.train.max_epochs == 1000 and ran.train.adam_eps == 1e-7 and ran.train.val_loss_l2
        assert ran.train.checkpoint_f1 == "batch-mean"
        tcn = "tcn" in m
        assert (ran.train.validation == "test-session") == tcn
        assert (ran.train.scaler_granularity, ran.train.scaler_fit) == (
            ("frame-column", "all") if tcn else ("column", "train")
        )
        assert (ran.data.bite_alignment == "reference") == (not tcn)
        d = resolve("paper", m)[0]  # the defaults: every switch off
        assert (d.train.validation, d.data.bite_alignment, d.train.scaler_fit, d.train.checkpoint_f1) == (
            "split",
            "aligned",
            "train",
            "global",
        )
    from sonnet_jax.cli import main

    assert main(["config", "--preset", "reference-as-ran", "--model", "triplet-tcn"]) == 0
    out = json.loads(capsys.readouterr().out)["run"]
    assert out["train"]["validation"] == "test-session" and out["train"]["scaler_fit"] == "all"
    assert out["train"]["max_epochs"] == 1000 and out["train"]["val_loss_l2"] is True


# ------------------------------------------------------------------------------ validation on the test session
def _validated(cache, monkeypatch, run, exe):
    """Train every fold (sequential), recording per validation call {test session: windows validated}."""
    from sonnet_jax.train import scheduler as S

    eng, w, plans = _engine(cache, run, exe)
    seen, trained, current = [], [], {}
    orig_validate, orig_scores, orig_epoch = S.SlotRun.validate, eng.validation_scores, eng.run_epoch

    def validate(self):
        current["sessions"] = [self.plan(t).test_session if t is not None else None for t in self.slots]
        return orig_validate(self)

    def scores(st, scaler, vidx, vmask):
        for k, s in enumerate(current["sessions"]):
            if s is not None:
                seen.append((s, set(vidx[k][vmask[k]].tolist())))
        return orig_scores(st, scaler, vidx, vmask)

    def epoch(st, scaler, idx, active, fold_ids, epochs):
        trained.append((int(fold_ids[0]), set(np.asarray(idx)[np.asarray(active)].ravel().tolist())))
        return orig_epoch(st, scaler, idx, active, fold_ids, epochs)

    monkeypatch.setattr(S.SlotRun, "validate", validate)
    monkeypatch.setattr(eng, "validation_scores", scores)
    monkeypatch.setattr(eng, "run_epoch", epoch)
    S.train_folds(eng, plans, n_slots=len(plans))
    return w, plans, seen, trained


@pytest.mark.slow
def test_test_session_validation_reads_the_test_fold_and_the_default_never_does(cache, monkeypatch):
    w, plans, seen, trained = _validated(cache, *_run_args(monkeypatch, "split"))
    by = {p.test_session: p for p in plans}
    assert {s for s, _ in seen} == set(by) == {"01", "02"}
    for s, idx in seen:  # default: the fold's own validation windows, never a test-session window
        assert idx == set(by[s].val_idx.tolist()) and not (set(w.session[list(idx)]) & {s})
    w2, plans2, seen2, trained2 = _validated(cache, *_run_args(monkeypatch, "test-session"))
    assert {s for s, _ in seen2} == set(by)
    for s, idx in seen2:  # test-session: exactly the test session's windows
        assert idx == set(np.nonzero(w2.session == s)[0].tolist())
    assert [p.train_idx.tolist() for p in plans2] == [p.train_idx.tolist() for p in plans]  # same training windows
    assert trained == trained2  # the same batches trained in both
    tests = {p.fold_id: set(p.test_idx.tolist()) for p in plans}
    assert trained and all(not (t & tests[f]) for f, t in trained2)  # never a test window


def _run_args(monkeypatch, validation):
    run, exe = _run(
        "triplet-tcn", **{"train.validation": validation, "train.max_epochs": 2, "data.test_sessions": ["01", "02"]}
    )
    return monkeypatch, run, dataclasses.replace(exe, strategy="sequential")


def test_test_session_validation_leaves_the_trained_windows_alone(cache):
    from sonnet_jax.train.runners import fold_plans, load_run_data

    run, _ = _run("triplet-tcn")
    w, _ = load_run_data(cache, run)
    a, b = fold_plans(w, run), fold_plans(w, override(run, "train.validation=test-session"))
    for p, q in zip(a, b):
        assert np.array_equal(p.train_idx, q.train_idx) and np.array_equal(q.val_idx, p.test_idx)
        assert not np.isin(p.val_idx, p.test_idx).any()
    svm, _ = _run("svm")  # a baseline trains on train + val: it never takes the test session as validation
    for p in fold_plans(w, override(svm, "train.validation=test-session")):
        assert not np.isin(p.val_idx, p.test_idx).any()


# ------------------------------------------------------------------------------ the bite slip
def _oracle_pairing(label, session, s):
    """From the reference's arithmetic (src/models/interleaved_net.py, data_utils.py), literally: its arrays
    hold all positives then all negatives; the fold's X_train_ids are the positions of the non-test
    windows; the split is over range(len(X1_train)); global_feats is indexed with those relative ids."""
    order = [i for i in range(len(label)) if label[i] == 1] + [i for i in range(len(label)) if label[i] == 0]
    global_feats_rows = list(order)  # global_feats[j] = bite features of window order[j]
    x_train_ids = [j for j in range(len(order)) if session[order[j]] != s]
    x_test_ids = [j for j in range(len(order)) if session[order[j]] == s]
    got = {}
    for k in range(len(x_train_ids)):  # X1_train[k] is window order[x_train_ids[k]]; its bites global_feats[k]
        got[order[x_train_ids[k]]] = global_feats_rows[k]
    for j in x_test_ids:  # global_test = global_feats[X_test_ids]
        got[order[j]] = global_feats_rows[j]
    return [got[i] for i in range(len(label))]


def test_reference_bite_alignment_reproduces_the_reference_pairing_row_for_row():
    rng = np.random.default_rng(3)
    label = rng.integers(0, 2, 23)
    session = np.array([f"{s:02d}" for s in rng.integers(1, 5, 23)])
    for s in sorted(set(session)):
        test = np.nonzero(session == s)[0]
        src = reference_bite_source(label, test)
        assert src.tolist() == _oracle_pairing(label, session, s)
        assert np.array_equal(src[test], test)  # test windows paired correctly
    # the first session's windows come first among positives: a later test session shifts the rest
    label = np.array([1, 1, 1, 0, 0, 1])
    session = np.array(["01", "02", "01", "02", "01", "02"])
    # order: 0 1 2 5 3 4; fold 02: training windows 0 2 4 (positions 0 2 5) get rows order[0..2] = 0 1 2
    assert reference_bite_source(label, np.array([1, 3, 5])).tolist() == [0, 1, 1, 3, 2, 5]


@pytest.mark.slow
def test_reference_bite_alignment_reaches_training_and_validation_not_test(cache):
    """An engine with the slip = an aligned engine whose bite array is the oracle's, on train and val;
    test windows get their own bites."""
    from sonnet_jax.train.runners import make_engine

    run, exe = _run("triplet-sonnet", **{"data.bite_alignment": "reference"})
    eng, w, plans = _engine(cache, run, exe)
    p = plans[1]
    src = np.asarray(_oracle_pairing(w.label, w.session, p.test_session))
    assert (src != np.arange(len(w))).any()
    arun = override(run, "data.bite_alignment=aligned")
    from sonnet_jax.train.runners import load_run_data

    w2, spec = load_run_data(cache, arun)
    w2.bite = w2.bite[src]
    moved = make_engine(arun, exe, spec, w2)
    plain = make_engine(arun, exe, spec, load_run_data(cache, arun)[0])
    st = _slot(eng.init_fold(p.fold_id, p.train_idx, test_idx=p.test_idx))
    st2 = _slot(moved.init_fold(p.fold_id, p.train_idx))
    sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
    v = np.asarray(p.val_idx)[None]
    vm = np.ones_like(v, bool)
    a, b, c = (e.validation_scores(s, sc, v, vm)[0] for e, s in ((eng, st), (moved, st2), (plain, st2)))
    assert np.allclose(a, b, atol=1e-6) and not np.allclose(a, c, atol=1e-6)
    from sonnet_jax.train.folds import epoch_batches

    bt = epoch_batches(p, seed=0, epoch=0, batch_size=run.train.batch_size)[:2]
    act = np.ones((len(bt), 1), bool)
    n1, _ = eng.run_epoch(jax.tree_util.tree_map(jnp.copy, st), sc, bt[:, None], act, [p.fold_id], [0])  # donated
    n2, _ = moved.run_epoch(st2, sc, bt[:, None], act, [p.fold_id], [0])
    for x, y in zip(jax.tree_util.tree_leaves(n1.params), jax.tree_util.tree_leaves(n2.params)):
        assert np.allclose(x, y, atol=1e-5)
    t = np.asarray(p.test_idx)[None]
    var = st.variables
    assert np.allclose(eng.logits(var, sc, t), plain.logits(var, sc, t), atol=1e-6)  # the evaluation path


# ------------------------------------------------------------------------------ the scaler
@pytest.mark.parametrize("gran", ["column", "frame-column"])
@pytest.mark.parametrize("fit", ["train", "all"])
def test_scaler_modes_match_sklearn(cache, gran, fit):
    run, exe = _run("triplet-tcn", **{"train.scaler_granularity": gran, "train.scaler_fit": fit})
    eng, w, plans = _engine(cache, run, exe)
    p = plans[0]
    lo, hi = eng.fit_scaler(p.train_idx)
    fit_idx = np.arange(len(w)) if fit == "all" else p.train_idx
    x = np.asarray(w.x)
    got = np.asarray(eng.programs.inputs(jnp.asarray(x[p.test_idx]), None, (jnp.asarray(lo), jnp.asarray(hi)))["left"])
    N, _, T, F = x.shape
    if gran == "column":  # every frame of the fit windows is a sample
        sk = MinMaxScaler().fit(x[fit_idx, 1].reshape(-1, F))
        want = sk.transform(x[p.test_idx, 1].reshape(-1, F)).reshape(-1, T, F)
    else:  # the reference TCN: one column per (frame, feature)
        sk = MinMaxScaler().fit(x[fit_idx, 1].reshape(len(fit_idx), -1))
        want = sk.transform(x[p.test_idx, 1].reshape(len(p.test_idx), -1)).reshape(-1, T, F)
    assert lo.shape == ((3, F) if gran == "column" else (3, T, F))
    assert np.allclose(got, want, atol=2e-4)


@pytest.mark.slow
def test_scaler_fit_all_is_one_scaler_for_every_fold_and_reaches_the_folds(cache):
    from sonnet_jax.train.scheduler import train_folds

    run, exe = _run("triplet-tcn", **{"train.scaler_fit": "all", "train.scaler_granularity": "frame-column"})
    eng, w, plans = _engine(cache, override(run, "train.max_epochs=1"), exe)
    res, _ = train_folds(eng, plans, n_slots=len(plans))
    los = [r.scaler["lo"] for r in res]
    assert los[0].shape == (3, w.x.shape[2], w.x.shape[3]) and all(np.array_equal(los[0], a) for a in los)
    assert np.array_equal(los[0], np.asarray(w.x).min(axis=0))
    eng2, _, _ = _engine(cache, _run("triplet-tcn")[0], exe)
    per_fold = [eng2.fit_scaler(p.train_idx)[0] for p in plans]
    assert not all(np.array_equal(per_fold[0], a) for a in per_fold)  # the default: each fold its own


# ------------------------------------------------------------------------------ selection details
@pytest.mark.slow
def test_val_loss_l2_adds_the_penalty_to_the_validation_loss(cache):
    base, exe = _run("triplet-sonnet", **{"model.l2": 0.05})
    vals = {}
    for on in (False, True):
        eng, w, plans = _engine(cache, override(base, f"train.val_loss_l2={on}"), exe)
        p = plans[0]
        st = _slot(eng.init_fold(p.fold_id, p.train_idx))
        sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
        v = np.asarray(p.val_idx)[None]
        vals[on] = eng.validation_scores(st, sc, v, np.ones_like(v, bool))[0][0]
        pen = float(eng.model.l2_penalty(jax.tree_util.tree_map(lambda a: a[0], st.params), eng.mcfg))
    assert pen > 0 and vals[True] - vals[False] == pytest.approx(pen, rel=1e-4)


def test_batch_mean_f1_is_the_mean_of_per_batch_f1_and_changes_the_kept_epoch():
    from sonnet_jax.train.engine import batch_mean_f1
    from sonnet_jax.train.scheduler import StopRecord

    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, (3, 37))
    logits = rng.normal(size=(3, 37))
    mask = np.ones_like(y, bool)
    got = batch_mean_f1(logits, y, mask, 8)
    for k in range(3):
        want = np.mean([f1_score(y[k, b : b + 8], logits[k, b : b + 8] > 0, zero_division=0) for b in range(0, 37, 8)])
        assert got[k] == pytest.approx(want, abs=1e-6)
    # two epochs' validation predictions (batches of 2): global F1 keeps epoch 0, the batch mean epoch 1
    yv = np.array([[1, 0, 1, 1, 1, 1]])
    ep = [np.array([[-1.0, -1, -1, -1, 1, 1]]), np.array([[-1.0, 1, -1, 1, -1, 1]])]  # logits
    glob = [f1_score(yv[0], e[0] > 0) for e in ep]
    bm = [batch_mean_f1(e, yv, np.ones_like(yv, bool), 2)[0] for e in ep]
    kept = {}
    for name, f1s in (("global", glob), ("batch-mean", bm)):
        rec = StopRecord()
        for f in f1s:
            rec.observe(0.5, f, "val_loss", "val_f1")
        kept[name] = rec.best_epoch
    assert glob[0] > glob[1] and bm[1] > bm[0] and kept == {"global": 0, "batch-mean": 1}


@pytest.mark.slow
def test_batch_mean_f1_reaches_the_validation_scores(cache):
    base, exe = _run("triplet-tcn", **{"train.batch_size": 4})
    out = {}
    for mode in ("global", "batch-mean"):
        eng, w, plans = _engine(cache, override(base, f"train.checkpoint_f1={mode}"), exe)
        p = plans[0]
        st = _slot(eng.init_fold(p.fold_id, p.train_idx))
        sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
        v = np.asarray(p.val_idx)[None]
        out[mode] = eng.validation_scores(st, sc, v, np.ones_like(v, bool))[1][0]
        logits = eng.logits(st.variables, sc, v)[0]
        yv = w.label[p.val_idx]
    want = np.mean([f1_score(yv[b : b + 4], logits[b : b + 4] > 0, zero_division=0) for b in range(0, len(yv), 4)])
    assert out["batch-mean"] == pytest.approx(want, abs=1e-6)
    assert out["global"] == pytest.approx(f1_score(yv, logits >= 0), abs=1e-6)


@pytest.mark.slow
def test_adam_eps_reaches_the_compiled_step(cache):
    from sonnet_jax.train.folds import epoch_batches

    steps = {}
    for eps in (1e-8, 1e-7, 10.0):
        run, exe = _run("triplet-tcn", **{"train.adam_eps": eps, "train.lr": 1e-2})
        eng, w, plans = _engine(cache, run, exe)
        p = plans[0]
        st = _slot(eng.init_fold(p.fold_id, p.train_idx))
        sc = tuple(jnp.asarray(a)[None] for a in eng.fit_scaler(p.train_idx))
        b = epoch_batches(p, seed=0, epoch=0, batch_size=run.train.batch_size)[:1]
        before = jax.tree_util.tree_map(np.asarray, st)  # run_epoch donates st
        new, _ = eng.run_epoch(st, sc, b[:, None], np.ones((1, 1), bool), [p.fold_id], [0])
        st = before
        d = jax.tree_util.tree_map(lambda a, c: np.asarray(a - c).ravel(), new.params, st.params)
        steps[eps] = np.concatenate(jax.tree_util.tree_leaves(d))
    # Adam's first step is lr * g / (|g| + eps): eps 10 shrinks every step, most of them by far (the
    # gradients are mostly well below 10), and 1e-7 moves the tiny-gradient weights
    nz = np.abs(steps[1e-8]) > 0
    ratio = np.abs(steps[10.0])[nz] / np.abs(steps[1e-8])[nz]
    assert nz.any() and np.all(ratio <= 1 + 1e-5) and np.median(ratio) < 0.5
    assert not np.array_equal(steps[1e-8], steps[1e-7])


# ------------------------------------------------------------------------------ the errata sweep
def test_errata_section_pairs_sessions_against_reference():
    from scipy.stats import wilcoxon

    from sonnet_jax.sweep.report import errata_section

    rng = np.random.default_rng(1)
    sessions = [f"{i:02d}" for i in range(1, 9)]

    def summ(vals, acc):
        pf = [{"session": s, "nmcc": v, "accuracy": a} for s, v, a in zip(sessions, vals, acc)]
        return {
            "summary": {
                "mean": {"nmcc": np.mean(vals), "accuracy": np.mean(acc)},
                "std": {"nmcc": np.std(vals), "accuracy": np.std(acc)},
                "per_fold": pf,
            }
        }

    ref_n, ref_a = rng.uniform(0.5, 0.7, 8), rng.uniform(0.6, 0.8, 8)
    ran_n, ran_a = ref_n + rng.uniform(0.0, 0.1, 8), ref_a - rng.uniform(0.0, 0.05, 8)
    sel = {
        ("triplet-tcn", "reference"): {
            "variant": {"model": "triplet-tcn", "variant": "reference"},
            **summ(ref_n, ref_a),
        },
        ("triplet-tcn", "reference-as-ran"): {
            "variant": {"model": "triplet-tcn", "variant": "reference-as-ran"},
            **summ(ran_n, ran_a),
        },
    }
    lines = errata_section(sel, list(sel))
    row = next(x for x in lines if x.startswith("| reference-as-ran"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[4]) == pytest.approx(np.mean(ran_n - ref_n), abs=1e-3)
    assert float(cells[5]) == pytest.approx(wilcoxon(ran_n, ref_n).pvalue, rel=1e-2)
    assert float(cells[6]) == pytest.approx(np.mean(ran_a - ref_a), abs=1e-3)
    assert float(cells[7]) == pytest.approx(wilcoxon(ran_a, ref_a).pvalue, rel=1e-2)


@pytest.mark.slow
def test_errata_sweep_runs_at_the_tiny_preset(cache, tmp_path):
    from pathlib import Path

    from sonnet_jax import sweep as S
    from sonnet_jax.sweep.report import report_sweep

    path = Path(__file__).resolve().parent.parent / "sweeps" / "errata.toml"
    common = {"reference", "reference-as-ran", "split-replay", "batch-mean-f1", "adam-eps"}
    import tomllib

    from sonnet_jax.sweep.config import expand_grid, sweep_from_dict

    tiny = expand_grid(sweep_from_dict(tomllib.loads(path.read_text()), str(path), preset="tiny"))
    assert {p.variant for p in tiny if p.model == "triplet-sonnet"} == common | {"bite-slip", "l2-arg"}
    # the CI run: the TCN's seven variants (the SoNNET's run in the slow switch tests above)
    res = S.run_sweep(path, tmp_path / "e", preset="tiny", data=str(cache), models=("triplet-tcn",), quiet=True)
    assert not res["failed"] and len(res["ran"]) == 7
    df = S.read_results(tmp_path / "e")
    assert set(df["variant"]) == common | {"test-session", "scaler"}
    # on the same folds; the test-session variant validated on the test session itself
    assert len({tuple(sorted(g["session"])) for _, g in df.groupby(["model", "variant"])}) == 1
    ts = df[(df["model"] == "triplet-tcn") & (df["variant"] == "test-session")]
    assert (ts["n_val"] == ts["n_test"]).all()
    ref = df[(df["model"] == "triplet-tcn") & (df["variant"] == "reference")]
    assert (ref["n_val"] != ref["n_test"]).any()
    md = report_sweep(tmp_path / "e", plots=False)
    assert "### What the reference's deviations do" in md
    assert "| reference-as-ran |" in md and "| scaler |" in md and "| test-session |" in md
