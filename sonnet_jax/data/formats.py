"""Loaders for the real HHCD files (the reference pipeline's formats) and `import_real`.

Every loader checks its input and raises `DataError` (a ValueError) whose message
names the file and the problem; nothing damaged passes through silently. The
exact layouts, ordering choices and repairs are documented in docs/formats.md.

Per-frame layout of one diner (spec.FEATURE_GROUPS, 173 values):
  body (28)  = x of the 14 kept BODY_25 points (spec.BODY25_KEEP order), then their y
  face (140) = x of the 70 face points, then their y
  gaze (2), headpose (2) from RT-GENE, speaking (1).
"All x then all y" is the reference pipeline's order (it concatenates the x block
and the y block). A keypoint with confidence 0 (OpenPose writes 0, 0, 0) is NaN.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.labels import derive_labels, read_label_table
from sonnet_jax.data.session import EVENT_COLUMNS, DataError, Session, check_events, write_sessions_dir
from sonnet_jax.spec import (
    BITE_FEATURES,
    BODY25_KEEP,
    FEATURE_GROUPS,
    FRAME_WIDTH,
    NO_SPEAKING_SESSIONS,
    POSITIONS,
    SOURCE_FPS,
    WINDOW_SECONDS,
    diner_id,
    group_slices,
    parse_diner_id,
)

__all__ = [
    "EAF_TIERS",
    "FOOD_LIFTED_VALUES",
    "OPENPOSE_WIDTH",
    "load_openpose_dir",
    "load_rtgene_csv",
    "load_speaking_status",
    "speaking_of",
    "read_sample_array",
    "load_speaking",
    "load_eaf",
    "find_eaf_files",
    "load_all_samples",
    "import_real",
]

N_BODY25 = 25
N_FACE = 70
OPENPOSE_WIDTH = 2 * len(BODY25_KEEP) + 2 * N_FACE  # 168 = body 28 + face 140

EAF_TIERS = (
    "mouth_open",
    "food_to_mouth",
    "food_entered",
    "food_lifted",
    "drink_to_mouth",
    "drink_entered",
    "drink_lifted",
    "napkin_to_mouth",
    "napkin_entered",
    "napkin_lifted",
    "disruption",
)
# "" (no value) is read as "empty" too.
FOOD_LIFTED_VALUES = ("fork", "knife", "spoon", "chopsticks", "hand", "empty")

SAMPLE_SIDES = ("main", "left", "right")  # all_samples.npy: target, left, right co-diner
SAMPLE_FRAMES = int(round(WINDOW_SECONDS * SOURCE_FPS))  # 180 frames at 30 fps
# The one documented repair of all_samples.npy (docs/formats.md): short `left` arrays of diner 14_2.
SHORT_LEFT_REPAIR_DINER = "14_2"

# Names that look like a diner id but are not one ("7_2", "007_2", "07_4"): ids read as numbers etc.
_ID_LIKE = re.compile(r"^\d+_\d+$")


def _check_diner(name: str, where: str) -> tuple[str, int]:
    try:
        return parse_diner_id(name)
    except ValueError as e:
        raise DataError(f"{where}: {e} (ids must stay strings: '09_1', not '9_1')") from None


# --------------------------------------------------------------------------------------------- OpenPose


def _frame_number(name: str) -> int | None:
    m = re.findall(r"\d+", Path(name).stem)
    return int(m[-1]) if m else None


_NUMBER_TYPES = {int, float}


def _keypoints(person: dict, key: str, n_points: int, path: Path, stats: dict) -> np.ndarray | None:
    """people[0][key] -> (n_points, 2) x, y with NaN for missing points; None for an empty list.

    A point is missing when its confidence is not > 0, or any of its three values is null,
    NaN or infinite (infinite ones are counted in stats["inf"]). true/false or text is an error."""
    if key not in person:
        raise DataError(f"{path}: people[0] has no {key!r}")
    v = person[key]
    if not isinstance(v, list):
        raise DataError(f"{path}: people[0].{key} is a {type(v).__name__}, expected a list of numbers")
    if not v:
        return None  # OpenPose found the person but not these points: all missing
    if len(v) != n_points * 3:
        raise DataError(
            f"{path}: people[0].{key} has {len(v)} values, expected {n_points} x (x, y, confidence) = {n_points * 3}"
        )
    types = set(map(type, v))
    if not types <= _NUMBER_TYPES:
        for k, e in enumerate(v):
            if e is not None and type(e) not in _NUMBER_TYPES:
                raise DataError(
                    f"{path}: people[0].{key}[{k}] is {json.dumps(e)}; expected a number (or null for a missing value)"
                )
        v = [math.nan if e is None else e for e in v]
    a = np.asarray(v, dtype=np.float64).reshape(n_points, 3)
    xy = a[:, :2].copy()
    missing = ~(a[:, 2] > 0)  # confidence 0: OpenPose did not find the point
    bad = ~np.isfinite(a)
    if bad.any():  # rare: null, NaN or Infinity somewhere
        n_inf = int(np.isinf(a).sum())
        if n_inf:
            stats["inf"] = stats.get("inf", 0) + n_inf
            stats.setdefault("inf_file", path)
        missing |= bad.any(axis=1)
    xy[missing] = np.nan
    return xy


def _json_constant(name: str) -> float:
    return {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}[name]


def load_openpose_dir(path: str | os.PathLike, *, stats: dict | None = None) -> np.ndarray:
    """One diner video's OpenPose JSONs -> float32 (n_frames, 168): body x(14), body y(14), face x(70), face y(70).

    Frame i is the i-th JSON in sorted name order. Where every name carries a frame number
    (OpenPose: ``..._000000000123_keypoints.json``) the numbers must be consecutive and in the
    sorted order, otherwise a frame would silently shift. Empty ``people`` -> NaN row; an empty
    ``pose_keypoints_2d`` or ``face_keypoints_2d`` list -> NaN for those points; a null, NaN or
    infinite value -> that point is missing (infinite values are counted in ``stats["inf"]`` and
    reported in one warning); true/false or text is an error naming the file and the index.
    """
    path = Path(path)
    stats = {} if stats is None else stats
    if not path.is_dir():
        raise DataError(f"{path}: no such OpenPose directory")
    files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".json" and not p.name.startswith("."))
    if not files:
        raise DataError(f"{path}: no OpenPose .json files")
    nums = [_frame_number(p.name) for p in files]
    if all(n is not None for n in nums):
        nums_a = np.asarray(nums)
        steps = np.diff(nums_a)
        if len(steps) and not (steps == 1).all():
            k = int(np.flatnonzero(steps != 1)[0])
            raise DataError(
                f"{path}: frame numbers in file names are not consecutive in sorted order: "
                f"{files[k].name} is followed by {files[k + 1].name} (missing or unpadded frame files?)"
            )
    out = np.full((len(files), OPENPOSE_WIDTH), np.nan, dtype=np.float32)
    keep = list(BODY25_KEEP)
    nb = len(keep)
    local: dict = {}
    for i, f in enumerate(files):
        try:
            with open(f, "rb") as fh:
                doc = json.loads(fh.read(), parse_constant=_json_constant)  # bytes: UTF-8/16/32 as JSON allows
        except UnicodeDecodeError as e:
            raise DataError(f"{f}: not UTF-8 text ({e})") from None
        except json.JSONDecodeError as e:
            raise DataError(f"{f}: invalid or truncated JSON ({e})") from None
        except RecursionError:
            raise DataError(f"{f}: JSON nested too deeply to be an OpenPose frame") from None
        except OSError as e:
            raise DataError(f"{f}: cannot be read ({e})") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("people"), list):
            raise DataError(f"{f}: not an OpenPose frame (no 'people' list)")
        if not doc["people"]:
            continue
        person = doc["people"][0]
        if not isinstance(person, dict):
            raise DataError(f"{f}: people[0] is not an object")
        body = _keypoints(person, "pose_keypoints_2d", N_BODY25, f, local)
        face = _keypoints(person, "face_keypoints_2d", N_FACE, f, local)
        if body is not None:
            body = body[keep]
            out[i, :nb] = body[:, 0]
            out[i, nb : 2 * nb] = body[:, 1]
        if face is not None:
            out[i, 2 * nb : 2 * nb + N_FACE] = face[:, 0]
            out[i, 2 * nb + N_FACE :] = face[:, 1]
    if local.get("inf"):
        stats["inf"] = stats.get("inf", 0) + local["inf"]
        warnings.warn(
            f"{path}: {local['inf']} infinite keypoint value(s) read as missing points "
            f"(first in {Path(local['inf_file']).name})",
            stacklevel=2,
        )
    return out


# --------------------------------------------------------------------------------------------- RT-GENE


def _read_csv(path: Path, what: str, **kw) -> pd.DataFrame:
    if not path.is_file():
        raise DataError(f"{path}: no such {what} file")
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8", **kw)
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: empty {what} file") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: {what} file is not UTF-8 text ({e})") from None
    except (pd.errors.ParserError, ValueError) as e:
        raise DataError(f"{path}: not a readable CSV ({e})") from None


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
    df = _read_csv(path, "RT-GENE")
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
            _check_diner(vids[0], f"{path}: video id in 'name'")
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


# --------------------------------------------------------------------------------------------- speaking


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
        df = _read_csv(path, "speaking")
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


# --------------------------------------------------------------------------------------------- ELAN


def load_eaf(path: str | os.PathLike, diner: str, *, required_tiers: tuple[str, ...] = EAF_TIERS) -> pd.DataFrame:
    """One diner's ELAN .eaf -> events table (session, diner, tier, start_ms, end_ms, value).

    Only the tiers of EAF_TIERS are read (others, e.g. ELAN's 'default', are ignored); every tier of
    ``required_tiers`` must exist (the reference pipeline asserts all 11). Values are stripped;
    food_lifted values are lower-cased, '' becomes 'empty', and must be one of FOOD_LIFTED_VALUES.
    An annotation whose time slot is not defined in the file's TIME_ORDER, or has no time, is an error.
    """
    import pympi  # pympi-ling

    path = Path(path)
    session, _ = _check_diner(diner, f"{path}: diner")
    if not path.is_file():
        raise DataError(f"{path}: no such .eaf file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pympi warns about unknown ELAN versions
            eaf = pympi.Elan.Eaf(str(path))
    except Exception as e:  # pympi raises a bare Exception (or KeyError/ValueError) on bad XML
        raise DataError(f"{path}: not a readable ELAN .eaf file ({type(e).__name__}: {e})") from None
    tiers = set(eaf.get_tier_names())
    missing = [t for t in required_tiers if t not in tiers]
    if missing:
        raise DataError(f"{path}: missing tier(s) {missing}; has {sorted(tiers)}")
    rows = []
    for tier in EAF_TIERS:
        if tier not in tiers:
            continue
        try:
            anns = eaf.get_annotation_data_for_tier(tier)
        except KeyError as e:
            raise DataError(
                f"{path}: tier {tier!r} refers to time slot or annotation {e.args[0]!r}, which the "
                "file does not define (dangling reference)"
            ) from None
        except (ValueError, TypeError, IndexError) as e:
            raise DataError(f"{path}: tier {tier!r} cannot be read ({type(e).__name__}: {e})") from None
        for ann in anns:
            start, end, value = ann[0], ann[1], ann[2]
            if start is None or end is None:
                raise DataError(f"{path}: tier {tier!r} has an annotation without a time (unaligned time slot)")
            start, end = int(start), int(end)
            if start < 0 or end < start:
                raise DataError(
                    f"{path}: tier {tier!r} annotation {start}-{end} ms: times must satisfy 0 <= start <= end"
                )
            value = "" if value is None else str(value).strip()
            if tier == "food_lifted":
                value = value.lower() or "empty"
                if value not in FOOD_LIFTED_VALUES:
                    raise DataError(
                        f"{path}: food_lifted annotation at {start} ms has value {value!r}; "
                        f"expected one of {list(FOOD_LIFTED_VALUES)} (or empty)"
                    )
            rows.append((session, diner, tier, start, end, value))
    seen: dict[tuple[str, int], tuple[int, str]] = {}
    for _, _, tier, start, end, value in rows:  # one annotation per tier and start: a bite counts once
        if (tier, start) in seen:
            e0, v0 = seen[(tier, start)]
            kind = "a duplicate annotation" if (e0, v0) == (end, value) else "two annotations at one start"
            raise DataError(
                f"{path}: tier {tier!r} has two annotations starting at {start} ms ({start}-{e0} ms {v0!r} "
                f"and {start}-{end} ms {value!r}: {kind}); remove one in ELAN"
            )
        seen[(tier, start)] = (end, value)
    ev = pd.DataFrame(rows, columns=list(EVENT_COLUMNS))
    if not len(ev):
        ev = ev.astype({"start_ms": "int64", "end_ms": "int64"})
    return check_events(ev, str(path))


def find_eaf_files(eaf_root: str | os.PathLike) -> dict[str, Path]:
    """``eaf_root/{diner_id}.eaf`` -> {diner_id: path}. A near-miss name ('7_2.eaf') is an error."""
    return _find_by_diner(Path(eaf_root), (".eaf",), "ELAN")


# --------------------------------------------------------------------------------------------- all_samples.npy

# What a pickled sample array may contain: numpy arrays, dtypes and scalars (besides the dicts,
# lists, strings, numbers and None that pickle builds without importing anything).
_SAFE_GLOBALS = {
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("_codecs", "encode"),  # bytes in protocol-2 pickles
}


class _SampleUnpickler(pickle.Unpickler):
    """An unpickler that imports nothing but _SAFE_GLOBALS, so a data file cannot run code."""

    def find_class(self, module, name):
        if (module, name) not in _SAFE_GLOBALS:
            raise pickle.UnpicklingError(
                f"refuses to import {module}.{name} (only numpy arrays, dtypes and scalars, "
                "dicts, lists, strings, numbers and None are allowed)"
            )
        if module == "_codecs":
            import codecs

            return codecs.encode
        if name in ("ndarray", "dtype"):
            return getattr(np, name)
        try:
            from numpy._core import multiarray  # numpy >= 2 (numpy.core is its deprecated alias)
        except ImportError:  # numpy 1.x
            from numpy.core import multiarray
        return getattr(multiarray, name)


def read_sample_array(path: str | os.PathLike) -> np.ndarray:
    """A pickled 1-D object array (.npy) read with `_SampleUnpickler`: numpy's own header parsing,
    then an unpickler that refuses every global outside the expected numpy types. Never executes
    code from the file (np.load(allow_pickle=True) would)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    from numpy.lib import format as npformat

    try:
        with open(path, "rb") as fh:
            version = npformat.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = npformat.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = npformat.read_array_header_2_0(fh)
            else:
                shape, _, dtype = npformat._read_array_header(fh, version)
            if dtype != np.dtype(object):
                raise DataError(
                    f"{path}: holds a {dtype} array of shape {shape}, expected the pickled sample "
                    "dicts of all_samples.npy"
                )
            arr = _SampleUnpickler(fh, encoding="ASCII", fix_imports=True).load()
    except DataError:
        raise
    except pickle.UnpicklingError as e:
        raise DataError(f"{path}: unsafe or damaged pickle: {e}") from None
    except (ValueError, OSError, EOFError, TypeError, AttributeError, IndexError, KeyError, MemoryError) as e:
        raise DataError(f"{path}: not a readable .npy file ({type(e).__name__}: {e})") from None
    if not isinstance(arr, np.ndarray) or arr.dtype != object or arr.ndim != 1:
        raise DataError(
            f"{path}: expected a 1-D object array of sample dicts, got "
            f"{getattr(arr, 'dtype', type(arr).__name__)} {getattr(arr, 'shape', '')}"
        )
    return arr


def _feature_array(value, n_expect_width: int, where: str) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype == object:
        try:
            a = np.stack([np.asarray(v, dtype=np.float64) for v in a])
        except (TypeError, ValueError):
            raise DataError(f"{where}: not a numeric array") from None
    if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
        raise DataError(f"{where}: not a numeric array (dtype {a.dtype})")
    a = a.astype(np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[1] != n_expect_width:
        raise DataError(
            f"{where}: shape {np.asarray(value).shape}, expected (180, {n_expect_width})"
            + (" or (180,)" if n_expect_width == 1 else "")
        )
    return a


def load_all_samples(path: str | os.PathLike, fps: float = 15, *, report: dict | None = None) -> dict[str, np.ndarray]:
    """The reference pipeline's pre-extracted windows -> a dict in the window-cache layout (uncleaned).

    Returns x float32 (N, 3, T, 173) (diners target, left, right in spec.codiners's order; groups in
    spec order; NaN where the file has NaN, None or Inf), bite float32 (N, 2) (time_since_last_bite,
    num_bites of the target at the window's last 30 fps frame), label int8 (N,), session (N,) str,
    diner (N,) str, start_frame int64 (N,) (30 fps).
    The file is read without executing code (read_sample_array). Frames are subsampled from 30 fps
    by taking every (30/fps)-th frame from frame 0 (T = 180*fps/30). Samples with start_frame < 0
    are dropped (the reference drops these 16). A session whose samples hold None for speaking
    (session 09) has no speaking status: its speaking column is NaN. Infinite feature values are
    missing (NaN), reported in a warning. The only repair: a `left` array of diner 14_2 shorter
    than 180 frames is padded with its last frame (as the reference does); any other wrong length
    is a DataError. ``report`` (a dict) receives sessions_without_speaking, nonfinite_per_session
    {session: {nan, inf}} (counted on the returned x) and repaired [(sample, feature, frames)].
    """
    path = Path(path)
    step_f = SOURCE_FPS / float(fps)
    step = int(round(step_f))
    if step < 1 or abs(step_f - step) > 1e-9 or SAMPLE_FRAMES % step:
        raise ValueError(f"fps={fps}: 30/fps must be a whole number dividing 180")
    samples = read_sample_array(path)
    T = SAMPLE_FRAMES // step
    keep = [i for i in range(len(samples)) if not _negative_start(samples[i], path, i)]
    N = len(keep)
    x = np.empty((N, 3, T, FRAME_WIDTH), dtype=np.float32)
    bite = np.empty((N, 2), dtype=np.float32)
    label = np.empty(N, dtype=np.int8)
    diners = np.empty(N, dtype=object)
    start = np.empty(N, dtype=np.int64)
    sl = group_slices()
    repaired, speaking_none = [], {}
    for n, i in enumerate(keep):
        s = samples[i]
        did = s["main_id"]
        _, pos = _check_diner(did, f"{path}: sample {i} main_id")
        where0 = f"{path}: sample {i} (diner {did})"
        lab = s["label"]
        try:
            lab_f = float(lab)
        except (TypeError, ValueError):
            raise DataError(f"{where0}: label {lab!r} is not 0 or 1") from None
        if lab_f not in (0.0, 1.0):
            raise DataError(f"{where0}: label {lab!r} is not 0 or 1")
        label[n] = int(lab_f)
        diners[n] = did
        start[n] = int(s["start_frame"])
        none_here = []
        # all_samples.npy's `left` / `right` dicts hold the seats spec.codiners(pos) gives (the reference
        # window builder made both): the file's (main, left, right) is the cache's (target, left, right)
        for side_k, side in enumerate(SAMPLE_SIDES):
            if not isinstance(s.get(side), Mapping):
                raise DataError(f"{where0}: no {side!r} feature dict")
            feats = s[side]
            for name, width in FEATURE_GROUPS:
                where = f"{where0}, {side} feature {name!r}"
                if name not in feats:
                    raise DataError(f"{where}: missing")
                if name == "speaking" and feats[name] is None:
                    none_here.append(side)
                    x[n, side_k, :, sl[name]] = np.nan
                    continue
                a = _feature_array(feats[name], width, where)
                if len(a) != SAMPLE_FRAMES:
                    if side == "left" and did == SHORT_LEFT_REPAIR_DINER and 0 < len(a) < SAMPLE_FRAMES:
                        repaired.append((i, name, int(len(a))))
                        a = np.concatenate([a, np.repeat(a[-1:], SAMPLE_FRAMES - len(a), axis=0)])
                    else:
                        raise DataError(f"{where}: {len(a)} frames, expected {SAMPLE_FRAMES}")
                x[n, side_k, :, sl[name]] = a[::step]
        if none_here and len(none_here) < 3:
            raise DataError(f"{where0}: speaking is None for {none_here} but not for the other diners")
        sess = did[:2]
        if speaking_none.setdefault(sess, bool(none_here)) != bool(none_here):
            raise DataError(
                f"{where0}: speaking is {'None' if none_here else 'present'} here but "
                f"{'present' if none_here else 'None'} in an earlier sample of session {sess} "
                "(a session has speaking status for all its samples or none)"
            )
        for j, name in enumerate(BITE_FEATURES):
            where = f"{where0}, main feature {name!r}"
            if name not in s["main"]:
                raise DataError(f"{where}: missing")
            a = _feature_array(s["main"][name], 1, where)
            if len(a) != SAMPLE_FRAMES:
                raise DataError(f"{where}: {len(a)} frames, expected {SAMPLE_FRAMES}")
            v = a[-1, 0]
            if not np.isfinite(v):
                raise DataError(f"{where}: value at the last frame is {v} (bite features must be finite)")
            bite[n, j] = v
    if repaired:
        idx = sorted({r[0] for r in repaired})
        warnings.warn(
            f"{path}: padded the short 'left' arrays of diner {SHORT_LEFT_REPAIR_DINER} "
            f"(sample(s) {idx}) with their last frame, as the reference pipeline does",
            stacklevel=2,
        )
    diner_arr = diners.astype(str)
    session_arr = np.asarray([d[:2] for d in diner_arr]).astype(str)
    nonfinite = {}
    for sess in sorted(set(session_arr.tolist())):
        xs = x[session_arr == sess]
        nonfinite[sess] = {"nan": int(np.isnan(xs).sum()), "inf": int(np.isinf(xs).sum())}
    n_inf = sum(c["inf"] for c in nonfinite.values())
    if n_inf:
        x[np.isinf(x)] = np.nan
        warnings.warn(
            f"{path}: {n_inf} infinite feature value(s) read as missing (sessions "
            f"{[k for k, c in nonfinite.items() if c['inf']]})",
            stacklevel=2,
        )
    if report is not None:
        report["sessions_without_speaking"] = sorted(k for k, v in speaking_none.items() if v)
        report["nonfinite_per_session"] = nonfinite
        report["repaired"] = repaired
    return {"x": x, "bite": bite, "label": label, "session": session_arr, "diner": diner_arr, "start_frame": start}


def _negative_start(s, path: Path, i: int) -> bool:
    if not isinstance(s, Mapping):
        raise DataError(f"{path}: sample {i} is a {type(s).__name__}, expected a dict")
    for k in ("main_id", "start_frame", "label", *SAMPLE_SIDES):
        if k not in s:
            raise DataError(f"{path}: sample {i} has no {k!r}")
    v = s["start_frame"]
    if isinstance(v, (bool, np.bool_)):
        raise DataError(f"{path}: sample {i}: start_frame {v!r} is not a frame number")
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise DataError(f"{path}: sample {i}: start_frame {v!r} is not a number") from None
    if not np.isfinite(f) or f != int(f) or abs(f) > 2**53:
        raise DataError(f"{path}: sample {i}: start_frame {v!r} is not a whole frame number")
    return f < 0


# --------------------------------------------------------------------------------------------- import_real


def _find_by_diner(root: Path, suffixes: tuple[str, ...], what: str, dirs: bool = False) -> dict[str, Path]:
    """Entries of `root` named '{diner_id}{suffix}' (or directories '{diner_id}' / '{diner_id}.mp4')."""
    if not root.is_dir():
        raise DataError(f"{root}: no such {what} directory")
    found: dict[str, Path] = {}
    for p in sorted(root.iterdir()):
        if p.name.startswith("."):
            continue
        if dirs:
            if not p.is_dir():
                continue
            stem = p.name[:-4] if p.name.endswith(".mp4") else p.name
        else:
            if not p.is_file() or p.suffix.lower() not in suffixes:
                continue
            stem = p.stem
        if not _ID_LIKE.match(stem):
            continue
        _check_diner(stem, f"{p}: name")
        if stem in found:
            raise DataError(f"{root}: more than one {what} entry for diner {stem}: {found[stem].name}, {p.name}")
        found[stem] = p
    return found


def _find_speaking(root: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """speaking_root -> ({diner: per-diner .csv/.npy}, {session: the reference's per-session {session}.npy})."""
    per_diner = _find_by_diner(root, (".csv", ".npy"), "speaking")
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


def import_real(
    out_dir: str | os.PathLike,
    *,
    openpose_root: str | os.PathLike,
    rtgene_root: str | os.PathLike,
    speaking_root: str | os.PathLike | None,
    eaf_root: str | os.PathLike | Mapping[str, os.PathLike],
    sessions: list[str] | None = None,
    label_table: str | os.PathLike | None = None,
    max_pad_seconds: float | None = 60.0,
    overwrite: bool = False,
) -> Path:
    """Read the real HHCD files and write a sessions directory (source "hhcd", 30 fps).

    Layout (docs/formats.md): openpose_root/{diner}/*.json (or {diner}.mp4/), rtgene_root/{diner}.csv,
    speaking_root/{session}.npy (the reference's seat status) or {diner}.csv / .npy,
    eaf_root/{diner}.eaf (or a mapping diner -> .eaf path).
    A session's length is its longest stream (OpenPose frame count, speaking length, last RT-GENE frame);
    shorter OpenPose/speaking streams are NaN-padded with a warning, and a shortfall over
    ``max_pad_seconds`` is an error. A session with no speaking files gets has_speaking=False.
    Infinite input values are read as missing; their count per session goes into meta.json
    ("inf_read_as_missing"). Labels: derived from the food_lifted events (derive_labels), or read
    from ``label_table``. Output policy as write_sessions_dir (an existing sessions directory is
    replaced only with ``overwrite``; the inputs are protected); checked before any file is read.
    """
    from sonnet_jax.io.outdir import OutputError, check_output

    op_root, rt_root = Path(openpose_root), Path(rtgene_root)
    protect = tuple(Path(p) for p in (openpose_root, rtgene_root, speaking_root, label_table) if p is not None)
    protect += tuple(Path(p) for p in eaf_root.values()) if isinstance(eaf_root, Mapping) else (Path(eaf_root),)
    out_dir = Path(out_dir)
    if check_output(out_dir, "sessions", protect=protect, what="the sessions directory") == "same" and not overwrite:
        raise OutputError(
            f"{out_dir}: holds a sessions directory already; pass --overwrite to replace it, or choose another --out"
        )
    op = _find_by_diner(op_root, (), "OpenPose", dirs=True)
    rt = _find_by_diner(rt_root, (".csv",), "RT-GENE")
    sp, sp_sess = _find_speaking(Path(speaking_root)) if speaking_root is not None else ({}, {})
    if isinstance(eaf_root, Mapping):
        eafs = {}
        for d, p in eaf_root.items():
            _check_diner(d, f"eaf mapping key {d!r}")
            eafs[d] = Path(p)
    else:
        eafs = find_eaf_files(eaf_root)

    available = sorted({d[:2] for d in op})
    if not available:
        raise DataError(f"{op_root}: no OpenPose directories named like '07_2'")
    for what, table in (("RT-GENE", rt), ("speaking", sp), ("ELAN", eafs)):
        for d, p in table.items():
            if d[:2] not in available:
                raise DataError(
                    f"{p}: {what} file for diner {d}, but session {d[:2]} has no OpenPose "
                    f"directories in {op_root} (unknown session id)"
                )
    for s, p in sp_sess.items():
        if s not in available:
            raise DataError(
                f"{p}: speaking status for session {s}, which has no OpenPose directories in {op_root} "
                "(unknown session id)"
            )
    if sessions is None:
        selected = available
    else:
        selected = []
        for s in sessions:
            if not (isinstance(s, str) and len(s) == 2 and s.isdigit()):
                raise DataError(f"sessions: ids must be 2-digit strings like '09', got {s!r}")
            if s not in available:
                raise DataError(f"sessions: session {s} has no OpenPose directories in {op_root}")
            selected.append(s)
        selected = sorted(set(selected))

    out_sessions, all_events, n_by_session, inf_by_session = [], [], {}, {}
    sl = group_slices()
    # body and face are adjacent, and so are gaze and headpose (spec.FEATURE_GROUPS order)
    assert sl["body"].stop == sl["face"].start and sl["gaze"].stop == sl["headpose"].start
    for s in selected:
        diners = [diner_id(s, p) for p in POSITIONS]
        for d in diners:
            for what, table, root in (
                ("OpenPose directory", op, op_root),
                ("RT-GENE .csv", rt, rt_root),
                ("ELAN .eaf", eafs, eaf_root),
            ):
                if d not in table:
                    raise DataError(
                        f"{root if not isinstance(root, Mapping) else 'eaf mapping'}: "
                        f"no {what} for diner {d} (session {s} needs all 3 diners)"
                    )
        have_sp = [d in sp for d in diners]
        if any(have_sp) and not all(have_sp):
            raise DataError(
                f"{speaking_root}: session {s} has speaking files for "
                f"{[d for d, h in zip(diners, have_sp) if h]} but not for the others"
            )
        has_speaking = all(have_sp) or s in sp_sess
        if not has_speaking and s not in NO_SPEAKING_SESSIONS and speaking_root is not None:
            warnings.warn(f"{speaking_root}: no speaking files for session {s}; has_speaking=False", stacklevel=2)
        streams, stats = {}, {"inf": 0}
        if s in sp_sess:
            status = load_speaking_status(sp_sess[s])
        for k, d in enumerate(diners):
            streams[(d, "openpose")] = (op[d], load_openpose_dir(op[d], stats=stats))
            streams[(d, "rtgene")] = (rt[d], load_rtgene_csv(rt[d], diner=d, stats=stats))
            if s in sp_sess:
                streams[(d, "speaking")] = (sp_sess[s], speaking_of(status, k + 1))
            elif has_speaking:
                streams[(d, "speaking")] = (sp[d], load_speaking(sp[d]))
        n = max(len(a) for _, a in streams.values())
        short = sorted({(str(p), len(a)) for (d, kind), (p, a) in streams.items() if kind != "rtgene" and len(a) < n})
        if short:
            worst = n - min(k for _, k in short)
            if max_pad_seconds is not None and worst > max_pad_seconds * SOURCE_FPS:
                raise DataError(
                    f"session {s}: stream(s) {short} are up to {worst / SOURCE_FPS:.1f} s shorter than "
                    f"the longest ({n} frames); over max_pad_seconds={max_pad_seconds} (truncated file?)"
                )
            warnings.warn(f"session {s}: NaN-padding shorter stream(s) to {n} frames: {short}", stacklevel=2)
        feats = np.full((3, n, FRAME_WIDTH), np.nan, dtype=np.float32)
        for k, d in enumerate(diners):
            a = streams[(d, "openpose")][1]
            feats[k, : len(a), sl["body"].start : sl["face"].stop] = a
            g = streams[(d, "rtgene")][1]
            feats[k, : len(g), sl["gaze"].start : sl["headpose"].stop] = g
            if has_speaking:
                v = streams[(d, "speaking")][1]
                feats[k, : len(v), sl["speaking"].start] = v
        out_sessions.append(Session(session=s, fps=SOURCE_FPS, features=feats, has_speaking=has_speaking))
        n_by_session[s] = n
        inf_by_session[s] = int(stats["inf"])
        for d in diners:
            all_events.append(load_eaf(eafs[d], d))
    events = check_events(pd.concat(all_events, ignore_index=True), "events") if all_events else None

    if label_table is not None:
        lt_path = Path(label_table)
        labels = read_label_table(lt_path)
        unknown = sorted(set(labels["Session Number"]) - set(available))
        if unknown:
            raise DataError(f"{lt_path}: names session(s) {unknown} that have no feature files in {op_root}")
        labels = labels[labels["Session Number"].isin(selected)].reset_index(drop=True)
        win = int(round(WINDOW_SECONDS * SOURCE_FPS))
        past = labels["Start Frame"] + win > labels["Session Number"].map(n_by_session)
        if past.any():
            r = labels[past].iloc[0]
            raise DataError(
                f"{lt_path}: window of {r['Name']} at frame {r['Start Frame']} runs past the end of "
                f"session {r['Session Number']} ({n_by_session[r['Session Number']]} frames)"
            )
    else:
        labels = derive_labels(events, fps=SOURCE_FPS, n_frames=n_by_session)

    params = {
        "openpose_root": str(op_root),
        "rtgene_root": str(rt_root),
        "speaking_root": None if speaking_root is None else str(speaking_root),
        "eaf_root": ({d: str(p) for d, p in eafs.items()} if isinstance(eaf_root, Mapping) else str(eaf_root)),
        "label_table": None if label_table is None else str(label_table),
        "sessions": selected,
        "alignment": "longest stream, NaN-padded",
        "max_pad_seconds": max_pad_seconds,
    }
    return write_sessions_dir(
        out_dir,
        out_sessions,
        events,
        labels,
        source="hhcd",
        params=params,
        overwrite=overwrite,
        protect=protect,
        extra_meta={"inf_read_as_missing": inf_by_session},
    )
