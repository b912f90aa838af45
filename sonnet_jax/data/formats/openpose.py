"""OpenPose keypoint JSONs (one directory per diner video) -> body and face columns (docs/formats.md).

Per frame: x of the 14 kept BODY_25 points (spec.BODY25_KEEP order), then their y; x of the 70
face points, then their y ("all x then all y", the reference pipeline's order). A keypoint with
confidence 0 (OpenPose writes 0, 0, 0) is NaN.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from sonnet_jax.data.errors import DataError
from sonnet_jax.spec import BODY25_KEEP

N_BODY25 = 25
N_FACE = 70
OPENPOSE_WIDTH = 2 * len(BODY25_KEEP) + 2 * N_FACE  # 168 = body 28 + face 140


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
