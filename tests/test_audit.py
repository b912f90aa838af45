"""The shortcut audit (eval/audit.py, `sonnet-jax audit`) and the report beside the paper's Table 2."""

import itertools
import json

import numpy as np
import pandas as pd
import pytest
from sklearn import metrics as skm
from sklearn.ensemble import HistGradientBoostingClassifier
from threadpoolctl import threadpool_limits

from sonnet_jax.cli import main
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import write_label_table
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.eval import audit as A
from sonnet_jax.eval import findings as F
from sonnet_jax.eval import report as R
from sonnet_jax.eval.metrics import METRIC_NAMES
from sonnet_jax.spec import FRAME_WIDTH, group_slices

COLS = ["Name", "Session Number", "Person Number", "Start Frame", "label"]


def lift_table(placement: str, *, n_sessions=4, minutes=12.0, seed=0, first=None):
    """Label table built from drawn lifts (30 fps frames): positives end at a lift; negatives in every
    gap of >= 931 frames, int(gap / 931) of them, at L + 465 (j + 1) ("reference", the published
    rule) or at uniform starts inside the gap ("random"). Returns (table, lifts per diner)."""
    rng, place = np.random.default_rng(seed), np.random.default_rng([seed, 1])  # lifts, random placement
    rows, lifts_of = [], {}
    for s in range(1, n_sessions + 1):
        sid = f"{s:02d}"
        for pos in (1, 2, 3):
            d = f"{sid}_{pos}"
            t = float(first if first is not None else rng.uniform(0, 300))
            lifts = []
            while t < minutes * 60 * 30 - 200:
                lifts.append(3 * int(t // 3))  # frames on multiples of 3: whole 100 ms
                long_gap = rng.random() < 0.25
                t += 30 * (rng.uniform(31, 90) if long_gap else rng.exponential(8.0) + 2.0)
            lifts_of[d] = np.array(lifts)
            rows += [(d, sid, pos, f - 180, 1) for f in lifts]
            for a, b in itertools.pairwise(lifts):
                for j in range((b - a) // 931):
                    st = a + 465 * (j + 1) if placement == "reference" else int(place.integers(a, b - 180 + 1))
                    rows.append((d, sid, pos, st, 0))
    return pd.DataFrame(rows, columns=COLS), lifts_of


def test_bite_from_lifts_against_a_loop():
    lifts = np.array([30, 300, 301, 900])
    last = np.array([0, 30, 31, 300, 301, 302, 899, 900, 901, 5000])
    got = A.bite_from_lifts(lifts, last)
    for (t, n), f in zip(got, last):
        before = [x for x in lifts if x < f]
        assert n == len(before)
        assert t == pytest.approx((f - (before[-1] if before else 0)) / 30.0)
    assert A.bite_from_lifts(np.zeros(0, np.int64), np.array([59])).tolist() == [[59 / 30.0, 0.0]]


def test_label_bite_features_count_early_lifts_and_drop_their_rows():
    table = pd.DataFrame(
        [("01_1", "01", 1, -90, 1), ("01_1", "01", 1, 300, 1), ("01_1", "01", 1, 700, 0), ("01_2", "01", 2, 10, 0)],
        columns=COLS,
    )
    windows, bite = A.label_bite_features(table)
    assert windows["Start Frame"].tolist() == [300, 700, 10]
    # lifts of 01_1 at frames 90 and 480; 01_2 has none
    np.testing.assert_allclose(bite, [[(479 - 90) / 30, 1], [(879 - 480) / 30, 2], [189 / 30, 0]], rtol=1e-6)


def test_reference_placement_gives_the_label_away_random_does_not():
    ref, _ = lift_table("reference", seed=1)
    rnd, _ = lift_table("random", seed=1)
    assert abs(ref.label.mean() - rnd.label.mean()) < 0.02  # same counts, only the placement differs
    a_ref, a_rnd = A.audit_labels(ref), A.audit_labels(rnd)
    assert set(a_ref) == set(A.AUDIT_MODELS)
    assert a_ref["bite-boosting"]["mean"]["nmcc"] > 0.95, a_ref["bite-boosting"]["mean"]
    assert a_rnd["bite-boosting"]["mean"]["nmcc"] < 0.75, a_rnd["bite-boosting"]["mean"]
    assert a_ref["always-feed"]["mean"]["nmcc"] == 0.5 and a_ref["always-feed"]["mean"]["recall"] == 1.0
    assert a_ref["always-feed"]["mean"]["accuracy"] == pytest.approx(
        ref[ref["Start Frame"] >= 0].groupby("Session Number")["label"].mean().mean()
    )


def test_folds_metrics_and_training_data_against_sklearn():
    table, _ = lift_table("reference", n_sessions=3, minutes=8.0, seed=2)
    windows, bite = A.label_bite_features(table)
    y, sess = windows["label"].to_numpy(), windows["Session Number"].to_numpy()
    out, pred = A.audit_loso(bite, y, sess, seed=3, return_predictions=True)
    for m in A.AUDIT_MODELS:
        assert out[m]["folds"] == 3 and [f["session"] for f in out[m]["per_fold"]] == ["01", "02", "03"]
        for f in out[m]["per_fold"]:
            te = sess == f["session"]
            yt, yp = y[te], pred[m][te]
            want = {
                "accuracy": skm.accuracy_score(yt, yp),
                "precision": skm.precision_score(yt, yp, zero_division=0),
                "recall": skm.recall_score(yt, yp, zero_division=0),
                "f1": skm.f1_score(yt, yp, zero_division=0),
                "nmcc": (skm.matthews_corrcoef(yt, yp) + 1) / 2,
            }
            for k, v in want.items():
                assert f[k] == pytest.approx(v, abs=1e-6), (m, f["session"], k)
    # the boosting fold is a fit on the other sessions only: refit it here and compare
    te = sess == "02"
    with threadpool_limits(limits=1):  # OpenMP threads make this tiny fit seconds slower on a busy box
        clf = HistGradientBoostingClassifier(early_stopping=False, random_state=3).fit(bite[~te], y[~te])
    np.testing.assert_array_equal(pred["bite-boosting"][te], clf.predict(bite[te]))
    # the test session's labels never reach its fold: flipping them leaves its predictions as they are
    y2 = y.copy()
    y2[te] = 1 - y2[te]
    _, pred2 = A.audit_loso(bite, y2, sess, seed=3, return_predictions=True)
    for m in A.AUDIT_MODELS:
        np.testing.assert_array_equal(pred2[m][te], pred[m][te])


def _sessions_from_table(root, table, lifts_of, minutes, fps=10.0, no_speaking=("03",)):
    """A sessions directory whose events are the table's lifts (food_lifted and food_to_mouth at the
    same instant, so the cache's bites are the lifts whichever tier it counts)."""
    rng = np.random.default_rng(0)
    sl = group_slices()
    sessions, rows = [], []
    for sid in sorted(table["Session Number"].unique()):
        n = int(minutes * 60 * fps)
        f = rng.normal(100, 20, size=(3, n, FRAME_WIDTH)).astype(np.float32)
        f[..., sl["speaking"]] = rng.random((3, n, 1)) < 0.3
        has = sid not in no_speaking
        if not has:
            f[..., sl["speaking"]] = np.nan
        sessions.append(Session(sid, fps, f, has_speaking=has))
        for pos in (1, 2, 3):
            for fr in lifts_of[f"{sid}_{pos}"]:
                ms = int(fr) * 100 // 3
                for tier in ("food_lifted", "food_to_mouth"):
                    rows.append((sid, f"{sid}_{pos}", tier, ms, ms + 300, "fork"))
    events = pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    write_sessions_dir(root, sessions, events, None, source="test", params={})
    write_label_table(table, root / "labels.csv")  # every row, the early lifts' negative Start Frames too
    return root


def test_cache_and_label_table_paths_agree(tmp_path, capsys):
    from sonnet_jax.data.cache import load_windows
    from sonnet_jax.data.windows import build_windows

    table, lifts_of = lift_table("reference", n_sessions=4, minutes=6.0, seed=4, first=90)
    assert (table["Start Frame"] < 0).sum() == 12  # every diner's first lift is in the first 6 s
    root = _sessions_from_table(tmp_path / "s", table, lifts_of, minutes=6.0)
    cache = build_windows(root, tmp_path / "cache", fps=2.5)
    w, _ = load_windows(cache)
    windows, bite = A.label_bite_features(A.read_audit_labels(root / "labels.csv"))
    key = pd.DataFrame({"diner": w.diner, "sf": w.start_frame, "t": w.bite[:, 0], "n": w.bite[:, 1]})
    mine = pd.DataFrame({"diner": windows["Name"], "sf": windows["Start Frame"], "t2": bite[:, 0], "n2": bite[:, 1]})
    both = key.merge(mine, on=["diner", "sf"], validate="1:1")
    assert len(both) == len(key) == len(mine)
    np.testing.assert_allclose(both["t"], both["t2"], rtol=1e-6)
    np.testing.assert_array_equal(both["n"], both["n2"])
    from_cache = A.audit_cache(cache)  # 03 lacks speaking status: left out as loso does
    from_labels = A.audit_labels(root / "labels.csv", exclude_sessions=["03"])
    assert from_cache["bite-boosting"]["folds"] == 3
    for m in A.AUDIT_MODELS:
        for k in METRIC_NAMES:
            assert from_cache[m]["mean"][k] == pytest.approx(from_labels[m]["mean"][k], abs=1e-6), (m, k)
    # the command line: both forms, JSON in the loso summary layout
    j1, j2 = tmp_path / "a1.json", tmp_path / "a2.json"
    assert main(["audit", str(cache), "--json", str(j1)]) == 0
    assert "bite-boosting" in capsys.readouterr().out
    assert main(["audit", "--labels", str(root / "labels.csv"), "--exclude-sessions", "03", "--json", str(j2)]) == 0
    d1, d2 = json.loads(j1.read_text()), json.loads(j2.read_text())
    assert list(d1) == list(A.AUDIT_MODELS)
    for m in A.AUDIT_MODELS:
        assert set(d1[m]) >= {"folds", "mean", "std"} and set(d1[m]["mean"]) == set(METRIC_NAMES)
        assert d1[m]["mean"] == pytest.approx(d2[m]["mean"], abs=1e-6)


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "labels.csv"
    bad.write_text(",Name,Session Number,Person Number,Start Frame,label\n0,01_1,01,1,abc,1\n")
    assert main(["audit", "--labels", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Start Frame" in err
    with pytest.raises(SystemExit, match="not both"):
        main(["audit"])
    assert main(["audit", str(tmp_path / "nocache")]) == 2
    assert "not a window cache" in capsys.readouterr().err
    table, _ = lift_table("reference", n_sessions=2, minutes=4.0)
    with pytest.raises(DataError, match="2-digit"):
        A.audit_labels(table, exclude_sessions=[9])
    with pytest.raises(DataError, match="at least 2 sessions"):
        A.audit_labels(table, exclude_sessions=["01"])
    with pytest.raises(DataError, match="window 1"):
        A.audit_loso(np.array([[1.0, 0], [np.nan, 1], [2, 2]]), np.array([0, 1, 1]), np.array(["01", "01", "02"]))
    (tmp_path / "x.json").write_text('{"svm": {"mean": {}}}')
    with pytest.raises(DataError, match="not a LOSO summary"):
        A.read_audit(tmp_path / "x.json")


# --------------------------------------------------------------------------- the report beside the paper


def _fake_run(root, model, nmcc, acc, *, pred_pos=0.7, epochs=(5, 20), max_epochs=20, class_weight="none", sessions=2):
    """A finished run directory with given means (summary; every session alike), per-fold epochs and
    predictions (of the first two sessions)."""
    d = root / model
    d.mkdir(parents=True)
    ids = [f"{i:02d}" for i in range(1, sessions + 1)]
    per = [{"session": s, **dict.fromkeys(METRIC_NAMES, 0.5), "accuracy": acc, "nmcc": nmcc} for s in ids]
    summary = {
        "folds": sessions,
        "mean": {**dict.fromkeys(METRIC_NAMES, 0.5), "accuracy": acc, "nmcc": nmcc},
        "std": dict.fromkeys(METRIC_NAMES, 0.01),
        "per_fold": per,
    }
    (d / "summary.json").write_text(json.dumps(summary))
    from sonnet_jax.presets import resolve

    run, _ = resolve("quick", model, {"train.max_epochs": max_epochs, "train.class_weight": class_weight})
    (d / "config.json").write_text(json.dumps({"format": "sonnet-jax-run/1", "run": run.to_dict()}))
    pd.DataFrame({"session": ["01", "02"], "epochs": list(epochs)}).to_csv(d / "per_fold.csv", index=False)
    rng = np.random.default_rng(0)
    lab = (rng.random(200) < 0.7).astype(int)
    prob = np.where(rng.random(200) < pred_pos, 0.9, 0.1)
    pd.DataFrame({"session": ["01"] * 100 + ["02"] * 100, "label": lab, "probability": prob}).to_csv(
        d / "predictions.csv", index=False
    )
    return d


def test_report_prints_paper_rows_audit_and_computed_findings(tmp_path):
    runs = [
        _fake_run(tmp_path, "always-feed", 0.5, 0.72, pred_pos=1.0),
        _fake_run(tmp_path, "svm", 0.55, 0.7),
        _fake_run(tmp_path, "triplet-sonnet", 0.60, 0.65, pred_pos=0.5, epochs=(20, 20), class_weight="balanced"),
        _fake_run(tmp_path, "triplet-tcn", 0.70, 0.80),
        _fake_run(tmp_path, "couplet-sonnet", 0.58, 0.74),
        _fake_run(tmp_path, "couplet-tcn", 0.52, 0.75),
    ]
    audit = {
        m: {
            "folds": 2,
            "mean": {**dict.fromkeys(METRIC_NAMES, 0.6), "nmcc": v},
            "std": dict.fromkeys(METRIC_NAMES, 0.0),
        }
        for m, v in (("always-feed", 0.5), ("bite-logistic", 0.56), ("bite-boosting", 0.62))
    }
    text = R.report_runs(runs, audit=audit)
    lines = text.splitlines()
    row = next(line for line in lines if line.startswith("| Triplet-SoNNET |"))
    assert row.endswith("| 0.82 / 0.86 / 0.87 / 0.86 / 0.77 |")  # the paper's row beside it
    assert next(line for line in lines if line.startswith("| Always Feed |")).endswith("0.72 / 0.72 / 1 / 0.83 / 0.5 |")
    assert any(
        line.startswith("| bite-boosting (bite features only) | 2 |") and line.endswith("| — |") for line in lines
    )
    found = {k: next(line for line in lines if line.startswith(f"- {claim}")) for k, claim, _ in F.PAPER_FINDINGS}
    # two sessions: no paired test can tell any two models apart (tests/test_verdicts.py has the rule)
    assert all(": not distinguishable (" in line for line in found.values()), found
    assert "Triplet-TCN 0.700" in found["best-nmcc"] and "over 2 sessions" in found["best-nmcc"]
    assert "stopped by the 20-epoch cap in 2/2 folds" in found["best-nmcc"]
    assert "class_weight=balanced" in found["best-nmcc"]
    assert "Triplet-SoNNET 0.650" in found["neural-accuracy"] and "predicts" in found["neural-accuracy"]
    placement = next(line for line in lines if line.startswith("- label placement"))
    assert "0.620" in placement and "Triplet-SoNNET" in placement and "Triplet-TCN" not in placement
    # eight sessions, each one way: the verdicts follow the numbers
    (tmp_path / "b").mkdir()
    runs2 = [
        _fake_run(tmp_path / "b", "always-feed", 0.5, 0.72, pred_pos=1.0, sessions=8),
        _fake_run(tmp_path / "b", "triplet-sonnet", 0.80, 0.85, sessions=8),
        _fake_run(tmp_path / "b", "triplet-tcn", 0.70, 0.80, sessions=8),
    ]
    text2 = R.report_runs(runs2)
    assert "- Triplet-SoNNET has the best nMCC (paper 0.77; next Triplet-TCN 0.72): reproduced" in text2
    assert "the linear SVM beats Always Feed in nMCC (paper 0.64 vs 0.5): not measured" in text2
    runs3 = [_fake_run(tmp_path / "c", m, v, 0.8, sessions=8) for m, v in (("triplet-sonnet", 0.6), ("svm", 0.7))]
    assert "- Triplet-SoNNET has the best nMCC (paper 0.77; next Triplet-TCN 0.72): reversed" in R.report_runs(runs3)
