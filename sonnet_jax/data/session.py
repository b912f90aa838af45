"""In-memory sessions and the on-disk "sessions directory" every source is turned into.

A sessions directory (written by `sonnet-jax synth` or `sonnet-jax import`):

    DIR/meta.json          {"format": "sonnet-jax-sessions/1", "fps": 30.0, "source": ..., "params": {...},
                            "sessions": ["01", ...]}
    DIR/sessions/SS.npz    features: float32 (3, n_frames, 173) at `fps`, rows = positions 1, 2, 3,
                           NaN where a detector found nothing; has_speaking: bool
    DIR/events.csv         one row per annotation: session, diner, tier, start_ms, end_ms, value
    DIR/labels.csv         the reference pipeline's label table (see sonnet_jax.data.formats)

All ids are strings ("09", "09_2"), never numbers.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.spec import FRAME_WIDTH

FORMAT = "sonnet-jax-sessions/1"
EVENT_COLUMNS = ("session", "diner", "tier", "start_ms", "end_ms", "value")


class DataError(ValueError):
    """Bad or damaged input; the message names the file and the problem."""


@dataclass
class Session:
    session: str                  # "07"
    fps: float                    # frame rate of `features`
    features: np.ndarray          # float32 (3, n_frames, FRAME_WIDTH), NaN = missing
    has_speaking: bool = True

    def __post_init__(self):
        if not (isinstance(self.session, str) and len(self.session) == 2 and self.session.isdigit()):
            raise DataError(f"session id must be a 2-digit string like '07', got {self.session!r}")
        f = np.asarray(self.features)
        if f.ndim != 3 or f.shape[0] != 3 or f.shape[2] != FRAME_WIDTH:
            raise DataError(f"session {self.session}: features must be (3, n_frames, {FRAME_WIDTH}), got {f.shape}")
        self.features = f.astype(np.float32, copy=False)

    @property
    def n_frames(self) -> int:
        return int(self.features.shape[1])


def empty_events() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype="int64" if c.endswith("_ms") else "object") for c in EVENT_COLUMNS})


def check_events(events: pd.DataFrame, source: str = "events") -> pd.DataFrame:
    missing = [c for c in EVENT_COLUMNS if c not in events.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {missing}; expected {list(EVENT_COLUMNS)}")
    ev = events.loc[:, list(EVENT_COLUMNS)].copy()
    for c in ("session", "diner", "tier", "value"):
        ev[c] = ev[c].astype("object")
    bad = ev[~ev["session"].map(lambda s: isinstance(s, str) and len(s) == 2 and s.isdigit())]
    if len(bad):
        raise DataError(f"{source}: session ids must be 2-digit strings (read with dtype=str), got {bad['session'].iloc[0]!r}")
    ev["value"] = ev["value"].fillna("").astype(str)
    for c in ("start_ms", "end_ms"):  # whole, non-negative ms that float64 holds exactly; row k is CSV line k + 2
        v = pd.to_numeric(ev[c], errors="coerce").to_numpy(np.float64)
        bad = ~(np.isfinite(v) & (v >= 0) & (v == np.floor(v)) & (v < 2.0 ** 53))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataError(f"{source}: row {k + 1} (line {k + 2} of a CSV), column {c!r}: {ev[c].iloc[k]!r} is not "
                            "a whole, non-negative number of milliseconds")
        ev[c] = v.astype("int64")
    return ev.sort_values(["session", "diner", "tier", "start_ms"], kind="stable").reset_index(drop=True)


def write_sessions_dir(out: str | os.PathLike, sessions: list[Session], events: pd.DataFrame,
                       labels: pd.DataFrame | None, *, source: str, params: dict) -> Path:
    """Write atomically-ish: every file goes to a temp name first; meta.json is written last."""
    out = Path(out)
    (out / "sessions").mkdir(parents=True, exist_ok=True)
    meta_path = out / "meta.json"
    if meta_path.exists():
        meta_path.unlink()  # an interrupted rewrite must not look whole
    for s in sessions:
        tmp = out / "sessions" / f".{s.session}.tmp.npz"
        _savez_deterministic(tmp, features=s.features, has_speaking=np.bool_(s.has_speaking), fps=np.float64(s.fps))
        os.replace(tmp, out / "sessions" / f"{s.session}.npz")
    _write_csv_atomic(check_events(events), out / "events.csv")
    if labels is not None:
        from sonnet_jax.data.labels import write_label_table
        write_label_table(labels, out / "labels.csv")
    fps = {s.fps for s in sessions}
    if len(fps) > 1:
        raise DataError(f"sessions have different frame rates {sorted(fps)}")
    meta = {"format": FORMAT, "fps": float(fps.pop()) if fps else None, "source": source, "params": params,
            "sessions": [s.session for s in sessions]}
    tmp = out / ".meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True))
    os.replace(tmp, meta_path)
    return out


def _savez_deterministic(path: Path, **arrays) -> None:
    """Like np.savez, but with fixed zip timestamps: the same arrays give the same bytes."""
    import zipfile
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)


def _write_csv_atomic(df: pd.DataFrame, path: Path, index: bool = False) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    df.to_csv(tmp, index=index, lineterminator="\n")
    os.replace(tmp, path)


def read_meta(root: str | os.PathLike) -> dict:
    root = Path(root)
    p = root / "meta.json"
    if not p.exists():
        raise DataError(f"{root}: not a sessions directory (no meta.json; an interrupted write leaves none). "
                        "Create one with `sonnet-jax synth --out DIR` or `sonnet-jax import ... --out DIR`.")
    meta = json.loads(p.read_text())
    if meta.get("format") != FORMAT:
        raise DataError(f"{p}: format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_session(root: str | os.PathLike, session: str, mmap: bool = False) -> Session:
    p = Path(root) / "sessions" / f"{session}.npz"
    if not p.exists():
        raise DataError(f"{p}: no such session file (unknown session id {session!r}?)")
    with np.load(p) as z:
        return Session(session=session, fps=float(z["fps"]), features=z["features"],
                       has_speaking=bool(z["has_speaking"]))


def load_events(root: str | os.PathLike) -> pd.DataFrame:
    p = Path(root) / "events.csv"
    if not p.exists():
        raise DataError(f"{p}: missing events table")
    ev = pd.read_csv(p, dtype={"session": str, "diner": str, "tier": str, "value": str}, keep_default_na=False)
    return check_events(ev, str(p))
