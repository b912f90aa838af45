"""Cutting the window cache (`build_windows`) from a sessions directory or the reference's all_samples.npy.

The cache's layout, manifest and checks are `sonnet_jax.data.cache`'s; this module makes its content.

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

A cache is reused when its reuse key (`source_key`: every input file's digest, the fps, the feature
groups and the cache version) matches.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sonnet_jax.data.cache import BITE_TIER, CACHE_VERSION, FORMAT, check_fps, load_windows, write_manifest
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.formats import load_all_samples
from sonnet_jax.data.integrity import file_sha256
from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import follow_link, load_events, load_session, read_meta
from sonnet_jax.io.outdir import LockedOutput, OutputError, check_output, kind_of, replace_dir, temp_sibling
from sonnet_jax.runtime.clean import clean_frames
from sonnet_jax.spec import FEATURE_GROUPS, SOURCE_FPS, WINDOW_SECONDS, FeatureSpec, codiners

WINDOW_FRAMES_30 = int(round(WINDOW_SECONDS * SOURCE_FPS))  # 180


# --------------------------------------------------------------------------------------------- cleaning, bites


def clean_features(features: np.ndarray) -> np.ndarray:
    """(..., n, 173) with NaN/Inf -> model-ready values (see module doc). Returns a new array.

    Infinite values become missing first; the rest is the numpy-only runtime's cleaning, so the
    robot cleans pushed frames exactly as the cache cleans recorded ones."""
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
            "labels_sha256": file_sha256(source / "labels.csv"),
            "events_sha256": file_sha256(source / "events.csv"),
            "sessions_sha256": {s: file_sha256(source / "sessions" / f"{s}.npz") for s in meta["sessions"]},
        }
    else:
        src = {"kind": "all_samples", "sha256": file_sha256(source)}
    key = {"version": CACHE_VERSION, "source": src, "fps": float(fps), "groups": list(groups)}
    key["key"] = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()
    return key


def default_cache_dir(
    source: Path, fps: float, groups: tuple[str, ...], root: Path = Path("data_cache"), key: str | None = None
) -> Path:
    """data_cache/windows-NAME-FPSfps-KEY12 (`key`: the source_key already computed, if any)."""
    k = (key or source_key(source, fps, groups)["key"])[:12]
    return root / f"windows-{Path(source).name}-{fps:g}fps-{k}"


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
            write_manifest(tmp, source, key, spec, info, t0)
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
