"""Baselines of the paper's Table 2: "Always Feed" and linear models trained with SGD.

Always Feed predicts 1 for every window; it is evaluated per test session (LOSO) and
averaged over sessions like every other model.

Two linear models share one design and one fitting procedure (scikit-learn SGDClassifier,
L2 penalty) and differ only in the loss (`LOSSES`): "svm" is the linear SVM (hinge loss),
"logistic-sgd" is logistic regression by SGD (log loss; the reference pipeline's
`SGDClassifier(loss='log')` in src/models/ml_models.py, `loss="log_loss"` in current
scikit-learn). Both see one window as the flattened (3, T, F) features of target, left and
right diner, followed by the two bite features (time since last bite, number of bites)
repeated `gamma` times.

By default (`svm_fit`'s defaults; every preset but `reference-as-ran`): a StandardScaler per
flattened column, i.e. per (diner, frame, feature), and per bite column, fitted on the
fold's training windows only (all of them, including the share that early stopping holds
out); the repeated bite copies are scaled like the bite columns they copy; SGDClassifier
with early stopping on a stratified `validation_fraction` share (below).

How that differs from the reference's ml_models.py (at e948ccb), and what reproduces it
(`reference-as-ran` sets all of it for both linear models; `linear_options` maps a RunConfig
to the keywords):
- Scaler: the reference fits a MinMaxScaler per diner on `window.reshape(N, -1)`, one column
  per (frame, feature), on *all* windows, the test session's included: `scaler="minmax"`,
  `scaler_fit="all"` (`train.scale=minmax`, `train.scaler_fit=all`).
- Bite features: the reference appends them once (`--num_global_feats_repeat` defaults to 0
  there) and raw: `gamma=1`, `scale_bite=False` (`model.gamma=1`, `train.scale_bite=false`).
- No validation split: `SGDClassifier(loss='log')` with every default (`early_stopping=False`,
  `max_iter=1000`, `tol=1e-3`, `alpha=1e-4`), fitted on all of the fold's training windows and
  stopped on the training loss: `early_stopping=False` (`model.svm_early_stopping=false`). Its
  `random_state` is None there (numpy's global stream); here it is `seed`.
- Frame rate: ml_models.py calls `organize_data` without the 15 fps flag, so its windows are
  the 180-frame 30 fps ones: `reference-as-ran` sets `data.fps=30` for the linear models and
  needs a 30 fps window cache (`sonnet-jax windows SOURCE --fps 30`; a 15 fps cache is refused
  with that advice). At HHCD size (8,834 windows with speaking status) a row has
  3 x 180 x 173 + 2 = 93,422 columns: the float32 design is 3.3 GB, in memory under
  `MEMORY_BYTES`.
- The reference's "Linear SVM" is an exact `svm.SVC(C=1, kernel='linear')` (libsvm), not
  reproduced: scikit-learn documents its fit time as at least quadratic in the number of
  windows, with 93,422 columns each at paper size. "svm" here is the paper's row name,
  "Linear SVM (SGD)", taken literally (hinge loss by SGD); which model produced that row is
  not stated.
- The reference asserts that its arrays hold no NaN; a window cache holds none either.
  NaN, if present, becomes 0 after scaling (the training mean under the standard scaler);
  +-inf is an error.

Memory: `x` may be a np.memmap. Rows are read and scaled chunk by chunk (`chunk_bytes`
of float32 at a time). When the scaled float32 training matrix fits in `memory_bytes`,
it is built once and SGDClassifier.fit runs with its own early stopping
(validation_fraction=0.2, stratified, random_state=seed) or without it. Otherwise the same
procedure runs out of core: a stratified 20 % validation split (StratifiedShuffleSplit with
the same seed, i.e. the split SGDClassifier would make), then epochs of partial_fit over
shuffled chunks with sklearn's stopping rule (stop after `n_iter_no_change` epochs whose
validation accuracy, or without early stopping the mean training loss evaluated after the
epoch, does not beat the best by `tol`). The two paths are the same algorithm but not
bit-identical (partial_fit restarts the per-call shuffling).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import SGDClassifier
from sklearn.model_selection import StratifiedShuffleSplit
from sklearn.preprocessing import MinMaxScaler, StandardScaler

from sonnet_jax.data.errors import DataError
from sonnet_jax.eval import metrics as M

LOSSES = {"svm": "hinge", "logistic-sgd": "log_loss"}  # baseline name -> SGDClassifier loss
SCALERS = ("standard", "minmax", "none")  # the design columns' scaler (fitted per flattened column)
MEMORY_BYTES = 4 << 30  # scaled training matrix larger than this -> out-of-core partial_fit
CHUNK_BYTES = 64 << 20  # float32 bytes of flattened rows read / scaled at a time


def _is_session_id(s) -> bool:
    return isinstance(s, str) and len(s) == 2 and s.isdigit()


# --------------------------------------------------------------------------- always feed


def always_feed_loso(labels: pd.DataFrame, exclude_sessions: Sequence[str] = ("09",)) -> dict:
    """LOSO summary (metrics.aggregate layout) of predicting 1 for every window of each session.

    `labels` is a label table (sonnet_jax.data.labels: columns "Session Number", "label", ...).
    Sessions in `exclude_sessions` (2-digit strings; default "09", which lacks speaking status)
    are left out; ids absent from the table are ignored.
    """
    if isinstance(exclude_sessions, str):
        exclude_sessions = (exclude_sessions,)
    for s in exclude_sessions:
        if not _is_session_id(s):
            raise DataError(f"always_feed_loso: excluded session ids must be 2-digit strings like '09', got {s!r}")
    for c in ("Session Number", "label"):
        if c not in labels.columns:
            raise DataError(f"always_feed_loso: label table lacks column {c!r}")
    sess = labels["Session Number"]
    bad = ~sess.map(_is_session_id)
    if bad.any():
        raise DataError(f"always_feed_loso: 'Session Number' must hold 2-digit strings, got {sess[bad].iloc[0]!r}")
    lab = pd.to_numeric(labels["label"], errors="coerce")
    if not lab.isin([0, 1]).all():
        raise DataError("always_feed_loso: column 'label' must be 0 or 1")
    if not len(labels):
        raise DataError("always_feed_loso: the label table holds no rows (a header only?): no window to predict")
    keep = ~sess.isin(list(exclude_sessions))
    groups = [(s, g.to_numpy(np.int32)) for s, g in lab[keep].groupby(sess[keep], sort=True)]
    if not groups:
        raise DataError(f"always_feed_loso: no sessions left after excluding {list(exclude_sessions)}")
    n_max = max(len(g) for _, g in groups)
    y = np.zeros((len(groups), n_max), np.int32)
    mask = np.zeros((len(groups), n_max), bool)
    for i, (_, g) in enumerate(groups):
        y[i, : len(g)] = g
        mask[i, : len(g)] = True
    m = M.binary_metrics(y, np.ones_like(y), mask)
    return M.aggregate(M.split_folds([s for s, _ in groups], m))


# --------------------------------------------------------------------------- linear SVM, logistic SGD


@dataclass
class LinearSGD:
    """A fitted linear baseline: the scaler (over flattened window + 2 bite columns) and the classifier."""

    scaler: StandardScaler | MinMaxScaler | None  # None: unscaled
    clf: SGDClassifier
    gamma: int
    window_shape: tuple[int, ...]  # (3, T, F)
    n_iter: int  # epochs run
    out_of_core: bool
    loss: str = "hinge"  # SGDClassifier loss: "hinge" (linear SVM) or "log_loss" (logistic)
    scale_bite: bool = True  # the bite columns scaled like the window columns (False: raw)


def _check_loss(loss: str) -> str:
    if loss not in LOSSES.values():
        raise ValueError(f"loss must be one of {sorted(LOSSES.values())} (baselines {list(LOSSES)}), got {loss!r}")
    return loss


def _check_inputs(x, bite, y=None, gamma: int = 0, name: str = "x"):
    if x.ndim != 4 or x.shape[1] != 3:
        raise ValueError(f"{name} must be windows of shape (N, 3, T, F) (target, left, right), got {x.shape}")
    n = x.shape[0]
    if gamma < 0 or int(gamma) != gamma:
        raise ValueError(f"gamma must be a non-negative integer, got {gamma!r}")
    if bite is None:
        if gamma > 0:
            raise ValueError("bite features are required when gamma > 0")
    else:
        bite = np.asarray(bite)
        if bite.shape != (n, 2):
            raise ValueError(f"bite must have shape ({n}, 2) (time_since_last_bite, num_bites), got {bite.shape}")
    if y is not None:
        y = np.asarray(y)
        if y.shape != (n,):
            raise ValueError(f"y must have shape ({n},), got {y.shape}")
        if not np.isin(y, (0, 1)).all():
            raise ValueError("y must hold 0/1 labels")
        y = y.astype(np.int64)
    return bite, y


def _chunks(idx: np.ndarray, row_floats: int, chunk_bytes: int):
    step = max(1, int(chunk_bytes) // (4 * max(1, row_floats)))
    for i in range(0, len(idx), step):
        yield idx[i : i + step]


def _raw_rows(x, bite, rows: np.ndarray, use_bite: bool) -> np.ndarray:
    """Flattened float32 rows (+ 2 bite columns) for sorted row indices (memmap-friendly)."""
    flat = x.reshape(x.shape[0], -1)  # a view for C-contiguous arrays / memmaps
    if len(rows) and rows[-1] - rows[0] + 1 == len(rows):
        part = flat[rows[0] : rows[-1] + 1]
    else:
        part = flat[rows]
    part = np.asarray(part, dtype=np.float32)
    if use_bite:
        part = np.concatenate([part, np.asarray(bite[rows], dtype=np.float32)], axis=1)
    if np.isinf(part).any():
        raise ValueError("window or bite features contain +-inf")
    return part


def _fit_scaler(x, bite, idx, use_bite, chunk_bytes, kind: str = "standard"):
    """The design's scaler fitted chunk by chunk on rows `idx`: one per flattened column, i.e. per
    (diner, frame, feature) and bite column; None for ``kind="none"``."""
    if kind == "none":
        return None
    sc = StandardScaler() if kind == "standard" else MinMaxScaler()
    width = int(np.prod(x.shape[1:])) + 2 * use_bite
    for rows in _chunks(np.sort(idx), width, chunk_bytes):
        sc.partial_fit(_raw_rows(x, bite, rows, use_bite))
    return sc


def _affine(scaler, width: int, scale_bite: bool, use_bite: bool) -> tuple[np.ndarray, np.ndarray]:
    """(shift, divisor) float32 of a fitted scaler: z = (raw - shift) / divisor. StandardScaler: mean and
    standard deviation; MinMaxScaler: min and range (a constant column: range 1, as scikit-learn);
    None: the identity. ``scale_bite=False`` leaves the two bite columns raw."""
    if scaler is None:
        shift, div = np.zeros(width, np.float32), np.ones(width, np.float32)
    elif isinstance(scaler, MinMaxScaler):
        rng = np.asarray(scaler.data_range_, np.float64)
        shift, div = np.asarray(scaler.data_min_, np.float32), np.where(rng == 0, 1.0, rng).astype(np.float32)
    else:
        shift, div = scaler.mean_.astype(np.float32), scaler.scale_.astype(np.float32)
    if use_bite and not scale_bite:
        shift, div = shift.copy(), div.copy()
        shift[-2:], div[-2:] = 0.0, 1.0
    return shift, div


def _scaled_rows(model_scaler, gamma, x, bite, rows, scale_bite: bool = True) -> np.ndarray:
    """Scaled design rows (len(rows), D + 2*gamma) float32, NaN -> 0 (the training mean under the
    standard scaler, the minimum under min-max; a window cache holds no NaN)."""
    use_bite = gamma > 0
    z = _raw_rows(x, bite, rows, use_bite)
    shift, div = _affine(model_scaler, z.shape[1], scale_bite, use_bite)
    z -= shift
    z /= div
    np.nan_to_num(z, copy=False, nan=0.0)
    if use_bite:
        z = np.concatenate([z[:, :-2], np.tile(z[:, -2:], (1, int(gamma)))], axis=1)
    return z


def _design(scaler, gamma, x, bite, idx, chunk_bytes, scale_bite: bool = True) -> np.ndarray:
    d = int(np.prod(x.shape[1:])) + 2 * int(gamma)
    out = np.empty((len(idx), d), np.float32)
    pos = 0
    for rows in _chunks(idx, d, chunk_bytes):
        order = np.argsort(rows, kind="stable")
        block = _scaled_rows(scaler, gamma, x, bite, rows[order], scale_bite)
        out[pos + order] = block
        pos += len(rows)
    return out


def linear_options(run) -> dict:
    """The svm_fit keywords a RunConfig sets beyond gamma, alpha, seed and loss: the scaler
    (``train.scale``: "auto" is the standard scaler), where it is fitted (``train.scaler_fit``),
    whether the bite columns are scaled (``train.scale_bite``), SGD's early stopping and its share
    (``model.svm_early_stopping``, ``train.val_fraction``)."""
    return {
        "scaler": {"auto": "standard", "minmax": "minmax", "none": "none"}[run.train.scale],
        "scaler_fit": run.train.scaler_fit,
        "scale_bite": run.train.scale_bite,
        "early_stopping": run.model.svm_early_stopping,
        "validation_fraction": run.train.val_fraction,
    }


def svm_fit(
    x_train,
    bite_train,
    y_train,
    *,
    gamma: int = 100,
    alpha: float = 1e-4,
    seed: int = 0,
    max_iter: int = 1000,
    tol: float = 1e-3,
    n_iter_no_change: int = 5,
    validation_fraction: float = 0.2,
    index: np.ndarray | None = None,
    memory_bytes: int = MEMORY_BYTES,
    chunk_bytes: int = CHUNK_BYTES,
    loss: str = "hinge",
    scaler: str = "standard",
    scaler_fit: str = "train",
    scale_bite: bool = True,
    early_stopping: bool = True,
) -> LinearSGD:
    """Fit the SGD linear model on windows x (N, 3, T, F), bite (N, 2), labels y (N,) in {0, 1}.

    `loss` "hinge" is the linear SVM, "log_loss" logistic regression (`LOSSES`).
    `index` (optional) selects the training rows of x / bite / y without copying x (use it
    with a np.memmap). Deterministic for a given `seed`.

    `scaler` ("standard" | "minmax" | "none", one per flattened column) is fitted on the training
    rows, or with ``scaler_fit="all"`` on every row of x (the reference's, test rows included);
    ``scale_bite=False`` leaves the bite columns raw. ``early_stopping=False`` is SGDClassifier's
    default: no validation share, every training row is fitted, and the epochs stop when the training
    loss stops improving by `tol` (out of core: the loss evaluated after each epoch).
    """
    _check_loss(loss)
    if scaler not in SCALERS or scaler_fit not in ("train", "all"):
        raise ValueError(
            f"scaler must be one of {SCALERS} and scaler_fit 'train' or 'all', got {scaler!r}, {scaler_fit!r}"
        )
    bite_train, y_all = _check_inputs(x_train, bite_train, y_train, gamma, "x_train")
    idx = np.arange(x_train.shape[0]) if index is None else np.asarray(index, dtype=np.int64)
    if idx.ndim != 1 or len(idx) == 0:
        raise ValueError("svm_fit: no training rows")
    y = y_all[idx]
    counts = np.bincount(y, minlength=2)
    if counts.min() < 2:
        raise ValueError(f"svm_fit: training data needs at least 2 windows of each class, got {counts.tolist()}")
    gamma = int(gamma)
    fit_rows = np.arange(x_train.shape[0]) if scaler_fit == "all" else idx
    sc = _fit_scaler(x_train, bite_train, fit_rows, gamma > 0, chunk_bytes, scaler)
    clf = SGDClassifier(
        loss=loss,
        penalty="l2",
        alpha=alpha,
        max_iter=max_iter,
        tol=tol,
        early_stopping=early_stopping,
        validation_fraction=validation_fraction,
        n_iter_no_change=n_iter_no_change,
        random_state=seed,
    )
    d = int(np.prod(x_train.shape[1:])) + 2 * gamma
    if len(idx) * d * 4 <= memory_bytes:
        z = _design(sc, gamma, x_train, bite_train, idx, chunk_bytes, scale_bite)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            clf.fit(z, y)
        n_iter, ooc = int(clf.n_iter_), False
    else:
        clf.set_params(early_stopping=False)  # partial_fit refuses it; we stop early ourselves
        n_iter, ooc = (
            _fit_out_of_core(
                clf,
                sc,
                gamma,
                x_train,
                bite_train,
                idx,
                y,
                seed=seed,
                max_iter=max_iter,
                tol=tol,
                n_iter_no_change=n_iter_no_change,
                validation_fraction=validation_fraction,
                chunk_bytes=chunk_bytes,
                scale_bite=scale_bite,
                early_stopping=early_stopping,
            ),
            True,
        )
    return LinearSGD(
        scaler=sc,
        clf=clf,
        gamma=gamma,
        window_shape=tuple(x_train.shape[1:]),
        n_iter=n_iter,
        out_of_core=ooc,
        loss=loss,
        scale_bite=scale_bite,
    )


def _fit_out_of_core(
    clf,
    scaler,
    gamma,
    x,
    bite,
    idx,
    y,
    *,
    seed,
    max_iter,
    tol,
    n_iter_no_change,
    validation_fraction,
    chunk_bytes,
    scale_bite=True,
    early_stopping=True,
) -> int:
    """Epochs of partial_fit with sklearn's stopping rule: on a stratified validation share's accuracy
    (early stopping), or on the mean training loss after each epoch (no early stopping)."""
    if early_stopping:
        split = StratifiedShuffleSplit(test_size=validation_fraction, random_state=seed)
        tr, va = next(split.split(np.zeros((len(y), 1)), y))
    else:
        tr = va = np.arange(len(y))
    rng = np.random.default_rng(seed)
    d = int(np.prod(x.shape[1:])) + 2 * gamma
    classes = np.array([0, 1])
    best, no_improvement, epoch = -np.inf, 0, 0
    for epoch in range(1, max_iter + 1):  # noqa: B007 (the epoch count is returned)
        perm = tr[rng.permutation(len(tr))]
        for part in _chunks(perm, d, chunk_bytes):
            order = np.argsort(idx[part], kind="stable")
            z = _scaled_rows(scaler, gamma, x, bite, idx[part][order], scale_bite)
            clf.partial_fit(z, y[part][order], classes=classes)
        total = 0.0
        for part in _chunks(va, d, chunk_bytes):
            order = np.argsort(idx[part], kind="stable")
            z = _scaled_rows(scaler, gamma, x, bite, idx[part][order], scale_bite)
            if early_stopping:
                total += float((clf.predict(z) == y[part][order]).sum())
            else:  # minus the training loss: sklearn's rule "loss > best - tol" is "score < best + tol"
                margin = (2.0 * y[part][order] - 1.0) * clf.decision_function(z)
                loss = np.maximum(0.0, 1.0 - margin) if clf.loss == "hinge" else np.logaddexp(0.0, -margin)
                total -= float(loss.sum())
        score = total / len(va)
        if score < best + tol:
            no_improvement += 1
        else:
            no_improvement = 0
        best = max(best, score)
        if no_improvement >= n_iter_no_change:
            break
    return epoch


def svm_decision(
    model: LinearSGD, x, bite, *, index: np.ndarray | None = None, chunk_bytes: int = CHUNK_BYTES
) -> np.ndarray:
    """Margin scores (float32, (N,) or (len(index),)). For the log loss the score is the logit of
    the fitted probability.

    The LOSO runner (sonnet_jax/train/runners.py: run_baseline) predicts class 1 for score > 0, as
    sklearn's predict does, and writes sigmoid(score) as the probability.
    """
    bite, _ = _check_inputs(x, bite, None, model.gamma)
    if tuple(x.shape[1:]) != model.window_shape:
        raise ValueError(f"x windows have shape {tuple(x.shape[1:])}, the model was fitted on {model.window_shape}")
    idx = np.arange(x.shape[0]) if index is None else np.asarray(index, dtype=np.int64)
    d = int(np.prod(x.shape[1:])) + 2 * model.gamma
    out = np.empty(len(idx), np.float32)
    pos = 0
    for rows in _chunks(idx, d, chunk_bytes):
        order = np.argsort(rows, kind="stable")
        z = _scaled_rows(model.scaler, model.gamma, x, bite, rows[order], model.scale_bite)
        out[pos + order] = model.clf.decision_function(z).astype(np.float32)
        pos += len(rows)
    return out
