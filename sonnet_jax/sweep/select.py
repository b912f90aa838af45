"""Nested model selection over grid points (hyperparameters chosen per fold on validation only)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from sonnet_jax.eval import metrics as M
from sonnet_jax.sweep.config import CRITERIA


def point_axes(df: pd.DataFrame) -> list[str]:
    """The axis columns of a results table: those between "point" and "session"."""
    cols = list(df.columns)
    if "session" not in cols:
        raise ValueError("results table has no 'session' column")
    return [c for c in cols[: cols.index("session")] if c != "point"]


def variant_columns(df: pd.DataFrame, over: list[str]) -> list[str]:
    """Columns naming a variant (a table row): the point axes that are not selected over."""
    return [c for c in point_axes(df) if c not in over]


def _key(row, cols) -> tuple:
    return tuple("" if (isinstance(row[c], float) and math.isnan(row[c])) else row[c] for c in cols)


def nested_select(df: pd.DataFrame, criterion: str = "val_loss", over: list[str] = ("gamma", "lr")) -> dict:
    """Nested selection: for every variant (model, drop, ...) and outer fold (test session), choose the
    grid point with the best validation score of THAT fold (val_loss lowest, or val_f1 highest; the
    validation windows come from the fold's training sessions only, unless the points ran with
    train.validation="test-session": the report marks such rows as test-set selection); the reported
    score of the fold is the chosen point's test score. Ties and all-missing validation scores
    (baselines have none) go to the first point in grid order, flagged with selected_by="grid-order".

    Returns {variant_key: {"variant": {col: value}, "summary": metrics.aggregate(...),
    "chosen": DataFrame (one row per fold: the chosen point's row plus selected_by),
    "points": the variant's point names}}.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")
    over = [c for c in over if c in df.columns]
    vcols = variant_columns(df, over)
    df = df.reset_index(drop=True)
    out = {}
    groups = {}
    for i, row in df.iterrows():
        groups.setdefault(_key(row, vcols), []).append(i)
    for vk, idx in groups.items():
        sub = df.loc[idx]
        chosen = []
        for s in dict.fromkeys(sub["session"]):
            cand = sub[sub["session"] == s]
            score = pd.to_numeric(cand[criterion], errors="coerce").to_numpy(dtype=float)
            if np.all(np.isnan(score)):
                pick, how = cand.index[0], "grid-order"
            else:
                pos = np.nanargmin(score) if CRITERIA[criterion] == "min" else np.nanargmax(score)
                pick, how = cand.index[int(pos)], criterion
            r = df.loc[pick].copy()
            r["selected_by"] = how
            chosen.append(r)
        ch = pd.DataFrame(chosen).reset_index(drop=True)
        summary = M.aggregate(ch[["session", *M.METRIC_NAMES]].to_dict("records"))
        points = list(dict.fromkeys(sub["point"])) if "point" in sub.columns else []
        out[vk] = {"variant": dict(zip(vcols, vk)), "summary": summary, "chosen": ch, "points": points}
    return out


def best_on_test(df: pd.DataFrame, metric: str = "nmcc", over: list[str] = ("gamma", "lr")) -> dict:
    """OPTIMISTIC view: per variant, the point with the best mean TEST `metric` over folds (chosen by
    looking at the test sessions, so it overestimates). {variant_key: {"variant", "point", "summary"}}."""
    over = [c for c in over if c in df.columns]
    vcols = variant_columns(df, over)
    res = {}
    means = df.groupby("point", sort=False)[metric].mean()
    first = df.drop_duplicates("point").set_index("point")
    by_variant = {}
    for pt in means.index:
        by_variant.setdefault(_key(first.loc[pt], vcols), []).append(pt)
    for vk, pts in by_variant.items():
        best = max(pts, key=lambda q: (means[q], -pts.index(q)))
        rows = df[df["point"] == best]
        res[vk] = {
            "variant": dict(zip(vcols, vk)),
            "point": best,
            "n_points": len(pts),
            "params": {c: first.loc[best, c] for c in over},
            "summary": M.aggregate(rows[["session", *M.METRIC_NAMES]].to_dict("records")),
        }
    return res
