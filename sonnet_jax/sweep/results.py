"""Grid points on disk and the results table (results.csv)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.io.atomic import write_csv
from sonnet_jax.sweep.config import FOLD_COLUMNS, Point, canonical_json


def point_dir(out: Path, p: Point) -> Path:
    return Path(out) / "points" / p.name


def is_done(out: Path, p: Point) -> bool:
    """A point is done when its run dir holds point.json of these params and a finished run
    (summary.json is written last)."""
    d = point_dir(out, p)
    if not all((d / f).exists() for f in ("point.json", "config.json", "per_fold.csv", "summary.json")):
        return False
    try:
        info = json.loads((d / "point.json").read_text())
    except json.JSONDecodeError:
        return False
    return canonical_json(info.get("params")) == canonical_json(p.params)


def _read_csv(path) -> pd.DataFrame:
    return pd.read_csv(path, dtype={"session": str, "drop": str, "point": str}, keep_default_na=True)


def point_rows(out: Path, p: Point, axes: list[str]) -> pd.DataFrame:
    pf = _read_csv(point_dir(out, p) / "per_fold.csv")
    for c in FOLD_COLUMNS:
        if c not in pf.columns:
            pf[c] = np.nan
    head = {"point": p.name}
    vals = {"model": p.model, **p.axis_values()}
    for a in axes:
        v = vals.get(a)
        head[a] = "+".join(v or []) if a == "drop" else (np.nan if v is None else v)
    front = pd.DataFrame([head] * len(pf))
    return pd.concat([front, pf[list(FOLD_COLUMNS) + [c for c in pf.columns if c not in FOLD_COLUMNS]]], axis=1)


def collect_results(out: Path, points: list[Point], axes: list[str]) -> pd.DataFrame:
    frames = [point_rows(out, p, axes) for p in points if is_done(out, p)]
    if not frames:
        return pd.DataFrame(columns=["point", *axes, *FOLD_COLUMNS])
    return pd.concat(frames, ignore_index=True)


def write_results(out: Path, points: list[Point], axes: list[str]) -> pd.DataFrame:
    """Rebuild OUT/results.csv from the run directories (temp file + os.replace: never half written)."""
    df = collect_results(out, points, axes)
    write_csv(Path(out) / "results.csv", df)
    return df


def read_results(path: str | os.PathLike) -> pd.DataFrame:
    """results.csv with session ids as strings ("07") and drop as "" when nothing is dropped."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no results table (run `sonnet-jax sweep` first)")
    df = _read_csv(path)
    if "drop" in df.columns:
        df["drop"] = df["drop"].fillna("")
    return df


def is_sweep_dir(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / "sweep.json").is_file() and (p / "points").is_dir()
