"""The window cache: precomputed, memory-mapped arrays that every trainer reads.

    CACHE/manifest.json   written last; a cache without it is not a cache
    CACHE/x.npy           float32 (N, 3, T, W): diners (target, left, right), T frames at `fps`, W kept columns
    CACHE/bite.npy        float32 (N, 2): time_since_last_bite (s), num_bites, at the window's last frame
    CACHE/label.npy       int8 (N,)
    CACHE/session.npy     <U2 (N,)    "07"
    CACHE/diner.npy       <U4 (N,)    "07_2" (the target)
    CACHE/start_frame.npy int64 (N,)  30 fps index of the window's first frame (label table's Start Frame)

Cleaning applied when windows are cut from sessions (the reference pipeline's choices):
RT-GENE gaps (gaze, head pose) are interpolated linearly over time (edges hold the nearest
value); missing OpenPose points are 0 (what OpenPose writes for "not detected"); missing
speaking status is 0. Bite features: time since the last food_lifted that starts before the
window's last frame (time since the session start when there is none yet) and the number of
such food_lifted events.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import DataError, load_events, load_session, read_meta
from sonnet_jax.spec import FEATURE_GROUPS, NO_SPEAKING_SESSIONS, SOURCE_FPS, FeatureSpec, codiners

CACHE_VERSION = 1
ARRAYS = ("x", "bite", "label", "session", "diner", "start_frame")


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
        return Windows(self.x[idx], self.bite[idx], self.label[idx], self.session[idx], self.diner[idx],
                       self.start_frame[idx], self.manifest)


def clean_features(features: np.ndarray) -> np.ndarray:
    """(3, n, 173) with NaN -> model-ready values (see module doc). Returns a new array.

    The numpy-only runtime's cleaning is the one implementation, so the robot cleans pushed
    frames exactly as the cache cleans recorded ones."""
    from sonnet_jax.runtime.clean import clean_frames
    return clean_frames(features, FEATURE_GROUPS)


def bite_features(lifted_s: np.ndarray, t_end: np.ndarray) -> np.ndarray:
    """(time_since_last_bite, num_bites) at times `t_end` given sorted food_lifted start times (s)."""
    n = np.searchsorted(lifted_s, t_end, side="left")  # events strictly before t_end
    prev = np.where(n > 0, lifted_s[np.maximum(n - 1, 0)], 0.0)
    return np.stack([t_end - prev, n.astype(np.float64)], axis=1).astype(np.float32)


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def source_key(source: Path, fps: float, groups: tuple[str, ...]) -> dict:
    """What decides a cache's content: reused only when all of it matches."""
    source = Path(source)
    if source.is_dir():
        meta = read_meta(source)
        src = {"kind": "sessions", "meta": meta, "labels_sha256": _file_hash(source / "labels.csv"),
               "events_sha256": _file_hash(source / "events.csv")}
    else:
        src = {"kind": "all_samples", "sha256": _file_hash(source)}
    key = {"version": CACHE_VERSION, "source": src, "fps": float(fps), "groups": list(groups)}
    key["key"] = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    return key


def default_cache_dir(source: Path, fps: float, groups: tuple[str, ...], root: Path = Path("data_cache")) -> Path:
    k = source_key(source, fps, groups)["key"][:12]
    return root / f"windows-{Path(source).name}-{fps:g}fps-{k}"


def build_windows(source: str | os.PathLike, out: str | os.PathLike | None = None, *, fps: float = 15.0,
                  drop: tuple[str, ...] = (), force: bool = False, progress: bool = False) -> Path:
    """Build (or reuse) the window cache of a sessions directory or an `all_samples.npy`.

    Atomic: arrays are written into a temporary sibling folder, manifest last, then renamed
    into place; a killed build leaves no folder that looks like a cache.
    """
    source = Path(source)
    if not source.exists():
        raise DataError(f"{source}: no such sessions directory or all_samples.npy")
    spec = FeatureSpec.from_drop(tuple(d for d in drop if d != "bite"), fps=fps)
    groups = spec.groups
    key = source_key(source, fps, groups)
    out = Path(out) if out is not None else default_cache_dir(source, fps, groups)
    if not force and (out / "manifest.json").exists():
        try:
            if json.loads((out / "manifest.json").read_text()).get("key") == key["key"]:
                return out
        except json.JSONDecodeError:
            pass
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".tmp-{out.name}-*"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    tmp.mkdir()
    t0 = time.perf_counter()
    try:
        if source.is_dir():
            info = _build_from_sessions(source, tmp, spec, progress)
        else:
            info = _build_from_samples(source, tmp, spec)
        arrays = {a: np.load(tmp / f"{a}.npy", mmap_mode="r") for a in ARRAYS}
        h = hashlib.sha256()
        for a in ARRAYS:
            h.update(a.encode())
            h.update(np.ascontiguousarray(arrays[a]).tobytes() if a != "x" else b"")
        for i in range(0, len(arrays["x"]), 1024):
            h.update(np.ascontiguousarray(arrays["x"][i:i + 1024]).tobytes())
        sess, lab = arrays["session"], arrays["label"]
        counts = {s: {"windows": int((sess == s).sum()), "positive": int(((sess == s) & (lab == 1)).sum())}
                  for s in sorted(set(sess.tolist()))}
        del arrays
        manifest = {"format": "sonnet-jax-windows/1", "key": key["key"], "source_path": str(source),
                    "source": key["source"], "fps": float(fps), "frames": spec.frames,
                    "feature_spec": {"groups": list(groups), "widths": {g: dict(FEATURE_GROUPS)[g] for g in groups},
                                     "diner_order": ["target", "left", "right"],
                                     "bite": ["time_since_last_bite", "num_bites"]},
                    "n_windows": int(len(lab)), "n_positive": int(lab.sum()), "counts_per_session": counts,
                    "content_sha256": h.hexdigest(), "build_seconds": round(time.perf_counter() - t0, 3), **info}
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True))
        if out.exists():
            old = out.parent / f".tmp-{out.name}-old-{os.getpid()}"
            os.replace(out, old)
            shutil.rmtree(old, ignore_errors=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _build_from_sessions(root: Path, tmp: Path, spec: FeatureSpec, progress: bool) -> dict:
    meta = read_meta(root)
    src_fps = float(meta["fps"])
    step = src_fps / spec.fps
    if abs(step - round(step)) > 1e-9 or step < 1:
        raise DataError(f"{root}: cannot resample {src_fps} fps sessions to {spec.fps} fps (need an integer ratio)")
    step = int(round(step))
    labels = read_label_table(root / "labels.csv")
    events = load_events(root)
    known = set(meta["sessions"])
    unknown = sorted(set(labels["Session Number"]) - known)
    if unknown:
        raise DataError(f"{root / 'labels.csv'}: unknown session id(s) {unknown} (sessions here: {sorted(known)})")
    labels = labels.sort_values(["Session Number", "Name", "Start Frame"], kind="stable").reset_index(drop=True)
    n, T = len(labels), spec.frames
    cols = np.array(spec.columns())
    x = np.lib.format.open_memmap(tmp / "x.npy", mode="w+", dtype=np.float32, shape=(n, 3, T, len(cols)))
    bite = np.zeros((n, 2), np.float32)
    win_src = int(round(spec.window_seconds * src_fps))
    dropped_speaking = []
    it = labels.groupby("Session Number", sort=True)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, total=labels["Session Number"].nunique(), desc="windows", unit="session")
    row = 0
    for sess, lab in it:
        s = load_session(root, sess)
        feats = clean_features(s.features)
        start_src = np.round(lab["Start Frame"].to_numpy() * src_fps / SOURCE_FPS).astype(np.int64)
        if (start_src + win_src > s.n_frames).any() or (start_src < 0).any():
            bad = lab["Start Frame"].to_numpy()[(start_src + win_src > s.n_frames) | (start_src < 0)][0]
            raise DataError(f"{root / 'labels.csv'}: window at Start Frame {bad} of session {sess} runs past the "
                            f"recording ({s.n_frames} frames at {src_fps} fps)")
        idx = start_src[:, None] + np.arange(0, win_src, step)[None, :T]
        for pos in (1, 2, 3):
            m = (lab["Person Number"] == pos).to_numpy()
            if not m.any():
                continue
            left, right = codiners(pos)
            rows = np.nonzero(m)[0] + row
            for j, p in enumerate((pos, left, right)):
                x[rows, j] = feats[p - 1][idx[m]][:, :, cols]
            lifted = np.sort(events.loc[(events["diner"] == f"{sess}_{pos}") & (events["tier"] == "food_lifted"),
                                        "start_ms"].to_numpy(np.float64) / 1000.0)
            # label frames are 30 fps indices; the last frame's time is independent of the source fps
            t_end = (lab["Start Frame"].to_numpy()[m] + int(round(spec.window_seconds * SOURCE_FPS)) - 1) / SOURCE_FPS
            bite[rows] = bite_features(lifted, t_end)
        if not s.has_speaking:
            dropped_speaking.append(sess)
        row += len(lab)
    x.flush()
    del x
    np.save(tmp / "bite.npy", bite)
    np.save(tmp / "label.npy", labels["label"].to_numpy(np.int8))
    np.save(tmp / "session.npy", labels["Session Number"].to_numpy().astype("<U2"))
    np.save(tmp / "diner.npy", labels["Name"].to_numpy().astype("<U4"))
    np.save(tmp / "start_frame.npy", labels["Start Frame"].to_numpy(np.int64))
    return {"sessions_without_speaking": dropped_speaking, "source_fps": src_fps}


def _build_from_samples(path: Path, tmp: Path, spec: FeatureSpec) -> dict:
    from sonnet_jax.data.formats import load_all_samples

    d = load_all_samples(path, fps=spec.fps)
    cols = np.array(spec.columns())
    np.save(tmp / "x.npy", np.ascontiguousarray(d["x"][..., cols], dtype=np.float32))
    np.save(tmp / "bite.npy", d["bite"].astype(np.float32))
    np.save(tmp / "label.npy", d["label"].astype(np.int8))
    np.save(tmp / "session.npy", np.asarray(d["session"]).astype("<U2"))
    np.save(tmp / "diner.npy", np.asarray(d["diner"]).astype("<U4"))
    np.save(tmp / "start_frame.npy", np.asarray(d["start_frame"], dtype=np.int64))
    return {"sessions_without_speaking": list(NO_SPEAKING_SESSIONS), "source_fps": SOURCE_FPS}


def load_windows(cache: str | os.PathLike, spec: FeatureSpec | None = None, *, mmap: bool = True,
                 exclude_sessions: tuple[str, ...] = ()) -> tuple[Windows, FeatureSpec]:
    """Open a cache; with `spec`, select its feature groups (and drop sessions without
    speaking status when speaking is used). Returns the windows and the effective spec."""
    cache = Path(cache)
    mpath = cache / "manifest.json"
    if not mpath.exists():
        raise DataError(f"{cache}: not a window cache (no manifest.json; build it with `sonnet-jax windows`)")
    manifest = json.loads(mpath.read_text())
    arrays = {a: np.load(cache / f"{a}.npy", mmap_mode="r" if mmap and a == "x" else None) for a in ARRAYS}
    have = tuple(manifest["feature_spec"]["groups"])
    fps = float(manifest["fps"])
    raw = spec is None  # no spec: every window as stored
    if raw:
        spec = FeatureSpec(groups=have, fps=fps)
    if abs(spec.fps - fps) > 1e-9:
        raise DataError(f"{cache}: cache is at {fps} fps, the run asks for {spec.fps} fps")
    missing = [g for g in spec.groups if g not in have]
    if missing:
        raise DataError(f"{cache}: cache has no {missing} columns (it holds {list(have)})")
    w = Windows(**arrays, manifest=manifest)
    excl = set(exclude_sessions)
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
