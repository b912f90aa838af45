"""The reference exactly as it ran (shared/reference/models.md, "Training setup (reference code)" and
"What the reference code did beyond its arguments"): no L2, the TCN's class-sorted checkpoint
batches, its replayed 80/20 splits, its baselines; and every run directory's record of its splits."""

from __future__ import annotations

import gzip
import json
import tomllib
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pandas as pd
import pytest
from sklearn.linear_model import SGDClassifier
from sklearn.model_selection import KFold, train_test_split
from sklearn.preprocessing import MinMaxScaler

from sonnet_jax import config as C
from sonnet_jax.overrides import override
from sonnet_jax.presets import resolve
from tests.conftest import tiny_cache, tiny_run

ERRATA = Path(__file__).resolve().parent.parent / "sweeps" / "errata.toml"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tiny_cache(tmp_path_factory.mktemp("asran"))


# ------------------------------------------------------------------------------ 1. no L2
def test_reference_presets_give_every_model_l2_zero_and_the_errata_keep_the_argument(capsys):
    """`sonnet-jax config` at both reference presets shows model.l2 0 for every neural model; the errata's
    l2-arg variant puts 1e-4 back on the SoNNETs only, which a folded gamma grid then cannot take,
    while the reference recipe now can."""
    from sonnet_jax.cli import main
    from sonnet_jax.sweep.config import expand_grid, sweep_from_dict
    from sonnet_jax.train.folded_gamma import foldable

    for preset in ("reference", "reference-as-ran"):
        for m in C.NEURAL_MODELS:
            assert main(["config", "--preset", preset, "--model", m]) == 0
            assert json.loads(capsys.readouterr().out)["run"]["model"]["l2"] == 0.0, (preset, m)
    raw = tomllib.loads(ERRATA.read_text())
    points = expand_grid(sweep_from_dict(raw, str(ERRATA)))
    l2 = {p.model: p.params for p in points if p.variant == "l2-arg"}
    assert set(l2) == {"triplet-sonnet", "couplet-sonnet"}
    assert all(v["model.l2"] == 1e-4 and v["train.val_loss_l2"] for v in l2.values())
    assert "val-loss-l2" not in {p.variant for p in points}  # at L2 0 it would change nothing
    ref, _ = resolve("reference", "triplet-sonnet")
    assert foldable(ref) is None and "l2_dense" in foldable(override(ref, "model.l2=1e-4"))


@pytest.mark.slow
def test_reference_presets_add_no_l2_term_to_the_loss():
    """The L2 term each model's loss gets (the penalty the training step adds) is 0 at both reference
    presets for every model, and not at the paper preset's SoNNETs."""
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.spec import FeatureSpec

    spec = FeatureSpec.from_drop(("face",), fps=2.5)
    for m in C.NEURAL_MODELS:
        model = get_model(m)
        penalties = {}
        for preset in ("paper", "reference", "reference-as-ran"):
            run, _ = resolve(preset, m, {"model.w": 0.0625, "data.fps": 2.5, "data.drop": "face"})
            params = model.init(jax.random.PRNGKey(0), run.model, spec)["params"]
            penalties[preset] = float(model.l2_penalty(params, run.model))
        assert penalties["reference"] == penalties["reference-as-ran"] == 0.0
        assert (penalties["paper"] > 0) == ("sonnet" in m), (m, penalties)


# ------------------------------------------------------------------------------ 2. class-sorted checkpoint batches
# One small synthetic cache by hand: per session the windows' labels in cache order.
LABELS = {"01": [0, 1, 0, 1, 1, 0, 1, 1], "02": [0, 0, 1, 1, 1, 1, 0], "03": [1, 0, 1, 1, 0]}
# Batches of 3 of the test session's windows, (positives, negatives) each, worked out by hand:
# reference order = its positives in cache order, then its negatives.
REFERENCE_BATCHES = {"01": [(3, 0), (2, 1), (0, 2)], "02": [(3, 0), (1, 2), (0, 1)], "03": [(3, 0), (0, 2)]}
CACHE_BATCHES = {"01": [(1, 2), (2, 1), (2, 0)], "02": [(1, 2), (3, 0), (0, 1)], "03": [(2, 1), (1, 1)]}


def _hand_windows():
    session = np.array([s for s, ys in LABELS.items() for _ in ys])
    label = np.array([y for ys in LABELS.values() for y in ys], np.int32)
    return SimpleNamespace(session=session, label=label)


def _composition(label, val_idx, batch):
    y = label[np.asarray(val_idx)]
    return [(int(y[b : b + batch].sum()), int((1 - y[b : b + batch]).sum())) for b in range(0, len(y), batch)]


@pytest.mark.parametrize("f1_mode", ["batch-mean", "global"])
def test_test_session_validation_batches_come_class_sorted_under_batch_mean_f1(f1_mode):
    """The validation windows `loso` plans for a TCN under test-session validation: with the batch-mean
    F1 in the reference's order (its batches then hold one class where the hand table says so), with the
    global F1 in cache order. The batch-mean F1 of predicting 1 everywhere then follows the table:
    recall 1 on an all-positive batch, 0 on an all-negative one."""
    from sonnet_jax.train.engine import batch_mean_f1
    from sonnet_jax.train.runners import fold_plans

    w = _hand_windows()
    run, _ = tiny_run(
        "triplet-tcn", **{"train.validation": "test-session", "train.checkpoint_f1": f1_mode, "train.batch_size": 3}
    )
    plans = fold_plans(w, run)
    want = REFERENCE_BATCHES if f1_mode == "batch-mean" else CACHE_BATCHES
    assert {p.test_session: _composition(w.label, p.val_idx, 3) for p in plans} == want
    for p in plans:  # the training windows do not move
        assert not np.isin(p.train_idx, p.test_idx).any() and sorted(p.val_idx) == list(p.test_idx)
        y = w.label[p.val_idx][None]
        got = batch_mean_f1(np.ones(y.shape), y, np.ones(y.shape, bool), 3)[0]
        f1 = [2 * pos / (2 * pos + neg) if pos else 0.0 for pos, neg in want[p.test_session]]
        assert got == pytest.approx(np.mean(f1), abs=1e-5)


# ------------------------------------------------------------------------------ 3. the replayed splits
def _oracle_splits(label, session, seed=42, test_size=0.2):
    """scikit-learn's own KFold and train_test_split in the reference's call sequence
    (src/models/tcn_model.py, interleaved_net.py): both seeds on numpy's global stream, KFold once over
    the arrays (all positives, then all negatives), then per fold in sorted session order a split of
    range(len(X_train_ids)) with no random_state. Returns {session: (train, val)} as cache indices."""
    order = [i for i in range(len(label)) if label[i] == 1] + [i for i in range(len(label)) if label[i] == 0]
    y = np.asarray(label)[order]
    ids = [session[i] for i in order]
    saved = np.random.get_state()
    try:
        np.random.seed(seed)  # np.random.seed(seed)
        np.random.seed(seed)  # tensorflow.keras.utils.set_random_seed(seed) seeds numpy's stream again
        list(KFold(n_splits=10, shuffle=True).split(np.zeros((len(y), 1)), y))
        out = {}
        for s in sorted(set(ids)):
            x_train_ids = [j for j in range(len(y)) if ids[j] != s]
            x_ids = list(range(len(x_train_ids)))
            tr, va, _, _ = train_test_split(x_ids, y[x_train_ids], test_size=test_size)
            out[s] = ([order[x_train_ids[k]] for k in tr], [order[x_train_ids[k]] for k in va])
    finally:
        np.random.set_state(saved)
    return out


def test_reference_split_replay_equals_sklearn_in_the_reference_call_sequence(cache):
    """val_split=reference: every fold's validation windows (set and order) and training windows are the
    ones scikit-learn draws in the reference's sequence; on the selected folds only, the draws of the
    folds left out still happen; a TCN validating on the test session trains on the same windows."""
    from sonnet_jax.train.runners import fold_plans, load_run_data

    for model in ("triplet-sonnet", "triplet-tcn"):
        run, _ = resolve("reference-as-ran", model, {"data.fps": 5.0, "data.drop": "face"})
        w, _ = load_run_data(cache, run)
        oracle = _oracle_splits(w.label, w.session, seed=42)
        plans = fold_plans(w, run)
        assert [p.test_session for p in plans] == sorted(oracle)
        for p in plans:
            tr, va = oracle[p.test_session]
            if model == "triplet-sonnet":
                assert p.val_idx.tolist() == va  # the set and the order
            else:  # the TCN validated on the test session: the split is drawn, its val share unused
                assert sorted(p.val_idx.tolist()) == p.test_idx.tolist()
            assert p.train_idx.tolist() == tr
    run, _ = resolve("reference-as-ran", "triplet-sonnet", {"data.fps": 5.0, "data.test_sessions": ["02", "04"]})
    w, _ = load_run_data(cache, run)
    oracle = _oracle_splits(w.label, w.session, seed=42)
    assert {p.test_session: p.val_idx.tolist() for p in fold_plans(w, run)} == {s: oracle[s][1] for s in ("02", "04")}
    other = _oracle_splits(w.label, w.session, seed=7)
    plans7 = fold_plans(w, override(run, "train.seed=7"))
    assert plans7[0].val_idx.tolist() == other["02"][1] != oracle["02"][1]


@pytest.mark.parametrize("split", ["random", "sessions", "reference"])
def test_every_run_directory_records_each_folds_windows(cache, tmp_path, split):
    """splits.csv.gz names each fold's training and validation windows by (session, diner, start_frame)
    in the plan's order, for every split mode."""
    from sonnet_jax.train.runners import fold_plans, load_run_data, run_loso

    run, exe = tiny_run("always-feed", **{"train.val_split": split})
    run_loso(cache, run, tmp_path / "r", exe, quiet=True)
    with gzip.open(tmp_path / "r" / "splits.csv.gz", "rt") as f:
        got = pd.read_csv(f, dtype={"test_session": str, "session": str, "diner": str})
    w, _ = load_run_data(cache, run)
    plans = fold_plans(w, run)
    assert sorted(set(got["test_session"])) == [p.test_session for p in plans]
    for p in plans:
        for role, idx in (("train", p.train_idx), ("val", p.val_idx)):
            rows = got[(got["test_session"] == p.test_session) & (got["role"] == role)].sort_values("position")
            assert list(zip(rows["session"], rows["diner"], rows["start_frame"])) == list(
                zip(w.session[idx].astype(str), w.diner[idx].astype(str), w.start_frame[idx].tolist())
            )
        assert p.test_session not in set(got[got["test_session"] == p.test_session]["session"])


# ------------------------------------------------------------------------------ 4. the baselines as they ran
def test_reference_as_ran_baselines_differ_from_reference_in_the_scaler_settings_only_where_the_code_did():
    for m in ("svm", "logistic-sgd"):
        ref, _ = resolve("reference", m)
        ran, _ = resolve("reference-as-ran", m)
        assert ran.key() != ref.key()
        assert (ran.train.scale, ran.train.scaler_fit, ran.train.scale_bite) == ("minmax", "all", False)
        assert (ref.train.scale, ref.train.scaler_fit, ref.train.scale_bite) == ("auto", "train", True)
        assert (ran.model.gamma, ran.model.svm_early_stopping, ran.data.fps) == (1, False, 30.0)
    for m in C.NEURAL_MODELS:  # and every neural model in the split setting
        assert resolve("reference", m)[0].train.val_split == "random"
        assert resolve("reference-as-ran", m)[0].train.val_split == "reference"


@pytest.mark.parametrize("name, loss", [("logistic-sgd", "log_loss"), ("svm", "hinge")])
def test_reference_as_ran_baseline_is_the_sklearn_pipeline_of_ml_models(cache, monkeypatch, name, loss):
    """A reference-as-ran baseline fold as `loso` computes it equals ml_models.py's pipeline built from
    scikit-learn: MinMaxScaler on every window's flattened (diner, frame, column) values, test session
    included; the bite features appended once and raw; SGDClassifier with its defaults on all training
    windows (no validation share)."""
    from sonnet_jax.models import baselines as B
    from sonnet_jax.train.runners import fold_plans, load_run_data, run_baseline

    run, _ = resolve("reference-as-ran", name, {"data.fps": 5.0, "data.drop": "face"})
    w, spec = load_run_data(cache, run)
    plans = fold_plans(w, run)[:2]
    scores, decision = [], B.svm_decision
    monkeypatch.setattr(B, "svm_decision", lambda *a, **k: scores.append(decision(*a, **k)) or scores[-1])
    per_fold, probs = run_baseline(run, w, spec, plans)
    flat = np.asarray(w.x, np.float32).reshape(len(w.x), -1)
    z = np.concatenate([MinMaxScaler().fit_transform(flat).astype(np.float32), w.bite.astype(np.float32)], axis=1)
    for p, got, pf in zip(plans, scores, per_fold):
        tr = np.sort(np.concatenate([p.train_idx, p.val_idx]))
        clf = SGDClassifier(loss=loss, random_state=42).fit(z[tr], w.label[tr])
        assert clf.coef_.shape[1] == flat.shape[1] + 2  # the bite features once
        score = clf.decision_function(z[p.test_idx])
        np.testing.assert_allclose(got, score, rtol=1e-3, atol=1e-3 * np.abs(score).max())
        assert pf["accuracy"] == pytest.approx(np.mean((score > 0) == w.label[p.test_idx]))
    # the default baseline (standard scaler on the training windows, bites scaled and repeated, early stopping)
    # gives other scores on the same folds
    ref, _ = resolve("reference", name, {"data.fps": 5.0, "data.drop": "face"})
    assert not np.allclose(run_baseline(ref, w, spec, plans[:1])[1][0], probs[0])
