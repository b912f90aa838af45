"""RT-GENE CSVs (one per diner video: name, gaze, headpose) -> the gaze and head-pose columns (docs/formats.md)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.formats.common import check_diner, read_csv


def _parse_pairs(texts: pd.Series, path: Path, column: str, rows: pd.Series, stats: dict) -> np.ndarray:
    """'[0.1, -0.2]' -> (n, 2) float; 'nan' entries are missing, 'inf' entries too (counted in
    stats["inf"]); anything else unparseable is an error naming the row."""
    s = texts.str.strip()
    ok = s.str.startswith("[") & s.str.endswith("]")
    inner = s.str[1:-1]
    parts = inner.str.split(",")
    ok &= parts.map(len) == 2
    if not ok.all():
        k = int(np.flatnonzero(~ok.to_numpy())[0])
        raise DataError(
            f"{path}: column {column!r} row {rows.iloc[k]!r}: cannot parse {texts.iloc[k]!r} "
            "as a 2-list like '[0.1, -0.2]'"
        )
    out = np.empty((len(s), 2), dtype=np.float64)
    for j in range(2):
        tok = parts.str[j].str.strip()
        v = pd.to_numeric(tok, errors="coerce").to_numpy(np.float64, copy=True)
        bad = np.isnan(v) & (tok.str.lower() != "nan").to_numpy()
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{path}: column {column!r} row {rows.iloc[k]!r}: cannot parse {texts.iloc[k]!r} as a 2-list of numbers"
            )
        inf = np.isinf(v)
        if inf.any():
            stats["inf"] = stats.get("inf", 0) + int(inf.sum())
            stats.setdefault("inf_row", rows.iloc[int(np.flatnonzero(inf)[0])])
            v[inf] = np.nan
        out[:, j] = v
    return out


def load_rtgene_csv(
    path: str | os.PathLike, n_frames: int | None = None, *, diner: str | None = None, stats: dict | None = None
) -> np.ndarray:
    """RT-GENE CSV of one video -> float32 (n_frames, 4): gaze (2), headpose (2), in the file's order.

    Rows are matched to frames by ``name``: a plain integer frame number (the reference pipeline
    reads it with ``int(name)``), or ``"{video_id}_{frame:05d}"`` (then all rows must name one video
    id, a diner id like '07_2', ``diner`` if given); one form per file. Frames count from 0, the
    same index as the OpenPose file order. Frames without a row are NaN (no interpolation here);
    'nan' entries are NaN; 'inf' entries are NaN too, counted in ``stats["inf"]`` and reported
    in a warning. ``n_frames`` None -> last named frame + 1; a row past ``n_frames`` is an error.
    """
    path = Path(path)
    stats = {} if stats is None else stats
    df = read_csv(path, "RT-GENE")
    missing = [c for c in ("name", "gaze", "headpose") if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; expected 'name', 'gaze', 'headpose'")
    names = df["name"].str.strip()
    plain = names.str.fullmatch(r"\d+").fillna(False)
    if len(df) and plain.all():
        frame_txt = names
    else:
        if plain.any():
            k = int(np.flatnonzero(plain.to_numpy())[0])
            raise DataError(
                f"{path}: 'name' mixes plain frame numbers ({names.iloc[k]!r}) with '{{video_id}}_{{frame:05d}}' names"
            )
        split = names.str.rsplit("_", n=1)
        good = split.map(len) == 2
        frame_txt = split.str[-1]
        good &= frame_txt.str.fullmatch(r"\d{5,}").fillna(False)
        if not good.all():
            k = int(np.flatnonzero(~good.to_numpy())[0])
            raise DataError(
                f"{path}: 'name' {names.iloc[k]!r} (line {k + 2}) is neither a frame number nor "
                "'{video_id}_{frame:05d}'"
            )
        vids = split.str[0].unique()
        if len(vids) != 1 and len(df):
            raise DataError(f"{path}: rows name more than one video: {sorted(vids)[:5]}")
        if len(df):
            check_diner(vids[0], f"{path}: video id in 'name'")
            if diner is not None and vids[0] != diner:
                raise DataError(f"{path}: rows name video {vids[0]!r}, expected diner {diner!r}")
    if (frame_txt.str.len() > 12).any():
        k = int(np.flatnonzero((frame_txt.str.len() > 12).to_numpy())[0])
        raise DataError(f"{path}: 'name' {names.iloc[k]!r} (line {k + 2}): frame number out of range")
    frames = frame_txt.astype(np.int64).to_numpy()
    dup = pd.Series(frames).duplicated()
    if dup.any():
        raise DataError(f"{path}: frame {int(frames[dup.to_numpy()][0])} appears more than once")
    local: dict = {}
    gaze = _parse_pairs(df["gaze"], path, "gaze", names, local)
    head = _parse_pairs(df["headpose"], path, "headpose", names, local)
    if local.get("inf"):
        stats["inf"] = stats.get("inf", 0) + local["inf"]
        warnings.warn(
            f"{path}: {local['inf']} infinite gaze/head-pose value(s) read as missing "
            f"(first in row {local['inf_row']!r})",
            stacklevel=2,
        )
    n = int(frames.max()) + 1 if (n_frames is None and len(frames)) else int(n_frames or 0)
    if len(frames) and frames.max() >= n:
        raise DataError(f"{path}: row for frame {int(frames.max())} but the video has {n} frames")
    out = np.full((n, 4), np.nan, dtype=np.float32)
    out[frames, :2] = gaze
    out[frames, 2:] = head
    return out
