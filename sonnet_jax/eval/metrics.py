"""Binary classification metrics in JAX (jit-compiled, batched over folds) and LOSO aggregation.

All metric functions reduce over the LAST axis and keep any leading batch axes, so a
(K, N) array of K padded test folds gives metrics of shape (K,). `mask` (bool, same
shape as the labels, or broadcastable to it) marks the valid entries; padded entries
count nowhere.

Conventions (identical to scikit-learn with ``zero_division=0``, i.e. sklearn's
default "warn" behaviour without the warning):
- precision = 0 when nothing is predicted positive (tp + fp == 0);
- recall = 0 when there are no positive labels (tp + fn == 0);
- F1 = 2 tp / (2 tp + fp + fn), 0 when that denominator is 0;
- MCC = 0 when any of the four marginal sums (tp+fp, tp+fn, tn+fp, tn+fn) is 0;
  nMCC = (MCC + 1) / 2, so 0.5 is chance (a constant predictor scores 0.5).
- A fold with no valid entry at all (an entirely masked row) gives NaN for EVERY
  metric: there is nothing to measure, and NaN cannot be mistaken for a score.
  `aggregate` refuses such folds.

Counts are exact int32 sums; the ratios are float32. MCC is computed as
(tp*tn - fp*fn) / (sqrt((tp+fp)(tp+fn)) * sqrt((tn+fp)(tn+fn))) in float32, so no
integer product can overflow; its absolute error is about 1e-7.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

METRIC_NAMES = ("accuracy", "precision", "recall", "f1", "nmcc")


def _as_bool(a) -> jax.Array:
    a = jnp.asarray(a)
    return a if a.dtype == jnp.bool_ else a != 0


def _full_mask(y_true: jax.Array, mask) -> jax.Array:
    if mask is None:
        return jnp.ones(y_true.shape, dtype=jnp.bool_)
    return jnp.broadcast_to(_as_bool(mask), y_true.shape)


@jax.jit
def confusion(y_true, y_pred, mask=None):
    """(tp, fp, fn, tn) as int32 arrays with the leading batch shape of `y_true`.

    Labels and predictions are read as booleans (nonzero = positive).
    """
    t = _as_bool(y_true)
    p = jnp.broadcast_to(_as_bool(y_pred), t.shape)
    m = _full_mask(t, mask)

    def count(c):
        return jnp.sum(c & m, axis=-1, dtype=jnp.int32)

    return count(t & p), count(~t & p), count(t & ~p), count(~t & ~p)


def _safe_div(num, den):
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


@jax.jit
def _metrics_from_counts(tp, fp, fn, tn) -> dict[str, jax.Array]:
    f = jnp.float32
    tp_, fp_, fn_, tn_ = (c.astype(f) for c in (tp, fp, fn, tn))
    n = tp + fp + fn + tn
    empty = n == 0
    accuracy = _safe_div(tp_ + tn_, n.astype(f))
    precision = _safe_div(tp_, tp_ + fp_)
    recall = _safe_div(tp_, tp_ + fn_)
    f1 = _safe_div(2.0 * tp_, 2.0 * tp_ + fp_ + fn_)
    den_a = jnp.sqrt((tp_ + fp_) * (tp_ + fn_))
    den_b = jnp.sqrt((tn_ + fp_) * (tn_ + fn_))
    degenerate = (tp + fp == 0) | (tp + fn == 0) | (tn + fp == 0) | (tn + fn == 0)
    safe_a = jnp.where(degenerate, 1.0, den_a)
    safe_b = jnp.where(degenerate, 1.0, den_b)
    mcc = jnp.where(degenerate, 0.0, ((tp_ * tn_ - fp_ * fn_) / safe_a) / safe_b)
    mcc = jnp.clip(mcc, -1.0, 1.0)
    out = {
        "accuracy": accuracy,
        "precision": precision,
        "recall": recall,
        "f1": f1,
        "mcc": mcc,
        "nmcc": (mcc + 1.0) / 2.0,
    }
    nan = jnp.float32(jnp.nan)
    return {k: jnp.where(empty, nan, v).astype(f) for k, v in out.items()}


@jax.jit
def binary_metrics(y_true, y_pred, mask=None) -> dict[str, jax.Array]:
    """accuracy, precision, recall, f1, mcc, nmcc (float32, leading batch shape) from 0/1 arrays."""
    return _metrics_from_counts(*confusion(y_true, y_pred, mask))


def _logit_threshold(threshold) -> float:
    t = float(threshold)
    if not 0.0 < t < 1.0:
        raise ValueError(f"threshold must lie strictly between 0 and 1, got {threshold!r}")
    return math.log(t) - math.log1p(-t)


@jax.jit
def _metrics_from_logits(y_true, logits, mask, cut):
    return binary_metrics(y_true, jnp.asarray(logits) >= cut, mask)


def metrics_from_logits(y_true, logits, mask=None, threshold: float = 0.5) -> dict[str, jax.Array]:
    """Metrics of the prediction sigmoid(logits) >= threshold.

    Compared in logit space (logits >= log(t / (1 - t)); 0 for t = 0.5), which equals the
    probability rule in exact arithmetic and avoids float32 saturation of the sigmoid.
    So a score s of a margin classifier (threshold 0) is predicted positive iff s >= 0.
    """
    return _metrics_from_logits(y_true, logits, mask, jnp.float32(_logit_threshold(threshold)))


def split_folds(sessions: Sequence[str], metrics: Mapping[str, Any]) -> list[dict]:
    """Turn batched metrics (each of shape (K,)) into K per-fold dicts {"session": s, name: float}."""
    sessions = list(sessions)
    arrs = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in metrics.items()}
    for k, v in arrs.items():
        if v.shape[0] != len(sessions):
            raise ValueError(f"metric {k!r} has {v.shape[0]} folds but {len(sessions)} sessions were given")
    return [{"session": s, **{k: float(v[i]) for k, v in arrs.items()}} for i, s in enumerate(sessions)]


def aggregate(per_fold: Iterable[Mapping[str, Any]]) -> dict:
    """LOSO summary as the paper reports it: metrics per test session, then mean and std over sessions.

    `std` is the POPULATION standard deviation over sessions (ddof=0, numpy's default).
    Each fold dict needs "session" (2-digit string) and every name in METRIC_NAMES (extra
    keys are ignored). Folds keep their input order. Returns plain Python floats:
    {"folds": n, "mean": {name: v}, "std": {name: v}, "per_fold": [{"session": "07", name: v, ...}]}.
    Raises ValueError for no folds, a repeated or malformed session id, a missing metric,
    or a non-finite value (e.g. an empty, entirely masked test fold).
    """
    rows = []
    seen = set()
    for i, fold in enumerate(per_fold):
        s = fold.get("session")
        if not (isinstance(s, str) and len(s) == 2 and s.isdigit()):
            raise ValueError(f"fold {i}: 'session' must be a 2-digit string like '07', got {s!r}")
        if s in seen:
            raise ValueError(f"fold {i}: session {s!r} appears twice")
        seen.add(s)
        row = {"session": s}
        for name in METRIC_NAMES:
            if name not in fold:
                raise ValueError(f"fold {i} (session {s}): missing metric {name!r}")
            v = float(np.asarray(fold[name]))
            if not math.isfinite(v):
                raise ValueError(f"fold {i} (session {s}): metric {name!r} is {v} (an empty test fold has no metrics)")
            row[name] = v
        rows.append(row)
    if not rows:
        raise ValueError("aggregate: no folds given")
    table = np.array([[r[n] for n in METRIC_NAMES] for r in rows], dtype=np.float64)
    mean = table.mean(axis=0)
    std = table.std(axis=0, ddof=0)
    return {
        "folds": len(rows),
        "mean": {n: float(mean[j]) for j, n in enumerate(METRIC_NAMES)},
        "std": {n: float(std[j]) for j, n in enumerate(METRIC_NAMES)},
        "per_fold": rows,
    }
