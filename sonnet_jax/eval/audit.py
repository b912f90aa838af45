"""Shortcut audit: how much of a LOSO score the two bite features alone explain.

Where a label rule puts negatives at fixed offsets after a lift, a window's time since the last
bite can give its label away without any video feature. The audit trains models that see ONLY
the bite vector (time_since_last_bite in s, num_bites) under the same leave-one-session-out
folds as `sonnet-jax loso` (one fold per test session; fit on every other session; metrics per
test session at threshold 0.5, averaged over sessions):

    always-feed     predicts 1 everywhere (the paper's Always Feed)
    bite-logistic   StandardScaler + LogisticRegression (scikit-learn, L2, C=1); linear in the two features
    bite-boosting   HistGradientBoostingClassifier (scikit-learn defaults, early_stopping off,
                    random_state=seed); reads exact values such as "21.47 s since the lift"

The scaler and both classifiers are fitted on the fold's training sessions only. A model of
Table 2 whose nMCC is no better than bite-boosting's has not shown that it reads more than the
label placement.

Two sources of the bite vector:

- a window cache (`audit_cache`): the cache's `bite` array, i.e. what every trained model saw.
  Sessions the cache lists without speaking status are left out when the cache holds speaking
  columns, as `loso` leaves them out, so the folds are the same.
- a label table alone (`audit_labels`, the reference pipeline's CSV: Name, Session Number,
  Person Number, Start Frame, label). Each positive row marks a food_lifted at 30 fps frame
  Start Frame + 180 (a positive is the 6 s window that ends where the lift starts), rows whose
  Start Frame is negative included (they mark lifts in the first 6 s; they are not windows).
  Every window's bite vector is computed at its last frame, Start Frame + 179: the seconds since
  the last lift at an earlier frame ((last frame - lift frame) / 30; the seconds since the session
  start, last frame / 30, before the first lift) and the number of such lifts. This approximates
  the bites (food_to_mouth, about 1.8 s after a lift on HHCD) by the lifts, and misses lifts the
  table has no row for; on a cache whose bites are its label table's lifts the two sources agree.

JSON (`sonnet-jax audit ... --json OUT`): `{model: summary}` for each model above, where summary
is sonnet_jax.eval.metrics.aggregate's `{"folds", "mean", "std", "per_fold"}` (mean and std over
test sessions of accuracy, precision, recall, f1, nmcc), the layout of a `loso` summary.json.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from sklearn.ensemble import HistGradientBoostingClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from threadpoolctl import threadpool_limits

from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import LABEL_COLUMNS, read_label_table
from sonnet_jax.eval import metrics as M
from sonnet_jax.spec import SOURCE_FPS, WINDOW_SECONDS

AUDIT_MODELS = ("always-feed", "bite-logistic", "bite-boosting")
WINDOW_FRAMES = round(WINDOW_SECONDS * SOURCE_FPS)  # 180: a window at the label table's 30 fps


# --------------------------------------------------------------------------- bite features from labels


def lift_frames(table: pd.DataFrame) -> dict[str, np.ndarray]:
    """Diner id -> sorted 30 fps frames of the lifts the positive rows mark (Start Frame + 180)."""
    pos = table[table["label"] == 1]
    return {d: np.sort(g["Start Frame"].to_numpy(np.int64) + WINDOW_FRAMES) for d, g in pos.groupby("Name", sort=True)}


def bite_from_lifts(lifts: np.ndarray, last_frame: np.ndarray, fps: float = SOURCE_FPS) -> np.ndarray:
    """(time_since_last_bite [s], num_bites) at each `last_frame`, counting lifts at earlier frames.

    `lifts` sorted frame indices; before the first lift the time is the time since frame 0."""
    lifts = np.asarray(lifts, np.int64)
    last_frame = np.asarray(last_frame, np.int64)
    n = np.searchsorted(lifts, last_frame, side="left")  # lifts strictly before the last frame
    prev = np.where(n > 0, lifts[np.maximum(n - 1, 0)] if len(lifts) else 0, 0)
    return np.stack([(last_frame - prev) / fps, n.astype(np.float64)], axis=1)


def label_bite_features(table: pd.DataFrame) -> tuple[pd.DataFrame, np.ndarray]:
    """The windows of a label table (rows with Start Frame >= 0, table order) and their bite
    vectors (float32 (N, 2)) computed from the table's own lifts (module docstring)."""
    lifts = lift_frames(table)
    windows = table[table["Start Frame"] >= 0].reset_index(drop=True)
    bite = np.zeros((len(windows), 2), np.float64)
    last = windows["Start Frame"].to_numpy(np.int64) + WINDOW_FRAMES - 1
    for d, idx in windows.groupby("Name", sort=False).indices.items():
        bite[idx] = bite_from_lifts(lifts.get(d, np.zeros(0, np.int64)), last[idx])
    return windows, bite.astype(np.float32)


def read_audit_labels(path: str | os.PathLike) -> pd.DataFrame:
    """A label table with every row, negative Start Frames included (they mark early lifts).

    Validated by sonnet_jax.data.labels.read_label_table (which names the file and the row of a
    bad value); read_label_table itself drops the negative rows, so they are read back here."""
    read_label_table(path)  # raises DataError naming the file and row
    df = pd.read_csv(path, index_col=0, dtype={"Name": str, "Session Number": str}, keep_default_na=False)
    df = df.loc[:, list(LABEL_COLUMNS)].copy()
    for c in ("Person Number", "Start Frame", "label"):
        df[c] = pd.to_numeric(df[c]).astype("int64")
    return df.reset_index(drop=True)


# --------------------------------------------------------------------------- the audit itself


def _fit_predict(model: str, b_tr: np.ndarray, y_tr: np.ndarray, b_te: np.ndarray, seed: int) -> np.ndarray:
    if model == "always-feed":
        return np.ones(len(b_te), np.int32)
    if model == "bite-logistic":
        clf = make_pipeline(StandardScaler(), LogisticRegression())
    elif model == "bite-boosting":
        clf = HistGradientBoostingClassifier(early_stopping=False, random_state=seed)
    else:
        raise ValueError(f"unknown audit model {model!r}; choose from {list(AUDIT_MODELS)}")
    clf.fit(b_tr, y_tr)
    return (clf.predict_proba(b_te)[:, 1] >= 0.5).astype(np.int32)


def audit_loso(
    bite,
    label,
    session,
    *,
    models: Sequence[str] = AUDIT_MODELS,
    seed: int = 0,
    source: str = "audit",
    return_predictions: bool = False,
):
    """LOSO over the sessions present: {model: metrics.aggregate summary}. bite (N, 2), label (N,)
    0/1, session (N,) 2-digit strings. `source` names the input in error messages. With
    `return_predictions` also {model: int32 (N,) 0/1 test predictions, in input order}."""
    bite = np.asarray(bite, np.float64)
    label = np.asarray(label)
    session = np.asarray(session).astype(str)
    n = len(label)
    if bite.shape != (n, 2) or session.shape != (n,):
        raise ValueError(
            f"{source}: need bite (N, 2), label (N,), session (N,); got {bite.shape}, {label.shape}, {session.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(bite).all(axis=1))
    if len(bad):
        raise DataError(f"{source}: bite features contain NaN or inf (window {int(bad[0])})")
    if not np.isin(label, (0, 1)).all():
        raise DataError(f"{source}: labels must be 0 or 1")
    label = label.astype(np.int32)
    unknown = [m for m in models if m not in AUDIT_MODELS]
    if unknown:
        raise ValueError(f"unknown audit model(s) {unknown}; choose from {list(AUDIT_MODELS)}")
    sessions = sorted(set(session.tolist()))
    if len(sessions) < 2:
        raise DataError(f"{source}: LOSO needs at least 2 sessions, got {sessions}")
    folds = [(s, np.flatnonzero(session != s), np.flatnonzero(session == s)) for s in sessions]
    for s, tr, _ in folds:
        if len(np.unique(label[tr])) < 2:
            raise DataError(f"{source}: the training sessions of fold {s} hold one class only")
    n_max = max(len(te) for _, _, te in folds)
    y = np.zeros((len(folds), n_max), np.int32)
    mask = np.zeros((len(folds), n_max), bool)
    for k, (_, _, te) in enumerate(folds):
        y[k, : len(te)] = label[te]
        mask[k, : len(te)] = True
    out, preds = {}, {}
    for m in models:
        pred = np.zeros_like(y)
        flat = np.zeros(n, np.int32)
        for k, (_, tr, te) in enumerate(folds):
            with threadpool_limits(limits=1):  # thousands of rows, 2 columns: threads only add overhead
                pred[k, : len(te)] = flat[te] = _fit_predict(m, bite[tr], label[tr], bite[te], seed)
        out[m] = M.aggregate(M.split_folds([s for s, _, _ in folds], M.binary_metrics(y, pred, mask)))
        preds[m] = flat
    return (out, preds) if return_predictions else out


def _exclusions(exclude_sessions) -> set[str]:
    if isinstance(exclude_sessions, str):
        exclude_sessions = (exclude_sessions,)
    for s in exclude_sessions:
        if not (isinstance(s, str) and len(s) == 2 and s.isdigit()):
            raise DataError(f"excluded session ids must be 2-digit strings like '09', got {s!r}")
    return set(exclude_sessions)


def audit_cache(
    cache: str | os.PathLike,
    *,
    exclude_sessions: Sequence[str] = (),
    seed: int = 0,
    models: Sequence[str] = AUDIT_MODELS,
) -> dict[str, dict]:
    """The audit on a window cache's bite array (module docstring for the sessions left out)."""
    w, _ = load_windows(cache)
    excl = _exclusions(exclude_sessions)
    if "speaking" in w.manifest["feature_spec"]["groups"]:
        excl |= set(w.manifest.get("sessions_without_speaking", []))
    keep = ~np.isin(w.session, sorted(excl))
    if not keep.any():
        raise DataError(f"{cache}: no windows left after excluding sessions {sorted(excl)}")
    return audit_loso(w.bite[keep], w.label[keep], w.session[keep], models=models, seed=seed, source=str(cache))


def audit_labels(
    labels: str | os.PathLike | pd.DataFrame,
    *,
    exclude_sessions: Sequence[str] = (),
    seed: int = 0,
    models: Sequence[str] = AUDIT_MODELS,
) -> dict[str, dict]:
    """The audit on a label table alone (a path, or a table with every row as read_audit_labels
    returns it); bite vectors from the table's lifts (module docstring)."""
    source = "label table" if isinstance(labels, pd.DataFrame) else str(labels)
    table = labels if isinstance(labels, pd.DataFrame) else read_audit_labels(labels)
    excl = _exclusions(exclude_sessions)
    windows, bite = label_bite_features(table)  # lifts of excluded sessions do not matter: per diner
    keep = ~windows["Session Number"].isin(sorted(excl)).to_numpy()
    if not keep.any():
        raise DataError(f"{source}: no windows left after excluding sessions {sorted(excl)}")
    return audit_loso(
        bite[keep],
        windows["label"].to_numpy()[keep],
        windows["Session Number"].to_numpy()[keep],
        models=models,
        seed=seed,
        source=source,
    )


def write_audit(result: dict[str, dict], path: str | os.PathLike) -> None:
    """Write the audit JSON atomically (a temporary sibling, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2))
    os.replace(tmp, path)


def read_audit(path: str | os.PathLike) -> dict[str, dict]:
    """Read an audit JSON (or any {model: summary} JSON); a clear error when it is not one."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{path}: no such audit JSON") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{path}: not JSON ({e})") from None
    if not isinstance(d, dict) or not d:
        raise DataError(f"{path}: expected {{model: summary}}")
    for m, s in d.items():
        if not (
            isinstance(s, dict)
            and isinstance(s.get("mean"), dict)
            and all(k in s["mean"] for k in M.METRIC_NAMES)
            and "std" in s
            and "folds" in s
        ):
            raise DataError(
                f"{path}: entry {m!r} is not a LOSO summary (needs folds, mean and std of {list(M.METRIC_NAMES)})"
            )
    return d
