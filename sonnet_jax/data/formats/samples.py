"""The reference pipeline's pre-extracted windows (all_samples.npy, a pickled object array) ->
the window-cache layout, read without executing code (docs/formats.md)."""

from __future__ import annotations

import codecs
import os
import pickle
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from numpy.lib import format as npformat

try:
    from numpy._core import multiarray  # numpy >= 2 (numpy.core is its deprecated alias)
except ImportError:  # numpy 1.x
    from numpy.core import multiarray

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.formats.common import check_diner
from sonnet_jax.spec import BITE_FEATURES, FEATURE_GROUPS, FRAME_WIDTH, SOURCE_FPS, WINDOW_SECONDS, group_slices

SAMPLE_SIDES = ("main", "left", "right")  # all_samples.npy: target, left, right co-diner
SAMPLE_FRAMES = int(round(WINDOW_SECONDS * SOURCE_FPS))  # 180 frames at 30 fps
# The one documented repair of all_samples.npy (docs/formats.md): short `left` arrays of diner 14_2.
SHORT_LEFT_REPAIR_DINER = "14_2"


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
            return codecs.encode
        if name in ("ndarray", "dtype"):
            return getattr(np, name)
        return getattr(multiarray, name)


def read_sample_array(path: str | os.PathLike) -> np.ndarray:
    """A pickled 1-D object array (.npy) read with `_SampleUnpickler`: numpy's own header parsing,
    then an unpickler that refuses every global outside the expected numpy types. Never executes
    code from the file (np.load(allow_pickle=True) would)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such file")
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
        _, pos = check_diner(did, f"{path}: sample {i} main_id")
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
