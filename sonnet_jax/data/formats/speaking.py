"""Speaking status (docs/formats.md): the reference's per-session seat files ({session}.npy) and
per-diner 0/1 files ({diner}.csv or .npy) -> the speaking column."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.formats.common import find_by_diner, read_csv


def _load_1d_npy(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise DataError(f"{path}: no such {what} file")
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataError(f"{path}: not a readable .npy array ({e})") from None
    if not isinstance(a, np.ndarray):
        raise DataError(f"{path}: holds an .npz archive, expected one .npy array")
    if a.ndim == 2 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 1:
        raise DataError(f"{path}: {what} array must be 1-D (n_frames,), got shape {a.shape}")
    return a


def load_speaking(path: str | os.PathLike, n_frames: int | None = None) -> np.ndarray:
    """One diner's per-frame speaking status -> float32 (n_frames,), values 0/1, NaN = unknown.

    ``.csv``: columns ``frame`` (0-based, 30 fps, unique) and ``speaking`` (0/1, empty = unknown);
    frames without a row are NaN. ``.npy``: 1-D (or (n, 1)) array of 0/1 (bool or numbers, NaN allowed),
    element i = frame i. ``n_frames``: pad the end with NaN to that length; data past it is an error.
    (The reference's per-session seat files are read by `load_speaking_status`.)
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        a = _load_1d_npy(path, "speaking")
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
            raise DataError(f"{path}: speaking array has dtype {a.dtype}, expected 0/1 numbers")
        v = a.astype(np.float64)
    elif suffix == ".csv":
        df = read_csv(path, "speaking")
        missing = [c for c in ("frame", "speaking") if c not in df.columns]
        if missing:
            raise DataError(f"{path}: missing column(s) {missing}; expected 'frame', 'speaking'")
        ftxt = df["frame"].str.strip()
        okf = ftxt.str.fullmatch(r"\d{1,12}")
        if not okf.all():
            k = int(np.flatnonzero(~okf.to_numpy())[0])
            raise DataError(f"{path}: 'frame' must be a non-negative integer, got {ftxt.iloc[k]!r} (line {k + 2})")
        frames = ftxt.astype(np.int64).to_numpy()
        dup = pd.Series(frames).duplicated().to_numpy()
        if dup.any():
            raise DataError(f"{path}: frame {int(frames[dup][0])} appears more than once")
        stxt = df["speaking"].str.strip()
        vals = pd.to_numeric(stxt, errors="coerce").to_numpy(np.float64)
        bad = np.isnan(vals) & (stxt != "").to_numpy() & (stxt.str.lower() != "nan").to_numpy()
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataError(f"{path}: 'speaking' must be 0 or 1, got {stxt.iloc[k]!r} (frame {frames[k]})")
        v = np.full(int(frames.max()) + 1 if len(frames) else 0, np.nan)
        v[frames] = vals
    else:
        raise DataError(f"{path}: speaking status must be a .csv (frame,speaking) or a 1-D .npy")
    bad = ~np.isnan(v) & (v != 0) & (v != 1)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: speaking status must be 0 or 1, got {float(v[k])!r} at frame {k}")
    if n_frames is not None:
        if len(v) > n_frames:
            raise DataError(f"{path}: {len(v)} frames of speaking status but the video has {n_frames}")
        v = np.concatenate([v, np.full(n_frames - len(v), np.nan)])
    return v.astype(np.float32)


def load_speaking_status(path: str | os.PathLike) -> np.ndarray:
    """The reference's per-session speaking status (``{session}.npy``) -> float32 (n_frames,).

    Element i is the seat (1, 2, 3) of the diner speaking at 30 fps frame i, 0 for nobody (NaN,
    if present, is unknown). Integers or whole floats; any other value (2.5, 4, -1, Inf, a bool
    array) is an error naming the file and the frame. A diner's feature: `speaking_of(status, seat)`.
    """
    path = Path(path)
    a = _load_1d_npy(path, "speaking status")
    if a.dtype == np.bool_ or not np.issubdtype(a.dtype, np.number):
        raise DataError(f"{path}: speaking status has dtype {a.dtype}; expected the seat number (0-3) per frame")
    v = a.astype(np.float64)
    bad = ~np.isnan(v) & ~np.isin(v, (0, 1, 2, 3))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: speaking status must be a seat 1-3 or 0 (nobody), got {float(v[k])!r} at frame {k}")
    return v.astype(np.float32)


def speaking_of(status: np.ndarray, position: int) -> np.ndarray:
    """A diner's 0/1 speaking feature from a session's seat status: ``status == position`` (NaN stays NaN)."""
    out = (status == position).astype(np.float32)
    out[np.isnan(status)] = np.nan
    return out


def find_speaking(root: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """speaking_root -> ({diner: per-diner .csv/.npy}, {session: the reference's per-session {session}.npy})."""
    per_diner = find_by_diner(root, (".csv", ".npy"), "speaking")
    per_session: dict[str, Path] = {}
    for p in sorted(root.iterdir()):
        if p.name.startswith(".") or not p.is_file() or p.suffix.lower() != ".npy" or not p.stem.isdigit():
            continue
        if len(p.stem) != 2:
            raise DataError(
                f"{p}: name: a per-session speaking file is named by the 2-digit session id, "
                f"like '09.npy', got {p.name!r}"
            )
        per_session[p.stem] = p
    both = sorted({d[:2] for d in per_diner} & set(per_session))
    if both:
        raise DataError(
            f"{root}: session {both[0]} has both a per-session speaking file ({both[0]}.npy) "
            "and per-diner ones; keep one kind"
        )
    return per_diner, per_session
