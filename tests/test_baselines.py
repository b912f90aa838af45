import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.cache import Windows
from sonnet_jax.data.errors import DataError
from sonnet_jax.eval import metrics as M
from sonnet_jax.models import baselines as B
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train import runners


def label_table(per_session: dict[str, tuple[int, int]]) -> pd.DataFrame:
    """Label table with (positives, negatives) per session, spread over the 3 diners."""
    rows = []
    for s, (npos, nneg) in per_session.items():
        labs = [1] * npos + [0] * nneg
        for i, lab in enumerate(labs):
            pos = i % 3 + 1
            rows.append((f"{s}_{pos}", s, pos, 180 * i, lab))
    return pd.DataFrame(rows, columns=["Name", "Session Number", "Person Number", "Start Frame", "label"])


def test_always_feed_hand_computed():
    table = label_table({"01": (3, 1), "02": (1, 1), "03": (4, 4), "09": (1, 9)})
    s = B.always_feed_loso(table)
    assert s["folds"] == 3
    assert [f["session"] for f in s["per_fold"]] == ["01", "02", "03"]
    acc = [0.75, 0.5, 0.5]
    for f, a in zip(s["per_fold"], acc):
        assert f["accuracy"] == pytest.approx(a)
        assert f["precision"] == pytest.approx(a)  # positive fraction
        assert f["recall"] == 1.0
        assert f["f1"] == pytest.approx(2 * a / (1 + a))
        assert f["nmcc"] == 0.5
    assert s["mean"]["accuracy"] == pytest.approx(np.mean(acc))
    assert s["std"]["accuracy"] == pytest.approx(np.std(acc))
    assert s["std"]["recall"] == 0.0 and s["mean"]["nmcc"] == 0.5


def test_always_feed_exclusion():
    table = label_table({"01": (3, 1), "09": (1, 9)})
    s_all = B.always_feed_loso(table, exclude_sessions=())
    assert [f["session"] for f in s_all["per_fold"]] == ["01", "09"]
    assert s_all["mean"]["accuracy"] == pytest.approx((0.75 + 0.1) / 2)
    assert B.always_feed_loso(table, exclude_sessions="09")["folds"] == 1
    with pytest.raises(DataError, match="2-digit"):
        B.always_feed_loso(table, exclude_sessions=(9,))
    with pytest.raises(DataError, match="2-digit"):
        B.always_feed_loso(table, exclude_sessions=("9",))
    with pytest.raises(DataError, match="no sessions left"):
        B.always_feed_loso(table, exclude_sessions=("01", "09"))
    with pytest.raises(DataError, match="'label'"):
        B.always_feed_loso(table.drop(columns=["label"]))


def synthetic(n_sessions=4, per=100, t=4, f=3, seed=0, noise=0.3):
    """Linearly separable-ish problem: label = sign(w . x + bite term)."""
    rng = np.random.default_rng(seed)
    n = n_sessions * per
    x = rng.normal(size=(n, 3, t, f)).astype(np.float32) * rng.uniform(0.5, 20, size=(1, 3, t, f)).astype(np.float32)
    bite = np.stack([rng.exponential(20, n), rng.integers(0, 50, n)], axis=1).astype(np.float32)
    w = rng.normal(size=3 * t * f)
    score = (x.reshape(n, -1) / x.reshape(n, -1).std(0)) @ w + 2.0 * (bite[:, 0] - 20) / 20
    score += rng.normal(scale=noise, size=n)
    y = (score > np.quantile(score, 0.3)).astype(np.int64)  # ~70 % positive
    session = np.repeat([f"{i + 1:02d}" for i in range(n_sessions)], per)
    return x, bite, y, session


def loso(monkeypatch, x, bite, y, session, *, loss="hinge", gamma=5, alpha=1e-3, seed=0, test_sessions=(), **fit_kw):
    """The LOSO path the package runs for the linear baselines (`sonnet-jax loso --model svm` /
    `logistic-sgd`: runners.fold_plans, then runners.run_baseline) on windows given as arrays.
    Returns (per-fold dicts, per-fold test probabilities, the fitted LinearSGD models in fold
    order); `fit_kw` (memory_bytes, chunk_bytes) go to every svm_fit call."""
    fitted, fit = [], B.svm_fit

    def spy(*a, **k):
        fitted.append(fit(*a, **k, **fit_kw))
        return fitted[-1]

    name = {v: k for k, v in B.LOSSES.items()}[loss]
    sets = {"model.gamma": gamma, "model.svm_alpha": alpha, "train.seed": seed}
    if test_sessions:
        sets["data.test_sessions"] = list(test_sessions)
    run, _ = resolve("tiny", name, sets)
    n = len(y)
    w = Windows(x, bite, np.asarray(y).astype(np.int8), np.asarray(session), np.asarray(session), np.arange(n), {})
    with monkeypatch.context() as mp:
        mp.setattr(B, "svm_fit", spy)
        per_fold, probs = runners.run_baseline(run, w, FeatureSpec.from_drop((), fps=5.0), runners.fold_plans(w, run))
    return per_fold, probs, fitted


def test_svm_beats_chance_and_always_feed(monkeypatch):
    x, bite, y, session = synthetic()
    folds, probs, models = loso(monkeypatch, x, bite, y, session, gamma=5, alpha=1e-3, seed=0)
    s = M.aggregate(folds)
    assert s["folds"] == 4 and len(models) == 4
    assert s["mean"]["accuracy"] > 0.85, s["mean"]
    assert s["mean"]["nmcc"] > 0.75, s["mean"]
    # a baseline fits on train + val (SGD's own early stopping splits off its validation data)
    assert all(f["n_train"] + f["n_val"] == 300 and f["n_test"] == 100 for f in folds)
    assert all(p.shape == (100,) and ((p >= 0) & (p <= 1)).all() for p in probs)


def test_svm_decision_sign_matches_sklearn_predict_and_fit_api():
    x, bite, y, _session = synthetic(seed=1)
    model = B.svm_fit(x[:300], bite[:300], y[:300], gamma=3, alpha=1e-3, seed=0)
    scores = B.svm_decision(model, x[300:], bite[300:])
    assert scores.shape == (100,) and scores.dtype == np.float32
    z = B._design(model.scaler, model.gamma, x[300:], bite[300:], np.arange(100), B.CHUNK_BYTES)
    assert z.shape == (100, 3 * 4 * 3 + 2 * 3)
    np.testing.assert_array_equal(model.clf.predict(z), (scores > 0).astype(int))
    assert ((scores >= 0) == y[300:]).mean() > 0.8
    with pytest.raises(ValueError, match="fitted on"):
        B.svm_decision(model, x[:, :, :3], bite)


def test_scaler_and_model_see_training_sessions_only(monkeypatch):
    x, bite, y, session = synthetic(seed=2)
    x2 = x.copy()
    bite2 = bite.copy()
    test = session == "03"
    x2[test] *= 1000.0
    bite2[test] += 1e5
    kw = {"test_sessions": ["03"], "gamma": 4, "alpha": 1e-3, "seed": 0}
    _f1, _p1, m1 = loso(monkeypatch, x, bite, y, session, **kw)
    _f2, _p2, m2 = loso(monkeypatch, x2, bite2, y, session, **kw)
    assert len(m1) == len(m2) == 1
    np.testing.assert_array_equal(m1[0].clf.coef_, m2[0].clf.coef_)
    np.testing.assert_array_equal(m1[0].clf.intercept_, m2[0].clf.intercept_)
    np.testing.assert_array_equal(m1[0].scaler.mean_, m2[0].scaler.mean_)
    # ...whereas the scaler does react to a change in a training session
    x3 = x.copy()
    x3[session == "01"] *= 1000.0
    _, _, m3 = loso(monkeypatch, x3, bite, y, session, **kw)
    assert not np.allclose(m3[0].scaler.scale_, m1[0].scaler.scale_)


def test_deterministic_with_seed_and_seed_matters(monkeypatch):
    x, bite, y, session = synthetic(seed=3, noise=3.0)
    a = B.svm_fit(x, bite, y, gamma=2, seed=7)
    b = B.svm_fit(x, bite, y, gamma=2, seed=7)
    c = B.svm_fit(x, bite, y, gamma=2, seed=8)
    np.testing.assert_array_equal(a.clf.coef_, b.clf.coef_)
    assert not np.array_equal(a.clf.coef_, c.clf.coef_)
    # the LOSO path: train.seed is the fit's seed, so a rerun repeats every fold exactly
    f7, p7, m7 = loso(monkeypatch, x, bite, y, session, gamma=2, seed=7)
    g7, q7, n7 = loso(monkeypatch, x, bite, y, session, gamma=2, seed=7)
    _, _, n8 = loso(monkeypatch, x, bite, y, session, gamma=2, seed=8)
    assert f7 == g7
    for p, q, m, n in zip(p7, q7, m7, n7):
        np.testing.assert_array_equal(p, q)
        np.testing.assert_array_equal(m.clf.coef_, n.clf.coef_)
    assert not np.array_equal(m7[0].clf.coef_, n8[0].clf.coef_)


def test_out_of_core_path_with_memmap(tmp_path, monkeypatch):
    x, bite, y, session = synthetic(seed=4)
    mm = np.lib.format.open_memmap(tmp_path / "x.npy", mode="w+", dtype=np.float32, shape=x.shape)
    mm[:] = x
    mm.flush()
    mm = np.load(tmp_path / "x.npy", mmap_mode="r")
    kw = {"gamma": 5, "alpha": 1e-3, "seed": 0, "memory_bytes": 1024, "chunk_bytes": 4096}
    folds, probs, models = loso(monkeypatch, mm, bite, y, session, **kw)
    assert len(models) == 4 and all(m.out_of_core for m in models)
    s = M.aggregate(folds)
    assert s["mean"]["accuracy"] > 0.85 and s["mean"]["nmcc"] > 0.75, s["mean"]
    again, probs2, models2 = loso(monkeypatch, mm, bite, y, session, **kw)
    assert folds == again
    np.testing.assert_array_equal(probs[0], probs2[0])
    np.testing.assert_array_equal(models[0].clf.coef_, models2[0].clf.coef_)
    # chunked scaler equals a one-shot fit on the training rows
    train = session != "01"
    flat = np.concatenate([x[train].reshape(train.sum(), -1), bite[train]], axis=1).astype(np.float64)
    np.testing.assert_allclose(models[0].scaler.mean_, flat.mean(0), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(models[0].scaler.scale_, flat.std(0), rtol=1e-5)
    # svm_fit / svm_decision read the memmap's rows through `index` (no copy): the same fit and scores
    direct = B.svm_fit(
        mm, bite, y, gamma=5, alpha=1e-3, seed=0, index=np.flatnonzero(train), memory_bytes=1024, chunk_bytes=4096
    )
    assert direct.out_of_core
    np.testing.assert_array_equal(direct.clf.coef_, models[0].clf.coef_)
    np.testing.assert_array_equal(direct.scaler.mean_, models[0].scaler.mean_)
    scores = B.svm_decision(direct, mm, bite, index=np.flatnonzero(~train))
    np.testing.assert_allclose(1 / (1 + np.exp(-np.clip(scores, -50, 50))), probs[0], rtol=1e-6, atol=1e-7)


def test_nan_features_are_imputed_and_bad_input_rejected(monkeypatch):
    x, bite, y, session = synthetic(seed=5)
    x = x.copy()
    x[::7, 1] = np.nan  # missing left co-diner in some windows
    folds, probs, _ = loso(monkeypatch, x, bite, y, session, gamma=5, alpha=1e-3)
    assert all(np.isfinite(f["accuracy"]) for f in folds)
    assert all(np.isfinite(p).all() for p in probs)
    x[0, 0, 0, 0] = np.inf
    with pytest.raises(ValueError, match="inf"):
        B.svm_fit(x, bite, y, gamma=5)
    with pytest.raises(ValueError, match="inf"):
        loso(monkeypatch, x, bite, y, session, gamma=5)
    with pytest.raises(ValueError, match=r"\(N, 3, T, F\)"):
        B.svm_fit(x[:, :2], bite, y)
    with pytest.raises(ValueError, match="bite"):
        B.svm_fit(x, bite[:, :1], y)
    with pytest.raises(ValueError, match=r"unknown test session\(s\) \['12'\]"):
        loso(monkeypatch, x, bite, y, session, test_sessions=["12"])
    # session ids that are not 2-digit strings: the LOSO summary refuses the folds
    per_fold, _, _ = loso(monkeypatch, x[7:], bite[7:], y[7:], np.repeat([1, 2, 3, 4], 100)[7:])
    with pytest.raises(ValueError, match="2-digit"):
        M.aggregate(per_fold)
    with pytest.raises(ValueError, match="each class"):
        B.svm_fit(x, bite, np.ones_like(y))


# --------------------------------------------------------------------------- logistic regression by SGD


def _sklearn_oracle(x_tr, b_tr, y_tr, x_te, b_te, gamma, seed, alpha=1e-3):
    """The same design built by scikit-learn itself: flatten + bite, StandardScaler, NaN -> 0,
    bite columns repeated gamma times, SGDClassifier(loss="log_loss")."""
    from sklearn.linear_model import SGDClassifier
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import FunctionTransformer, StandardScaler

    def raw(x, b):
        return np.concatenate([x.reshape(len(x), -1), b], axis=1).astype(np.float32)

    def repeat(z):
        z = np.nan_to_num(z, nan=0.0)
        return np.concatenate([z[:, :-2], np.tile(z[:, -2:], (1, gamma))], axis=1)

    pipe = make_pipeline(
        StandardScaler(),
        FunctionTransformer(repeat),
        SGDClassifier(
            loss="log_loss",
            penalty="l2",
            alpha=alpha,
            max_iter=1000,
            tol=1e-3,
            early_stopping=True,
            validation_fraction=0.2,
            n_iter_no_change=5,
            random_state=seed,
        ),
    )
    pipe.fit(raw(x_tr, b_tr), y_tr)
    return pipe.predict(raw(x_te, b_te)), pipe.predict_proba(raw(x_te, b_te))[:, 1]


def test_logistic_sgd_matches_sklearn_pipeline():
    x, bite, y, session = synthetic(seed=6, noise=1.0)
    x = x.copy()
    x[::9, 2] = np.nan
    tr, te = session != "04", session == "04"
    model = B.svm_fit(x[tr], bite[tr], y[tr], gamma=3, alpha=1e-3, seed=5, loss="log_loss")
    assert model.loss == "log_loss" and model.clf.loss == "log_loss"
    scores = B.svm_decision(model, x[te], bite[te])
    pred, prob = _sklearn_oracle(x[tr], bite[tr], y[tr], x[te], bite[te], gamma=3, seed=5)
    np.testing.assert_array_equal(pred, (scores > 0).astype(int))
    np.testing.assert_allclose(1 / (1 + np.exp(-scores)), prob, atol=1e-5)
    assert ((scores >= 0) == y[te]).mean() > 0.8
    # a different model from the SVM on the same design
    svm = B.svm_fit(x[tr], bite[tr], y[tr], gamma=3, alpha=1e-3, seed=5)
    assert not np.allclose(svm.clf.coef_, model.clf.coef_)
    with pytest.raises(ValueError, match="loss must be"):
        B.svm_fit(x[tr], bite[tr], y[tr], loss="log")


def test_logistic_sgd_scaler_sees_training_sessions_only(monkeypatch):
    x, bite, y, session = synthetic(seed=7)
    x2, bite2 = x.copy(), bite.copy()
    test = session == "02"
    x2[test] = x2[test] * 1000.0 + 5.0
    bite2[test] -= 1e4
    kw = {"test_sessions": ["02"], "gamma": 4, "alpha": 1e-3, "seed": 0, "loss": "log_loss"}
    _, _, m1 = loso(monkeypatch, x, bite, y, session, **kw)
    _, _, m2 = loso(monkeypatch, x2, bite2, y, session, **kw)
    assert m1[0].loss == "log_loss"
    np.testing.assert_array_equal(m1[0].scaler.mean_, m2[0].scaler.mean_)
    np.testing.assert_array_equal(m1[0].scaler.scale_, m2[0].scaler.scale_)
    np.testing.assert_array_equal(m1[0].clf.coef_, m2[0].clf.coef_)
    x3 = x.copy()
    x3[session == "03"] += 50.0  # a training session: the scaler moves
    _, _, m3 = loso(monkeypatch, x3, bite, y, session, **kw)
    assert not np.allclose(m3[0].scaler.mean_, m1[0].scaler.mean_)


def test_loso_runs_logistic_sgd_on_the_loso_folds(tmp_path):
    from conftest import make_sessions

    from sonnet_jax.data.windows import build_windows

    root, _, _ = make_sessions(tmp_path / "s", n_sessions=4, minutes=1.0)
    cache = build_windows(root, tmp_path / "cache", fps=2.5)
    run, exe = resolve("tiny", "logistic-sgd", {"data.fps": 2.5, "model.gamma": 3})
    summary = runners.run_loso(cache, run, tmp_path / "run", exe, quiet=True)
    windows, _ = runners.load_run_data(cache, run)
    x, bite, y, session = np.asarray(windows.x), windows.bite, windows.label.astype(np.int64), windows.session
    # each held-out session, fitted here on all the other sessions' windows
    folds = []
    for s in sorted(set(session.tolist())):
        model = B.svm_fit(x[session != s], bite[session != s], y[session != s], gamma=3, seed=0, loss="log_loss")
        score = B.svm_decision(model, x[session == s], bite[session == s])
        m = M.binary_metrics(y[session == s], (score > 0).astype(np.int32))
        folds.append({"session": s, **{k: float(m[k]) for k in M.METRIC_NAMES}})
    assert summary["folds"] == len(folds) == 3  # session 03 has no speaking status
    for got, want in zip(summary["per_fold"], folds):
        assert got["session"] == want["session"]
        for k in M.METRIC_NAMES:
            assert got[k] == pytest.approx(want[k], abs=1e-6), k
    pred = pd.read_csv(tmp_path / "run" / "predictions.csv", dtype={"session": str})
    assert pred.probability.between(0, 1).all() and set(pred.session) == {"01", "02", "04"}
