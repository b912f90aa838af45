"""In-memory sessions and the on-disk "sessions directory" every source is turned into.

A sessions directory (written by `sonnet-jax synth` or `sonnet-jax import`):

    DIR/meta.json          {"format": "sonnet-jax-sessions/1", "fps": 30.0, "source": ..., "params": {...},
                            "sessions": ["01", ...]}; an import adds "inf_read_as_missing":
                           {session: number of infinite input values its readers turned into missing}
    DIR/sessions/SS.npz    features: float32 (3, n_frames, 173) at `fps`, rows = positions 1, 2, 3,
                           NaN where a detector found nothing; has_speaking: bool; fps: float64
                           (stored uncompressed with fixed zip timestamps: same arrays, same bytes)
    DIR/events.csv         one row per annotation: session, diner, tier, start_ms, end_ms, value
    DIR/labels.csv         the reference pipeline's label table (see sonnet_jax.data.labels)

The directory is written whole into a temporary sibling and swapped in (write_sessions_dir), so a
folder with meta.json is always complete. Every reader names the file and the field it refuses.
All ids are strings ("09", "09_2"), never numbers.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError, check_text_bytes
from sonnet_jax.data.events import EVENT_COLUMNS, check_events
from sonnet_jax.data.labels import write_label_table
from sonnet_jax.io.outdir import LockedOutput, OutputError, check_output, replace_dir, temp_sibling
from sonnet_jax.spec import FRAME_WIDTH

FORMAT = "sonnet-jax-sessions/1"


@dataclass
class Session:
    session: str  # "07"
    fps: float  # frame rate of `features`
    features: np.ndarray  # float32 (3, n_frames, FRAME_WIDTH), NaN = missing
    has_speaking: bool = True

    def __post_init__(self):
        if not (isinstance(self.session, str) and len(self.session) == 2 and self.session.isdigit()):
            raise DataError(f"session id must be a 2-digit string like '07', got {self.session!r}")
        f = np.asarray(self.features)
        if f.ndim != 3 or f.shape[0] != 3 or f.shape[2] != FRAME_WIDTH:
            raise DataError(f"session {self.session}: features must be (3, n_frames, {FRAME_WIDTH}), got {f.shape}")
        if f.shape[1] == 0:
            raise DataError(
                f"session {self.session}: features hold no frames (shape {f.shape}); a session needs at "
                "least one frame of each diner"
            )
        self.features = f.astype(np.float32, copy=False)

    @property
    def n_frames(self) -> int:
        return int(self.features.shape[1])


def follow_link(path: Path) -> Path:
    """An output path that is a symbolic link to an existing folder -> the folder it points to (the
    product is written there and the link stays valid); anything else unchanged."""
    path = Path(path)
    return path.resolve() if path.is_symlink() and path.is_dir() else path


def write_sessions_dir(
    out: str | os.PathLike,
    sessions: list[Session],
    events: pd.DataFrame,
    labels: pd.DataFrame | None,
    *,
    source: str,
    params: dict,
    overwrite: bool = True,
    protect: tuple = (),
    extra_meta: dict | None = None,
) -> Path:
    """Write a sessions directory under the output policy of sonnet_jax.io.outdir.

    `out` must be new, an empty folder or a sessions directory (replaced only with ``overwrite``);
    it may not be, hold or lie inside a path of `protect` (the inputs). A symbolic link to a folder
    is followed. Under the folder's lock every file goes into a temporary sibling ``.tmp-NAME-PID``
    (meta.json last), which is then swapped in with two renames: an interrupted write leaves the
    old directory (or nothing) in place, never a half-written one. `extra_meta`: more top-level
    meta.json keys (e.g. inf_read_as_missing).
    """
    out = follow_link(Path(out))
    fps = {float(s.fps) for s in sessions}
    if len(fps) > 1:
        raise DataError(f"sessions have different frame rates {sorted(fps)}")
    ids = [s.session for s in sessions]
    if len(set(ids)) != len(ids):
        raise DataError(f"session ids appear more than once: {sorted(i for i in set(ids) if ids.count(i) > 1)}")
    events = check_events(events)

    def _check():
        if check_output(out, "sessions", protect=protect, what="the sessions directory") == "same" and not overwrite:
            raise OutputError(
                f"{out}: holds a sessions directory already; pass --overwrite to replace it, or choose another --out"
            )

    _check()
    with LockedOutput(out, "sessions"):
        _check()
        tmp = temp_sibling(out)
        try:
            (tmp / "sessions").mkdir()
            for s in sessions:
                _savez_deterministic(
                    tmp / "sessions" / f"{s.session}.npz",
                    features=s.features,
                    has_speaking=np.bool_(s.has_speaking),
                    fps=np.float64(s.fps),
                )
            _write_csv_atomic(events, tmp / "events.csv")
            if labels is not None:
                write_label_table(labels, tmp / "labels.csv")
            meta = {
                "format": FORMAT,
                "fps": fps.pop() if fps else None,
                "source": source,
                "params": params,
                "sessions": ids,
                **(extra_meta or {}),
            }
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True), encoding="utf-8")
            replace_dir(tmp, out, "sessions")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out


def _savez_deterministic(path: Path, **arrays) -> None:
    """Like np.savez, but with fixed zip timestamps: the same arrays give the same bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)


def _write_csv_atomic(df: pd.DataFrame, path: Path, index: bool = False) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    df.to_csv(tmp, index=index, lineterminator="\n")
    os.replace(tmp, path)


def _read_json(p: Path):
    try:
        return json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise DataError(f"{p}: not UTF-8 text ({e})") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{p}: not valid JSON ({e})") from None
    except RecursionError:
        raise DataError(f"{p}: JSON nested too deeply") from None
    except OSError as e:
        raise DataError(f"{p}: cannot be read ({e})") from None


def read_meta(root: str | os.PathLike) -> dict:
    """meta.json of a sessions directory, checked: format, fps (finite, > 0), source, params and the
    list of unique 2-digit session ids; a message names the file and the field otherwise."""
    root = Path(root)
    p = root / "meta.json"
    if not p.is_file():
        raise DataError(
            f"{root}: not a sessions directory (no meta.json; an interrupted write leaves none). "
            "Create one with `sonnet-jax synth --out DIR` or `sonnet-jax import ... --out DIR`."
        )
    meta = _read_json(p)
    if not isinstance(meta, dict):
        raise DataError(f"{p}: not a JSON object")
    if meta.get("format") != FORMAT:
        raise DataError(f"{p}: field 'format' is {meta.get('format')!r}, expected {FORMAT!r}")
    missing = [k for k in ("fps", "source", "params", "sessions") if k not in meta]
    if missing:
        raise DataError(f"{p}: missing field(s) {missing}")
    fps = meta["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        raise DataError(f"{p}: field 'fps' must be a finite number > 0, got {fps!r}")
    sess = meta["sessions"]
    if not isinstance(sess, list) or not all(isinstance(s, str) and len(s) == 2 and s.isdigit() for s in sess):
        raise DataError(f"{p}: field 'sessions' must be a list of 2-digit strings like \"09\", got {sess!r}")
    if len(set(sess)) != len(sess):
        raise DataError(f"{p}: field 'sessions' lists a session more than once: {sess}")
    if not isinstance(meta["source"], str):
        raise DataError(f"{p}: field 'source' must be a string, got {meta['source']!r}")
    if not isinstance(meta["params"], dict):
        raise DataError(f"{p}: field 'params' must be an object")
    return meta


_NPZ_KEYS = ("features", "has_speaking", "fps")


def load_session(root: str | os.PathLike, session: str, mmap: bool = False) -> Session:
    """sessions/SS.npz -> Session. A damaged file (truncated, empty, not a zip, a missing or
    wrong-shaped array) is a DataError naming the file and the array."""
    p = Path(root) / "sessions" / f"{session}.npz"
    if not p.is_file():
        raise DataError(f"{p}: no such session file (unknown session id {session!r}?)")
    try:
        with np.load(p, allow_pickle=False) as z:
            missing = [k for k in _NPZ_KEYS if k not in z.files]
            if missing:
                raise DataError(f"{p}: missing array(s) {missing}; a session file holds {list(_NPZ_KEYS)}")
            arrays = {k: z[k] for k in _NPZ_KEYS}
    except DataError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError, zlib.error) as e:
        raise DataError(f"{p}: not a readable session file (truncated or damaged .npz: {e})") from None
    for k in ("has_speaking", "fps"):
        if arrays[k].shape != ():
            raise DataError(f"{p}: array {k!r} must be a scalar, got shape {arrays[k].shape}")
    fps = float(arrays["fps"])
    if not math.isfinite(fps) or fps <= 0:
        raise DataError(f"{p}: array 'fps' must be a finite number > 0, got {fps}")
    if not np.issubdtype(arrays["features"].dtype, np.floating):
        raise DataError(f"{p}: array 'features' has dtype {arrays['features'].dtype}, expected float32")
    try:
        return Session(session=session, fps=fps, features=arrays["features"], has_speaking=bool(arrays["has_speaking"]))
    except DataError as e:
        raise DataError(f"{p}: array 'features': {e}") from None


def load_events(root: str | os.PathLike) -> pd.DataFrame:
    """events.csv of a sessions directory -> the checked events table."""
    p = Path(root) / "events.csv"
    if not p.is_file():
        raise DataError(f"{p}: missing events table")
    check_text_bytes(p, "events CSV")
    try:
        ev = pd.read_csv(
            p, dtype={"session": str, "diner": str, "tier": str, "value": str}, keep_default_na=False, encoding="utf-8"
        )
    except UnicodeDecodeError as e:
        raise DataError(f"{p}: not UTF-8 text ({e})") from None
    except pd.errors.EmptyDataError:
        raise DataError(f"{p}: empty file (expected the header {list(EVENT_COLUMNS)})") from None
    except (pd.errors.ParserError, ValueError) as e:
        raise DataError(f"{p}: not a readable CSV ({e})") from None
    try:
        return check_events(ev, str(p))
    except DataError:
        raise
    except (ValueError, TypeError, OverflowError) as e:
        raise DataError(f"{p}: {e}") from None
