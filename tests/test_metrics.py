import math
import warnings

import numpy as np
import pytest
from sklearn.metrics import accuracy_score, f1_score, matthews_corrcoef, precision_score, recall_score

from sonnet_jax.eval import metrics as M


def sk(y, p):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        mcc = matthews_corrcoef(y, p)
    return {
        "accuracy": accuracy_score(y, p),
        "precision": precision_score(y, p, zero_division=0),
        "recall": recall_score(y, p, zero_division=0),
        "f1": f1_score(y, p, zero_division=0),
        "mcc": mcc,
        "nmcc": (mcc + 1) / 2,
    }


def check_close(ours, ref, atol=2e-6):
    for k, v in ref.items():
        assert float(ours[k]) == pytest.approx(v, abs=atol), (k, float(ours[k]), v)


@pytest.mark.slow
def test_random_cases_match_sklearn():
    rng = np.random.default_rng(0)
    for _case in range(60):
        n = int(rng.choice([1, 2, 5, 17, 100, 1000, 5000]))
        pos, acc = rng.uniform(0, 1), rng.uniform(0, 1)
        y = (rng.uniform(size=n) < pos).astype(np.int32)
        p = np.where(rng.uniform(size=n) < acc, y, 1 - y).astype(np.int32)
        check_close(M.binary_metrics(y, p), sk(y, p))
        mask = rng.uniform(size=n) < rng.uniform(0.2, 1)
        if mask.any():
            check_close(M.binary_metrics(y, p, mask), sk(y[mask], p[mask]))


def test_counts_exact_and_types():
    rng = np.random.default_rng(1)
    y = rng.integers(0, 2, 3001)
    p = rng.integers(0, 2, 3001)
    tp, fp, fn, tn = M.confusion(y, p)
    assert tp.dtype == np.int32
    assert (int(tp), int(fp), int(fn), int(tn)) == (
        int(((y == 1) & (p == 1)).sum()),
        int(((y == 0) & (p == 1)).sum()),
        int(((y == 1) & (p == 0)).sum()),
        int(((y == 0) & (p == 0)).sum()),
    )
    m = M.binary_metrics(y.astype(bool), p.astype(np.float32))
    assert all(v.dtype == np.float32 for v in m.values())


def test_batched_folds_match_per_row():
    rng = np.random.default_rng(2)
    k, n = 7, 300
    y = rng.integers(0, 2, (k, n))
    p = rng.integers(0, 2, (k, n))
    lengths = rng.integers(1, n + 1, k)
    mask = np.arange(n)[None, :] < lengths[:, None]
    m = M.binary_metrics(y, p, mask)
    assert m["f1"].shape == (k,)
    for i in range(k):
        check_close({kk: v[i] for kk, v in m.items()}, sk(y[i, : lengths[i]], p[i, : lengths[i]]))
    # two leading axes
    m2 = M.binary_metrics(y.reshape(7, 1, n), p.reshape(7, 1, n), mask.reshape(7, 1, n))
    assert m2["nmcc"].shape == (7, 1)
    np.testing.assert_array_equal(np.asarray(m2["nmcc"])[:, 0], np.asarray(m["nmcc"]))


@pytest.mark.parametrize(
    "y,p",
    [
        ([1, 0, 1, 0, 1], [0, 0, 0, 0, 0]),  # all predictions 0
        ([1, 1, 1, 1], [1, 0, 1, 0]),  # all labels 1
        ([0, 0, 0], [1, 0, 1]),  # all labels 0
        ([0, 0, 0], [0, 0, 0]),  # all labels 0, all correct
        ([1, 1, 1], [1, 1, 1]),  # all labels 1, all correct
        ([1, 0, 1, 0], [1, 0, 1, 0]),  # all correct, both classes
        ([1, 0, 1, 0], [0, 1, 0, 1]),  # all wrong
        ([1, 0, 1, 1], [1, 1, 1, 1]),  # constant prediction 1
    ],
)
def test_degenerate_cases_match_sklearn(y, p):
    y, p = np.array(y), np.array(p)
    ours = M.binary_metrics(y, p)
    check_close(ours, sk(y, p), atol=1e-7)


def test_constant_predictor_has_nmcc_half_and_perfect_is_one():
    assert float(M.binary_metrics(np.array([1, 0, 1]), np.array([1, 1, 1]))["nmcc"]) == 0.5
    assert float(M.binary_metrics(np.array([1, 0, 1]), np.array([1, 0, 1]))["nmcc"]) == 1.0
    assert float(M.binary_metrics(np.array([1, 0, 1]), np.array([0, 1, 0]))["nmcc"]) == 0.0


def test_entirely_masked_fold_is_nan_others_unaffected():
    y = np.array([[1, 0, 1, 1], [1, 0, 0, 1]])
    p = np.array([[1, 1, 0, 1], [1, 1, 1, 1]])
    mask = np.array([[True] * 4, [False] * 4])
    m = M.binary_metrics(y, p, mask)
    for k in ("accuracy", "precision", "recall", "f1", "mcc", "nmcc"):
        assert math.isnan(float(m[k][1])), k
    check_close({k: v[0] for k, v in m.items()}, sk(y[0], p[0]))
    assert [int(c[1]) for c in M.confusion(y, p, mask)] == [0, 0, 0, 0]


def test_large_counts_mcc_stable():
    # 4 * 60000 entries: tp * tn = 3.6e9 overflows int32; float32 path must still be right
    n = 60000
    y = np.concatenate([np.ones(2 * n), np.zeros(2 * n)]).astype(np.int8)
    p = np.concatenate([np.ones(n + 7), np.zeros(n - 7), np.ones(n - 3), np.zeros(n + 3)]).astype(np.int8)
    check_close(M.binary_metrics(y, p), sk(y, p), atol=1e-6)


def test_metrics_from_logits_threshold():
    rng = np.random.default_rng(3)
    y = rng.integers(0, 2, 500)
    logits = rng.normal(0, 3, 500).astype(np.float32)
    prob = 1 / (1 + np.exp(-logits.astype(np.float64)))
    for t in (0.5, 0.3, 0.8):
        check_close(M.metrics_from_logits(y, logits, threshold=t), sk(y, (prob >= t).astype(int)))
    # a margin exactly 0 counts as positive; tiny negatives do not (no sigmoid saturation)
    m = M.metrics_from_logits(np.array([1, 0]), np.array([0.0, -1e-12], np.float32))
    assert float(m["accuracy"]) == 1.0
    with pytest.raises(ValueError, match="threshold"):
        M.metrics_from_logits(y, logits, threshold=1.0)


def test_aggregate_layout_mean_and_population_std():
    rng = np.random.default_rng(4)
    sessions = ["01", "02", "05"]
    y = rng.integers(0, 2, (3, 50))
    p = rng.integers(0, 2, (3, 50))
    folds = M.split_folds(sessions, M.binary_metrics(y, p))
    s = M.aggregate(folds)
    assert s["folds"] == 3
    assert set(s["mean"]) == set(M.METRIC_NAMES) == set(s["std"])
    assert [f["session"] for f in s["per_fold"]] == sessions
    assert set(s["per_fold"][0]) == {"session", *M.METRIC_NAMES}
    for name in M.METRIC_NAMES:
        vals = [sk(y[i], p[i])[name] for i in range(3)]
        assert s["mean"][name] == pytest.approx(np.mean(vals), abs=1e-6)
        assert s["std"][name] == pytest.approx(np.std(vals, ddof=0), abs=1e-6)
        assert s["std"][name] != pytest.approx(np.std(vals, ddof=1), abs=1e-9) or np.std(vals) == 0
        assert type(s["mean"][name]) is float and type(s["per_fold"][0][name]) is float
    import json

    json.dumps(s)


def test_aggregate_rejects_bad_folds():
    good = {"session": "01", **{n: 0.5 for n in M.METRIC_NAMES}}
    with pytest.raises(ValueError, match="no folds"):
        M.aggregate([])
    with pytest.raises(ValueError, match="2-digit"):
        M.aggregate([{**good, "session": 1}])
    with pytest.raises(ValueError, match="twice"):
        M.aggregate([good, good])
    with pytest.raises(ValueError, match="missing metric 'f1'"):
        M.aggregate([{k: v for k, v in good.items() if k != "f1"}])
    with pytest.raises(ValueError, match="empty test fold"):
        M.aggregate([{**good, "recall": float("nan")}])
