"""The window cache: precomputed, memory-mapped arrays that every trainer reads.

    CACHE/manifest.json   written last; a cache without it is not a cache (fields below)
    CACHE/x.npy           float32 (N, 3, T, W): diners (target, left, right), T frames at `fps`, W kept columns
    CACHE/bite.npy        float32 (N, 2): time_since_last_bite (s), num_bites, at the window's last frame
    CACHE/label.npy       int8 (N,)
    CACHE/session.npy     <U2 (N,)    "07"
    CACHE/diner.npy       <U4 (N,)    "07_2" (the target)
    CACHE/start_frame.npy int64 (N,)  30 fps index of the window's first frame (label table's Start Frame)

Diners: the target, then its (left, right) co-diners in the order `spec.codiners` gives, on both
paths (a sessions directory and the reference's all_samples.npy, whose own left/right naming is
mapped onto that order).

Cleaning, applied on every path into the cache (so x.npy never holds NaN or Inf): infinite values
are missing; RT-GENE gaps (gaze, head pose) are interpolated linearly over time (edges hold the
nearest value; from a sessions directory over the whole session, from all_samples.npy within the
window, the only frames it has); missing OpenPose points are 0 (what OpenPose writes for "not
detected"); missing speaking status is 0.

Bite features (the reference's per-frame "Time since last food_to_mouth" and "Number of
food_to_mouth annotations" columns): at the window's last 30 fps frame f (Start Frame + 179),
with the food_to_mouth annotations that start at or before f's time (start_ms <= f * 1000 / 30),
time_since_last_bite = f / 30 - (start of the latest of them, 0 when there is none: the time
since the recording began) and num_bites = how many there are. From all_samples.npy they are
the file's own `time_since_last_bite` / `num_bites` arrays at the window's last frame.

manifest.json fields: format ("sonnet-jax-windows/2"), key (the reuse key: a digest of every input
file, the fps, the feature groups and the cache version), source_path, source (what the key
covers), fps, frames, feature_spec {groups, widths, diner_order, bite}, bite_tier, n_windows,
n_positive, counts_per_session {session: {windows, positive}}, sessions_without_speaking,
nonfinite_per_session {session: {nan, inf}} (missing and infinite values in the source features
before cleaning; an import also counts the infinite values its readers turned into missing),
diners_without_bites, source_fps, build_seconds, arrays {name: {dtype, shape, bytes, sha256}} and
fields_sha256 {field: digest of that field's JSON}. `load_windows` always checks the sizes and
shapes of the arrays, every field's digest, every array's sha256 and the finite values of the float
arrays; CACHE/verified.json (the stat of each array file at its last full check: size, mtime,
ctime, inode) lets it skip reading a file that has not changed since, and ``verify=True`` reads
every file regardless.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import follow_link, load_events, load_session, read_meta
from sonnet_jax.io.outdir import LockedOutput, OutputError, check_output, kind_of, replace_dir, temp_sibling
from sonnet_jax.spec import FEATURE_GROUPS, SOURCE_FPS, WINDOW_SECONDS, FeatureSpec, codiners

CACHE_VERSION = 2
FORMAT = f"sonnet-jax-windows/{CACHE_VERSION}"
FORMAT_PREFIX = "sonnet-jax-windows/"
ARRAYS = ("x", "bite", "label", "session", "diner", "start_frame")
BITE_TIER = "food_to_mouth"
WINDOW_FRAMES_30 = int(round(WINDOW_SECONDS * SOURCE_FPS))  # 180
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


# --------------------------------------------------------------------------------------------- cleaning, bites


def clean_features(features: np.ndarray) -> np.ndarray:
    """(..., n, 173) with NaN/Inf -> model-ready values (see module doc). Returns a new array.

    Infinite values become missing first; the rest is the numpy-only runtime's cleaning, so the
    robot cleans pushed frames exactly as the cache cleans recorded ones."""
    from sonnet_jax.runtime.clean import clean_frames

    f = np.asarray(features, dtype=np.float32)
    if np.isinf(f).any():
        f = np.where(np.isinf(f), np.float32(np.nan), f)
    return clean_frames(f, FEATURE_GROUPS)


def bite_features(bite_start_ms: np.ndarray, end_frame: np.ndarray) -> np.ndarray:
    """float32 (n, 2): (time_since_last_bite s, num_bites) at the 30 fps frames `end_frame`.

    `bite_start_ms`: the diner's food_to_mouth start times (integer ms, any order). A bite counts
    from the first frame whose time reaches its start (start_ms <= frame * 1000 / 30, tested in
    exact integer arithmetic); before the first bite the time is the time since the recording began."""
    b = np.sort(np.asarray(bite_start_ms, dtype=np.int64))
    f = np.asarray(end_frame, dtype=np.int64)
    n = np.searchsorted(b, (100 * f) // 3, side="right")  # b <= floor(100 f / 3)  <=>  3 b <= 100 f
    prev = np.zeros(len(f)) if not len(b) else np.where(n > 0, b[np.maximum(n - 1, 0)] / 1000.0, 0.0)
    return np.stack([f / SOURCE_FPS - prev, n.astype(np.float64)], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------------- reuse key


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except OSError as e:
        raise DataError(f"{path}: cannot be read ({e})") from None
    return h.hexdigest()


def source_key(source: Path, fps: float, groups: tuple[str, ...]) -> dict:
    """What decides a cache's content: every input file's digest (meta.json's content, labels.csv,
    events.csv and each sessions/SS.npz; or the all_samples.npy), the fps, the groups and the cache
    version. A cache is reused only when all of it matches."""
    source = Path(source)
    if source.is_dir():
        meta = read_meta(source)
        src = {
            "kind": "sessions",
            "meta": meta,
            "labels_sha256": _file_hash(source / "labels.csv"),
            "events_sha256": _file_hash(source / "events.csv"),
            "sessions_sha256": {s: _file_hash(source / "sessions" / f"{s}.npz") for s in meta["sessions"]},
        }
    else:
        src = {"kind": "all_samples", "sha256": _file_hash(source)}
    key = {"version": CACHE_VERSION, "source": src, "fps": float(fps), "groups": list(groups)}
    key["key"] = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    return key


def default_cache_dir(
    source: Path, fps: float, groups: tuple[str, ...], root: Path = Path("data_cache"), key: str | None = None
) -> Path:
    """data_cache/windows-NAME-FPSfps-KEY12 (`key`: the source_key already computed, if any)."""
    k = (key or source_key(source, fps, groups)["key"])[:12]
    return root / f"windows-{Path(source).name}-{fps:g}fps-{k}"


def check_fps(fps) -> float:
    """A window frame rate: a finite number > 0 (30 / fps is checked against the source later)."""
    try:
        f = float(fps)
    except (TypeError, ValueError):
        raise ValueError(f"fps must be a number, got {fps!r}") from None
    if not math.isfinite(f) or f <= 0:
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    return f


# --------------------------------------------------------------------------------------------- build


def build_windows(
    source: str | os.PathLike,
    out: str | os.PathLike | None = None,
    *,
    fps: float = 15.0,
    drop: tuple[str, ...] = (),
    force: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    wait: bool = False,
) -> Path:
    """Build (or reuse) the window cache of a sessions directory or an `all_samples.npy`.

    Output policy (sonnet_jax.io.outdir): `out` must be new, empty, or a window cache; it may not be,
    hold or lie inside the source. A cache with the same reuse key is reused (after its cheap
    checks; a damaged one is rebuilt); a cache of other inputs or settings is replaced only with
    ``overwrite`` (``force`` rebuilds even a matching cache). Nothing else is ever deleted.
    A symbolic link `out` to a folder is followed: the cache is built where it points.
    Under the folder's lock (``wait``: wait for another builder instead of refusing), arrays are
    written into a temporary sibling ``.tmp-NAME-PID``, manifest last, then swapped in with two
    renames: a killed build leaves no folder that looks like a cache, and its temporary folder is
    removed on the next start.
    """
    source = Path(source)
    fps = check_fps(fps)
    if not source.exists():
        raise DataError(f"{source}: no such sessions directory or all_samples.npy")
    if kind_of(source) == "windows":
        raise DataError(
            f"{source}: is a window cache already (pass it to loso/sweep as it is, or check it with "
            "`sonnet-jax windows CACHE --verify`)"
        )
    spec = FeatureSpec.from_drop(tuple(d for d in drop if d != "bite"), fps=fps)
    groups = spec.groups
    if out is not None:  # refuse a wrong --out before reading (hashing) the inputs
        out = follow_link(Path(out))
        check_output(out, "windows", protect=(source,), what="the window cache")
    key = source_key(source, fps, groups)
    if out is None:
        out = follow_link(default_cache_dir(source, fps, groups, key=key["key"]))
        check_output(out, "windows", protect=(source,), what="the window cache")
    with LockedOutput(out, "windows", wait=wait):
        if check_output(out, "windows", protect=(source,), what="the window cache") == "same" and not force:
            old = _peek_manifest(out)
            if old.get("key") == key["key"]:
                try:
                    load_windows(out)
                    return out
                except DataError as e:
                    warnings.warn(
                        f"{out}: the cache matches its inputs but is damaged ({e}); rebuilding it", stacklevel=2
                    )
            elif not overwrite:
                raise OutputError(
                    f"{out}: holds a window cache of other inputs or settings "
                    f"({_key_difference(old, key)}); pass --overwrite to replace it, "
                    "or choose another --out"
                )
        tmp = temp_sibling(out)
        t0 = time.perf_counter()
        try:
            if source.is_dir():
                info = _build_from_sessions(source, tmp, spec, progress)
            else:
                info = _build_from_samples(source, tmp, spec)
            _write_manifest(tmp, source, key, spec, info, t0)
            replace_dir(tmp, out, "windows")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out


def _key_difference(old: dict, key: dict) -> str:
    if old.get("format") != FORMAT:
        return f"format {old.get('format')!r}, built by another sonnet-jax version; this one writes {FORMAT!r}"
    diff = []
    if old.get("fps") != key["fps"]:
        diff.append(f"fps {old.get('fps')} -> {key['fps']}")
    if (old.get("feature_spec") or {}).get("groups") != key["groups"]:
        diff.append(f"groups {(old.get('feature_spec') or {}).get('groups')} -> {key['groups']}")
    if old.get("source") != key["source"]:
        diff.append(f"source files differ from {key['source'].get('kind')} input")
    return ", ".join(diff) or "reuse key differs"


def _peek_manifest(cache: Path) -> dict:
    try:
        d = json.loads((cache / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return {}
    return d if isinstance(d, dict) else {}


def _count_nonfinite(a: np.ndarray) -> dict:
    return {"nan": int(np.isnan(a).sum()), "inf": int(np.isinf(a).sum())}


def _build_from_sessions(root: Path, tmp: Path, spec: FeatureSpec, progress: bool) -> dict:
    meta = read_meta(root)
    src_fps = float(meta["fps"])
    step = src_fps / spec.fps
    if abs(step - round(step)) > 1e-9 or step < 1:
        raise DataError(
            f"{root}: cannot resample {src_fps:g} fps sessions to {spec.fps:g} fps "
            "(need an integer ratio: --fps must divide the source rate)"
        )
    step = int(round(step))
    labels = read_label_table(root / "labels.csv")
    events = load_events(root)
    known = set(meta["sessions"])
    unknown = sorted(set(labels["Session Number"]) - known)
    if unknown:
        raise DataError(f"{root / 'labels.csv'}: unknown session id(s) {unknown} (sessions here: {sorted(known)})")
    if not len(labels):
        raise DataError(
            f"{root / 'labels.csv'}: no windows to cut (the label table has no rows with Start Frame >= 0; "
            "events without food_lifted annotations give none)"
        )
    labels = labels.sort_values(["Session Number", "Name", "Start Frame"], kind="stable").reset_index(drop=True)
    n, T = len(labels), spec.frames
    cols = np.array(spec.columns())
    x = np.lib.format.open_memmap(tmp / "x.npy", mode="w+", dtype=np.float32, shape=(n, 3, T, len(cols)))
    bite = np.zeros((n, 2), np.float32)
    win_src = int(round(spec.window_seconds * src_fps))
    bites = events[events["tier"] == BITE_TIER]
    bite_ms = {d: g["start_ms"].to_numpy(np.int64) for d, g in bites.groupby("diner")}
    imported_inf = meta.get("inf_read_as_missing") or {}
    dropped_speaking, nonfinite, no_bites = [], {}, []
    it = labels.groupby("Session Number", sort=True)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=labels["Session Number"].nunique(), desc="windows", unit="session")
    row = 0
    for sess, lab in it:
        s = load_session(root, sess)
        if abs(s.fps - src_fps) > 1e-9:
            raise DataError(f"{root / 'sessions' / f'{sess}.npz'}: fps {s.fps:g}, but meta.json says {src_fps:g}")
        counts = _count_nonfinite(s.features)
        counts["inf"] += int(imported_inf.get(sess, 0))
        nonfinite[sess] = counts
        if counts["inf"]:
            warnings.warn(
                f"{root / 'sessions' / f'{sess}.npz'}: {counts['inf']} infinite feature value(s) treated as missing",
                stacklevel=3,
            )
        feats = clean_features(s.features)
        start30 = lab["Start Frame"].to_numpy(np.int64)
        start_src = np.round(start30 * src_fps / SOURCE_FPS).astype(np.int64)
        past = (start_src + win_src > s.n_frames) | (start_src < 0)
        if past.any():
            raise DataError(
                f"{root / 'labels.csv'}: window at Start Frame {start30[past][0]} of session {sess} runs "
                f"past the recording ({s.n_frames} frames at {src_fps:g} fps)"
            )
        idx = start_src[:, None] + np.arange(0, win_src, step)[None, :T]
        for pos in (1, 2, 3):
            m = (lab["Person Number"] == pos).to_numpy()
            if not m.any():
                continue
            rows = np.nonzero(m)[0] + row
            for j, p in enumerate((pos, *codiners(pos))):
                x[rows, j] = feats[p - 1][idx[m]][:, :, cols]
            diner = f"{sess}_{pos}"
            if diner not in bite_ms:
                no_bites.append(diner)
            # label frames are 30 fps indices: the last frame's time does not depend on the source fps
            bite[rows] = bite_features(bite_ms.get(diner, np.zeros(0, np.int64)), start30[m] + WINDOW_FRAMES_30 - 1)
        if not s.has_speaking:
            dropped_speaking.append(sess)
        row += len(lab)
    x.flush()
    del x
    if no_bites:
        names = ", ".join(no_bites[:6]) + (", ..." if len(no_bites) > 6 else "")
        warnings.warn(
            f"{root / 'events.csv'}: no {BITE_TIER} annotations for {len(no_bites)} diner(s) with windows "
            f"({names}): their num_bites stays 0 and time_since_last_bite is the time since the recording "
            "began",
            stacklevel=3,
        )
    np.save(tmp / "bite.npy", bite)
    np.save(tmp / "label.npy", labels["label"].to_numpy(np.int8))
    np.save(tmp / "session.npy", labels["Session Number"].to_numpy().astype("<U2"))
    np.save(tmp / "diner.npy", labels["Name"].to_numpy().astype("<U4"))
    np.save(tmp / "start_frame.npy", labels["Start Frame"].to_numpy(np.int64))
    return {
        "sessions_without_speaking": dropped_speaking,
        "source_fps": src_fps,
        "nonfinite_per_session": nonfinite,
        "diners_without_bites": no_bites,
    }


def _build_from_samples(path: Path, tmp: Path, spec: FeatureSpec) -> dict:
    from sonnet_jax.data.formats import load_all_samples

    report: dict = {}
    d = load_all_samples(path, fps=spec.fps, report=report)
    if not len(d["label"]):
        raise DataError(f"{path}: no samples with start_frame >= 0: nothing to cache")
    cols = np.array(spec.columns())
    n, T = d["x"].shape[0], d["x"].shape[2]
    x = np.lib.format.open_memmap(tmp / "x.npy", mode="w+", dtype=np.float32, shape=(n, 3, T, len(cols)))
    for i in range(0, n, 512):  # cleaned in chunks: all_samples.npy is large already
        x[i : i + 512] = clean_features(d["x"][i : i + 512])[..., cols]
    x.flush()
    del x
    np.save(tmp / "bite.npy", d["bite"].astype(np.float32))
    np.save(tmp / "label.npy", d["label"].astype(np.int8))
    np.save(tmp / "session.npy", np.asarray(d["session"]).astype("<U2"))
    np.save(tmp / "diner.npy", np.asarray(d["diner"]).astype("<U4"))
    np.save(tmp / "start_frame.npy", np.asarray(d["start_frame"], dtype=np.int64))
    return {
        "sessions_without_speaking": report["sessions_without_speaking"],
        "source_fps": SOURCE_FPS,
        "nonfinite_per_session": report["nonfinite_per_session"],
        "diners_without_bites": [],
    }


# --------------------------------------------------------------------------------------------- manifest


def _json_digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _array_entry(path: Path) -> dict:
    a = np.load(path, mmap_mode="r")
    digest, bad, _ = _scan_array(path)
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


# --------------------------------------------------------------------------------------------- integrity

STAMP = "verified.json"  # the last full check's file stats (see _check_integrity)
STAMP_FORMAT = "sonnet-jax-windows-verified/1"
_SCAN_CHUNK = 8 << 20
# A file changed less than this before the stamp was written is not trusted by the stamp ("racy":
# a write within one tick of the file system's clock may leave its times unchanged); it is scanned again.
_RACY_NS = 2_000_000_000


def _scan_array(path: Path) -> tuple[str, int, int]:
    """One read of an .npy file: (sha256 of the whole file, number of non-finite values, flat index
    of the first one or -1). Only float arrays can hold non-finite values."""
    h = hashlib.sha256()
    bad, first, seen = 0, -1, 0
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read_header:
                raise ValueError(f".npy format version {version} (this build writes 1.0 or 2.0)")
            _, _, dtype = read_header[version](fh)
            offset = fh.tell()
            fh.seek(0)
            h.update(fh.read(offset))
            floating = dtype.kind == "f"
            step = _SCAN_CHUNK - _SCAN_CHUNK % dtype.itemsize if dtype.itemsize else _SCAN_CHUNK
            for chunk in iter(lambda: fh.read(step), b""):
                h.update(chunk)
                if floating:
                    a = np.frombuffer(chunk, dtype=dtype, count=len(chunk) // dtype.itemsize)
                    ok = np.isfinite(a)
                    if not ok.all():
                        k = np.flatnonzero(~ok)
                        first = seen + int(k[0]) if first < 0 else first
                        bad += len(k)
                    seen += len(a)
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot be read ({e})") from None
    return h.hexdigest(), bad, first


def _file_stats(cache: Path) -> dict:
    out = {}
    for a in ARRAYS:
        st = os.stat(cache / f"{a}.npy")
        out[a] = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev]
    return out


def _trusted_arrays(cache: Path, stats: dict, manifest_sha: str) -> set[str]:
    """The arrays the stamp vouches for: unchanged since the last full check (size, mtime, ctime,
    inode and device equal; the ctime changes on any write and cannot be set back), written well
    before the stamp, and under the same manifest.json."""
    p = cache / STAMP
    try:
        stamp = json.loads(p.read_text(encoding="utf-8"))
        stamp_ns = p.stat().st_mtime_ns
    except (OSError, ValueError, UnicodeDecodeError):
        return set()
    if not isinstance(stamp, dict) or stamp.get("format") != STAMP_FORMAT or stamp.get("manifest") != manifest_sha:
        return set()
    old = stamp.get("arrays")
    if not isinstance(old, dict):
        return set()
    return {a for a in ARRAYS if old.get(a) == stats[a] and stats[a][2] + _RACY_NS < stamp_ns}


def _write_stamp(cache: Path, stats: dict, manifest_sha: str) -> None:
    """Record a passed full check (quietly skipped where the cache is read-only)."""
    tmp = cache / f".{STAMP}.tmp-{os.getpid()}"
    try:
        tmp.write_text(json.dumps({"format": STAMP_FORMAT, "manifest": manifest_sha, "arrays": stats}), "utf-8")
        os.replace(tmp, cache / STAMP)
    except OSError:
        tmp.unlink(missing_ok=True)


def _check_integrity(cache: Path, m: dict, verify: bool) -> None:
    """Each array's sha256 against the manifest and every float array's values finite: one read of
    each file, skipped for the files a valid stamp vouches for (never with ``verify``)."""
    manifest_sha = _file_hash(cache / "manifest.json")
    stats = _file_stats(cache)  # taken before the reads: a write during the check leaves the stamp invalid
    trusted = set() if verify else _trusted_arrays(cache, stats, manifest_sha)
    if trusted == set(ARRAYS):
        return
    for a in ARRAYS:
        if a in trusted:
            continue
        p = cache / f"{a}.npy"
        e = m["arrays"][a]
        digest, bad, first = _scan_array(p)
        if bad:
            row = int(np.prod(e["shape"][1:], dtype=np.int64)) or 1
            raise DataError(
                f"{p}: array {a!r} of the window cache {cache} holds {bad} non-finite value(s) (NaN or Inf; "
                f"first in window {first // row}), which a build never writes"
                + ("" if digest == e["sha256"] else f", and its sha256 does not match 'arrays.{a}.sha256'")
                + ": the cache is damaged; rebuild it with `sonnet-jax windows SOURCE --out CACHE --force`"
            )
        if digest != e["sha256"]:
            raise DataError(
                f"{p}: content differs from the build (array {a!r} of the window cache {cache}: sha256 does not "
                f"match 'arrays.{a}.sha256'); rebuild it with `sonnet-jax windows SOURCE --out CACHE --force`"
            )
    _write_stamp(cache, stats, manifest_sha)


def _write_manifest(tmp: Path, source: Path, key: dict, spec: FeatureSpec, info: dict, t0: float) -> None:
    sess = np.load(tmp / "session.npy")
    lab = np.load(tmp / "label.npy")
    stats = _file_stats(tmp)  # before the digests are read: the stamp of this build's own full check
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
    manifest["fields_sha256"] = {k: _json_digest(v) for k, v in manifest.items()}
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True), encoding="utf-8")
    _write_stamp(tmp, stats, _file_hash(tmp / "manifest.json"))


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
        if digests[k] != _json_digest(v):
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
    its float arrays (_check_integrity: one read of each file, skipped for a file unchanged since
    the last full check, which `verified.json` records). ``verify=True`` reads every file again."""
    cache = Path(cache)
    manifest = read_manifest(cache)
    _check_layout(cache, manifest)
    arrays = _open_arrays(cache, manifest, mmap)
    _check_contents(cache, manifest, arrays)
    _check_integrity(cache, manifest, verify)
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
        widths = dict(FEATURE_GROUPS)
        offs, o = {}, 0
        for g in have:
            offs[g] = o
            o += widths[g]
        cols = np.concatenate([np.arange(offs[g], offs[g] + widths[g]) for g in spec.groups])
        w.x = np.ascontiguousarray(w.x[..., cols])
    return w, spec


# --------------------------------------------------------------------------------------------- reference bite slip
def reference_order(label: np.ndarray) -> np.ndarray:
    """The window order of the reference's arrays (src/models/data_utils.py reads all_samples.npy, whose
    samples are all positives, then all negatives): this cache's windows, positives first, each class in
    cache order."""
    return np.argsort(-np.asarray(label).astype(np.int64), kind="stable")


def reference_bite_source(label: np.ndarray, test_idx: np.ndarray) -> np.ndarray:
    """(N,) int: the window whose bite features each window gets under ``data.bite_alignment="reference"``
    in the LOSO fold whose test windows are ``test_idx``.

    The reference (src/models/interleaved_net.py) takes the fold's training windows F (every window not
    in the test session, in its array order R) and splits ``range(len(F))`` into training and validation
    indices k; their features are ``X[F][k]`` but their bite features ``global_feats[k]``, i.e. those of
    R[k], the k-th window overall. So window F[k] gets the bites of R[k], whichever side of the split k
    falls on, and the test windows (``global_feats[test ids]``) keep their own."""
    R = reference_order(label)
    F = R[~np.isin(R, np.asarray(test_idx))]
    src = np.arange(len(R))
    src[F] = R[: len(F)]
    return src
