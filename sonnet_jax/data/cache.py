"""The window cache's format: the arrays every trainer reads, their manifest, and `load_windows`.

    CACHE/manifest.json   written last; a cache without it is not a cache (fields below)
    CACHE/x.npy           float32 (N, 3, T, W): diners (target, left, right), T frames at `fps`, W kept columns
    CACHE/bite.npy        float32 (N, 2): time_since_last_bite (s), num_bites, at the window's last frame
    CACHE/label.npy       int8 (N,)
    CACHE/session.npy     <U2 (N,)    "07"
    CACHE/diner.npy       <U4 (N,)    "07_2" (the target)
    CACHE/start_frame.npy int64 (N,)  30 fps index of the window's first frame (label table's Start Frame)

manifest.json fields: format ("sonnet-jax-windows/2"), key (the reuse key: a digest of every input
file, the fps, the feature groups and the cache version), source_path, source (what the key
covers), fps, frames, feature_spec {groups, widths, diner_order, bite}, bite_tier, n_windows,
n_positive, counts_per_session {session: {windows, positive}}, sessions_without_speaking,
nonfinite_per_session {session: {nan, inf}} (missing and infinite values in the source features
before cleaning; an import also counts the infinite values its readers turned into missing),
diners_without_bites, source_fps, build_seconds, arrays {name: {dtype, shape, bytes, sha256}} and
fields_sha256 {field: digest of that field's JSON}. `load_windows` always checks the sizes and
shapes of the arrays, every field's digest, every array's sha256 and the finite values of the float
arrays (`sonnet_jax.data.integrity`: CACHE/verified.json, the stat of each array file at its last
full check, lets it skip reading a file that has not changed since, and ``verify=True`` reads
every file regardless). `sonnet_jax.data.windows` builds a cache.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.integrity import check_integrity, file_sha256, file_stats, scan_array, write_stamp
from sonnet_jax.spec import FEATURE_GROUPS, WINDOW_SECONDS, FeatureSpec

CACHE_VERSION = 2
FORMAT = f"sonnet-jax-windows/{CACHE_VERSION}"
FORMAT_PREFIX = "sonnet-jax-windows/"
ARRAYS = ("x", "bite", "label", "session", "diner", "start_frame")
BITE_TIER = "food_to_mouth"
_ARRAY_DTYPES = {
    "x": "float32",
    "bite": "float32",
    "label": "int8",
    "session": "<U2",
    "diner": "<U4",
    "start_frame": "int64",
}
_REQUIRED = (
    "format",
    "key",
    "fps",
    "frames",
    "feature_spec",
    "n_windows",
    "n_positive",
    "counts_per_session",
    "sessions_without_speaking",
    "arrays",
    "fields_sha256",
)


@dataclass
class Windows:
    """Arrays of a cache (memory-mapped where possible) plus its manifest."""

    x: np.ndarray
    bite: np.ndarray
    label: np.ndarray
    session: np.ndarray
    diner: np.ndarray
    start_frame: np.ndarray
    manifest: dict

    def __len__(self) -> int:
        return int(self.label.shape[0])

    @property
    def sessions(self) -> list[str]:
        return sorted(set(self.session.tolist()))

    def take(self, idx: np.ndarray) -> "Windows":
        return Windows(
            self.x[idx],
            self.bite[idx],
            self.label[idx],
            self.session[idx],
            self.diner[idx],
            self.start_frame[idx],
            self.manifest,
        )


def check_fps(fps) -> float:
    """A window frame rate: a finite number > 0 (30 / fps is checked against the source later)."""
    try:
        f = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"fps must be a number, got {fps!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    return f


def json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _array_entry(path: Path) -> dict:
    a = np.load(path, mmap_mode="r")
    digest, bad, _ = scan_array(path)
    if bad:  # the build cleans every feature: a non-finite value here is a bug, never written silently
        raise DataError(f"{path}: the build wrote {bad} non-finite value(s) into array {path.stem!r}")
    entry = {
        "dtype": a.dtype.str if a.dtype.kind == "U" else str(a.dtype),
        "shape": list(a.shape),
        "bytes": path.stat().st_size,
        "sha256": digest,
    }
    del a
    return entry


def write_manifest(tmp: Path, source: Path, key: dict, spec: FeatureSpec, info: dict, t0: float) -> None:
    sess = np.load(tmp / "session.npy")
    lab = np.load(tmp / "label.npy")
    stats = file_stats(tmp, ARRAYS)  # before the digests are read: the stamp of this build's own full check
    manifest = {
        "format": FORMAT,
        "key": key["key"],
        "source_path": str(source),
        "source": key["source"],
        "fps": float(spec.fps),
        "frames": spec.frames,
        "feature_spec": {
            "groups": list(spec.groups),
            "widths": {g: dict(FEATURE_GROUPS)[g] for g in spec.groups},
            "diner_order": ["target", "left", "right"],
            "bite": ["time_since_last_bite", "num_bites"],
        },
        "bite_tier": BITE_TIER,
        "n_windows": int(len(lab)),
        "n_positive": int(lab.sum()),
        "counts_per_session": _session_counts(sess, lab),
        **info,
        "arrays": {a: _array_entry(tmp / f"{a}.npy") for a in ARRAYS},
        "build_seconds": round(time.perf_counter() - t0, 3),
    }
    manifest["fields_sha256"] = {k: json_digest(v) for k, v in manifest.items()}
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True), encoding="utf-8")
    write_stamp(tmp, stats, file_sha256(tmp / "manifest.json"))


def _session_counts(sess: np.ndarray, lab: np.ndarray) -> dict:
    return {
        s: {"windows": int((sess == s).sum()), "positive": int(((sess == s) & (lab == 1)).sum())}
        for s in sorted(set(sess.tolist()))
    }


def read_manifest(cache: str | os.PathLike) -> dict:
    """A window cache's manifest, checked: readable UTF-8 JSON, this version's format, every required
    field, and every field equal to what the build wrote (its digest in fields_sha256)."""
    cache = Path(cache)
    mpath = cache / "manifest.json"
    if not mpath.is_file():
        raise DataError(f"{cache}: not a window cache (no manifest.json; build it with `sonnet-jax windows`)")
    try:
        manifest = json.loads(mpath.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise DataError(f"{mpath}: not UTF-8 text ({e})") from None
    except json.JSONDecodeError as e:
        raise DataError(f"{mpath}: invalid JSON ({e})") from None
    except RecursionError:
        raise DataError(f"{mpath}: JSON nested too deeply to be a manifest") from None
    if not isinstance(manifest, dict):
        raise DataError(f"{mpath}: not a JSON object")
    fmt = manifest.get("format")
    if not (isinstance(fmt, str) and fmt.startswith(FORMAT_PREFIX)):
        raise DataError(f"{mpath}: field 'format' is {fmt!r}, not a sonnet-jax window cache")
    if fmt != FORMAT:
        raise DataError(
            f"{mpath}: field 'format' is {fmt!r}: built by another sonnet-jax version (this one reads "
            f"{FORMAT!r}, whose bite features count food_to_mouth); rebuild it with "
            "`sonnet-jax windows SOURCE --out CACHE --overwrite`"
        )
    missing = [k for k in _REQUIRED if k not in manifest]
    if missing:
        raise DataError(f"{mpath}: missing field(s) {missing}")
    digests = manifest["fields_sha256"]
    if not isinstance(digests, dict):
        raise DataError(f"{mpath}: field 'fields_sha256' is not an object")
    for k, v in manifest.items():
        if k == "fields_sha256":
            continue
        if k not in digests:
            raise DataError(f"{mpath}: field {k!r} was not written by the build (no digest in 'fields_sha256')")
        if digests[k] != json_digest(v):
            raise DataError(
                f"{mpath}: field {k!r} was changed after the build (its digest in 'fields_sha256' does "
                "not match); rebuild the cache with `sonnet-jax windows ... --overwrite`"
            )
    gone = [k for k in digests if k not in manifest]
    if gone:
        raise DataError(f"{mpath}: field(s) {gone} were removed after the build")
    return manifest


def _check_layout(cache: Path, m: dict) -> None:
    """The manifest's own fields agree with each other and with the spec (cheap, no array data)."""
    mpath = cache / "manifest.json"
    try:
        fps = check_fps(m["fps"])
    except ValueError as e:
        raise DataError(f"{mpath}: field 'fps': {e}") from None
    frames = int(round(fps * WINDOW_SECONDS))
    if m["frames"] != frames:
        raise DataError(
            f"{mpath}: field 'frames' is {m['frames']!r}, but {fps:g} fps x {WINDOW_SECONDS:g} s = {frames}"
        )
    fs = m["feature_spec"]
    groups = fs.get("groups") if isinstance(fs, dict) else None
    order = [g for g, _ in FEATURE_GROUPS]
    if (
        not isinstance(groups, list)
        or not groups
        or any(g not in order for g in groups)
        or groups != [g for g in order if g in groups]
    ):
        raise DataError(
            f"{mpath}: field 'feature_spec.groups' is {groups!r}; expected feature groups in the order {order}"
        )
    widths = dict(FEATURE_GROUPS)
    if fs.get("widths") != {g: widths[g] for g in groups}:
        raise DataError(f"{mpath}: field 'feature_spec.widths' is {fs.get('widths')!r}, not the widths of {groups}")
    arrays = m["arrays"]
    if not isinstance(arrays, dict) or sorted(arrays) != sorted(ARRAYS):
        raise DataError(f"{mpath}: field 'arrays' must describe {list(ARRAYS)}")
    n = m["n_windows"]
    want = {"x": [n, 3, frames, sum(widths[g] for g in groups)], "bite": [n, 2]}
    for a in ARRAYS:
        e = arrays[a]
        if not isinstance(e, dict) or any(k not in e for k in ("dtype", "shape", "bytes", "sha256")):
            raise DataError(f"{mpath}: field 'arrays.{a}' needs dtype, shape, bytes and sha256")
        if e["dtype"] != _ARRAY_DTYPES[a] or e["shape"] != want.get(a, [n]):
            raise DataError(
                f"{mpath}: field 'arrays.{a}' says {e['dtype']} {e['shape']}, expected "
                f"{_ARRAY_DTYPES[a]} {want.get(a, [n])} (n_windows {n}, frames {frames}, groups {groups})"
            )


def _open_arrays(cache: Path, m: dict, mmap: bool) -> dict:
    out = {}
    for a in ARRAYS:
        p = cache / f"{a}.npy"
        e = m["arrays"][a]
        if not p.is_file():
            raise DataError(f"{p}: missing from the window cache")
        size = p.stat().st_size
        if size != e["bytes"]:
            raise DataError(
                f"{p}: {size} bytes, but the manifest's 'arrays.{a}.bytes' says {e['bytes']} "
                "(truncated or replaced file); rebuild the cache"
            )
        try:
            arr = np.load(p, mmap_mode="r" if mmap and a == "x" else None, allow_pickle=False)
        except (ValueError, OSError, EOFError) as err:
            raise DataError(f"{p}: not a readable .npy array ({err})") from None
        dt = arr.dtype.str if arr.dtype.kind == "U" else str(arr.dtype)
        if dt != e["dtype"] or list(arr.shape) != e["shape"]:
            raise DataError(
                f"{p}: holds {dt} {list(arr.shape)}, but the manifest's 'arrays.{a}' says {e['dtype']} {e['shape']}"
            )
        out[a] = arr
    return out


def _check_contents(cache: Path, m: dict, arrays: dict) -> None:
    mpath = cache / "manifest.json"
    lab, sess = arrays["label"], arrays["session"]
    if not np.isin(lab, (0, 1)).all():
        raise DataError(f"{cache / 'label.npy'}: labels must be 0 or 1")
    if int(lab.sum()) != m["n_positive"]:
        raise DataError(f"{mpath}: field 'n_positive' is {m['n_positive']}, label.npy has {int(lab.sum())}")
    if _session_counts(sess, lab) != m["counts_per_session"]:
        raise DataError(f"{mpath}: field 'counts_per_session' does not match session.npy / label.npy")
    if not np.isfinite(arrays["bite"]).all():
        raise DataError(f"{cache / 'bite.npy'}: holds non-finite values")


def load_windows(
    cache: str | os.PathLike,
    spec: FeatureSpec | None = None,
    *,
    mmap: bool = True,
    exclude_sessions: tuple[str, ...] = (),
    verify: bool = False,
) -> tuple[Windows, FeatureSpec]:
    """Open a cache; with `spec`, select its feature groups (and drop sessions without
    speaking status when speaking is used). Returns the windows and the effective spec.

    Always checked: the manifest (read_manifest), its layout, each array's file size, dtype and
    shape, the labels and per-session counts, then every array's sha256 and the finite values of
    its float arrays (integrity.check_integrity: one read of each file, skipped for a file unchanged since
    the last full check, which `verified.json` records). ``verify=True`` reads every file again."""
    cache = Path(cache)
    manifest = read_manifest(cache)
    _check_layout(cache, manifest)
    arrays = _open_arrays(cache, manifest, mmap)
    _check_contents(cache, manifest, arrays)
    check_integrity(cache, manifest, ARRAYS, verify)
    have = tuple(manifest["feature_spec"]["groups"])
    fps = float(manifest["fps"])
    raw = spec is None  # no spec: every window as stored
    if raw:
        spec = FeatureSpec(groups=have, fps=fps)
    if abs(spec.fps - fps) > 1e-9:
        raise DataError(f"{cache}: cache is at {fps:g} fps, the run asks for {spec.fps:g} fps")
    missing = [g for g in spec.groups if g not in have]
    if missing:
        raise DataError(f"{cache}: cache has no {missing} columns (it holds {list(have)})")
    w = Windows(**arrays, manifest=manifest)
    excl = set(exclude_sessions)
    unknown = sorted(excl - set(np.unique(w.session).tolist()))
    if unknown:
        raise DataError(
            f"{cache}: data.exclude_sessions names session(s) {unknown} the cache does not have; it has "
            f"{sorted(set(np.unique(w.session).tolist()))}"
        )
    if spec.uses_speaking and not raw:
        excl |= set(manifest.get("sessions_without_speaking", []))
    if excl:
        keep = ~np.isin(w.session, sorted(excl))
        if not keep.all():
            w = w.take(np.nonzero(keep)[0])
    if spec.groups != have:
        w.x = np.ascontiguousarray(w.x[..., spec.columns(within=have)])
    return w, spec
