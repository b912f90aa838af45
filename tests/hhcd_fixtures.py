"""Fixture writers for the real HHCD file layouts, as the reference pipeline (empriselab/social-dining,
src/preprocessing/*.ipynb) reads them, plus independent re-computations used as test oracles.

Nothing here calls the code under test: the per-frame bite features follow the reference's own
frame loop (extract_time_features / extract_count_features), not sonnet_jax.data.windows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.spec import BODY25_KEEP, FEATURE_GROUPS

# The reference window builder's (left, right) seats for a target at seat 1, 2, 3 (how its
# all_samples.npy names the co-diners): a fact of the file layout, written out here on purpose.
REFERENCE_SIDES = {1: (3, 2), 2: (1, 3), 3: (2, 1)}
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


# ----------------------------------------------------------------------------------------- OpenPose


def person(rng, zero_body=(), zero_face=()):
    """Random OpenPose person: values on a 0.5 grid (exact in float32), confidences in (0, 1]."""
    body = np.column_stack(
        [rng.integers(-300, 1600, 25) / 2, rng.integers(-200, 900, 25) / 2, rng.integers(1, 10, 25) / 10]
    )
    face = np.column_stack(
        [rng.integers(-200, 900, 70) / 2, rng.integers(-200, 900, 70) / 2, rng.integers(1, 10, 70) / 10]
    )
    body[list(zero_body)] = 0.0
    face[list(zero_face)] = 0.0
    return body, face


def write_openpose(d: Path, diner: str, people, *, name_fmt="{diner}_{i:012d}_keypoints.json"):
    """One JSON per frame. people: None (no detection), (body (25,3), face (70,3)), or (body, None)
    for a frame whose face list is empty."""
    d.mkdir(parents=True, exist_ok=True)
    for i, p in enumerate(people):
        doc = {"version": 1.3, "people": []}
        if p is not None:
            doc["people"].append(
                {
                    "person_id": [-1],
                    "pose_keypoints_2d": p[0].ravel().tolist(),
                    "face_keypoints_2d": [] if p[1] is None else p[1].ravel().tolist(),
                    "hand_left_keypoints_2d": [],
                    "hand_right_keypoints_2d": [],
                }
            )
        (d / name_fmt.format(diner=diner, i=i)).write_text(json.dumps(doc))
    return d


def expected_openpose_row(p):
    """168 values: body x, body y (kept points), face x, face y; NaN for missing points."""
    if p is None:
        return np.full(168, np.nan)
    body, face = p
    b = body[list(BODY25_KEEP)].copy()
    b[b[:, 2] == 0, :2] = np.nan
    if face is None:
        f = np.full((70, 3), np.nan)
    else:
        f = face.copy()
        f[f[:, 2] == 0, :2] = np.nan
    return np.concatenate([b[:, 0], b[:, 1], f[:, 0], f[:, 1]])


# ----------------------------------------------------------------------------------------- RT-GENE


def write_rtgene(path: Path, diner: str, frames, gaze, head, *, names: str = "plain", index: bool = False):
    """RT-GENE CSV: `name` a plain frame number (what the reference reads with int(name)) or
    '{diner}_{frame:05d}'; gaze and headpose as '[a, b]' text."""

    def name(f):
        return str(int(f)) if names == "plain" else f"{diner}_{int(f):05d}"

    rows = [
        {"name": name(f), "gaze": f"[{g[0]}, {g[1]}]", "headpose": f"[{h[0]}, {h[1]}]"}
        for f, g, h in zip(frames, gaze, head)
    ]
    pd.DataFrame(rows, columns=["name", "gaze", "headpose"]).to_csv(path, index=index)
    return path


# ----------------------------------------------------------------------------------------- ELAN


def write_eaf(path: Path, tiers: dict, all_tiers=True):
    import pympi

    e = pympi.Elan.Eaf()
    for t in EAF_TIERS if all_tiers else ():
        e.add_tier(t)
    for t, anns in tiers.items():
        if t not in e.get_tier_names():
            e.add_tier(t)
        for a in anns:
            e.add_annotation(t, *a)
    e.to_file(str(path))
    return path


# ----------------------------------------------------------------------------------------- bite oracle


def reference_time_count(starts_ms, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Per 30 fps frame k: (seconds since the start of the last annotation that started at or
    before k / 30, or since the recording began; number of such annotations), by a plain loop over
    frames as the reference's feature tables do."""
    starts = sorted(float(s) / 1000.0 for s in starts_ms)
    since, count = np.empty(n_frames), np.empty(n_frames)
    j, last = 0, 0.0
    for k in range(n_frames):
        t = k / 30.0
        while j < len(starts) and starts[j] <= t:
            last = starts[j]
            j += 1
        since[k], count[k] = t - last, j
    return since, count


# ----------------------------------------------------------------------------------------- all_samples.npy


def reference_samples(features: dict, events: pd.DataFrame, labels: pd.DataFrame, status: dict) -> list[dict]:
    """all_samples.npy's list of dicts, built the way the reference's map_samples_to_labels does.

    features: session -> float (3, n, 173) at 30 fps (rows = seats 1, 2, 3); status: session ->
    seat-status array (None: no speaking, the reference stores None). One dict per label row."""
    widths = dict(FEATURE_GROUPS)
    offs, o = {}, 0
    for g, w in FEATURE_GROUPS:
        offs[g] = o
        o += w
    out = []
    for _, r in labels.iterrows():
        sess, seat, start = r["Session Number"], int(r["Person Number"]), int(r["Start Frame"])
        f = features[sess]
        n = f.shape[1]
        left, right = REFERENCE_SIDES[seat]

        def side(q):
            d = {
                g: f[q - 1, start : start + 180, offs[g] : offs[g] + widths[g]].astype(float)
                for g in ("body", "face", "gaze", "headpose")
            }
            st = status.get(sess)
            d["speaking"] = None if st is None else np.array(st == q)[start : start + 180].reshape(-1, 1)
            diner = f"{sess}_{q}"
            ev = events[events["diner"] == diner]
            tb, nb = reference_time_count(ev.loc[ev["tier"] == "food_to_mouth", "start_ms"], n)
            tl, nl = reference_time_count(ev.loc[ev["tier"] == "food_lifted", "start_ms"], n)
            d["time_since_last_bite"], d["num_bites"] = (
                tb[start : start + 180],
                nb[start : start + 180].astype(np.int64),
            )
            d["time_since_last_lifted"], d["num_lifted"] = tl[start : start + 180], nl[start : start + 180]
            return d

        out.append(
            {
                "main": side(seat),
                "left": side(left),
                "right": side(right),
                "label": np.int64(r["label"]),
                "main_id": f"{sess}_{seat}",
                "start_frame": np.int64(start),
            }
        )
    return out


def save_samples(path: Path, samples: list) -> Path:
    """np.save of the Python list of dicts, as the reference writes all_samples.npy."""
    np.save(path, samples, allow_pickle=True)
    return path


# ----------------------------------------------------------------------------------------- whole inputs


def sample_entry(rng, main_id, start, label, short_left=0, flat_speaking=True):
    """One all_samples.npy entry (main/left/right feature dicts of 180 frames at 30 fps, label,
    main_id, start_frame) with random features; `short_left` frames fewer on the left side."""

    def side(n=180):
        d = {}
        for name, w in FEATURE_GROUPS:
            a = rng.integers(-100, 100, (n, w)) / 4
            d[name] = a[:, 0].copy() if (w == 1 and flat_speaking) else a
        d["speaking"] = (d["speaking"] > 0).astype(float)
        d["time_since_last_bite"] = np.arange(n) / 30.0 + 2.0
        d["time_since_start"] = np.arange(n) / 30.0 + 100.0
        d["num_bites"] = np.full(n, 7.0)
        return d

    return {
        "main_id": main_id,
        "start_frame": start,
        "label": label,
        "main": side(),
        "left": side(180 - short_left),
        "right": side(),
    }


N07 = 800  # 26.7 s at 30 fps: room for one negative window


def build_real(root, sessions=("07", "09"), n=N07):
    """Real-HHCD raw files under `root` (openpose/, rtgene/, speaking/ except session 09, eaf/) for
    `sessions`, `n` frames each; returns {diner: (people, rtgene frames, gaze, head, speaking)}."""
    rng = np.random.default_rng(7)
    truth = {}
    lifts = {1: [(7000, 7300, "fork"), (26000, 26500, "spoon")], 2: [(9000, 9100, "hand")], 3: []}
    for s in sessions:
        for pos in (1, 2, 3):
            d = f"{s}_{pos}"
            people = [None if (i % 50 == 7) else person(rng, zero_body=(1,) if i % 3 == 0 else ()) for i in range(n)]
            write_openpose(root / "openpose" / d, d, people)
            frames = [f for f in range(n) if f % 40 != 5]
            gaze = rng.integers(-40, 40, (len(frames), 2)) / 64
            head = rng.integers(-100, 100, (len(frames), 2)) / 32
            (root / "rtgene").mkdir(parents=True, exist_ok=True)
            write_rtgene(root / "rtgene" / f"{d}.csv", d, frames, gaze, head, names="video", index=True)
            sp = (rng.random(n) > 0.6).astype(float)
            if s != "09":
                (root / "speaking").mkdir(parents=True, exist_ok=True)
                if pos == 2:
                    np.save(root / "speaking" / f"{d}.npy", sp[: n - 5])  # 5 frames short: padded + warning
                else:
                    pd.DataFrame({"frame": np.arange(n), "speaking": sp.astype(int)}).to_csv(
                        root / "speaking" / f"{d}.csv", index=False
                    )
            (root / "eaf").mkdir(parents=True, exist_ok=True)
            write_eaf(root / "eaf" / f"{d}.eaf", {"food_lifted": lifts[pos], "mouth_open": [(6700, 6900, "")]})
            truth[d] = (people, frames, gaze, head, sp)
    return truth


def real_roots(root):
    """import_real's root arguments for the files build_real wrote under `root`."""
    return dict(
        openpose_root=root / "openpose",
        rtgene_root=root / "rtgene",
        speaking_root=root / "speaking",
        eaf_root=root / "eaf",
    )


def tiny_real(root, n=200):
    """build_real for session 07 alone, `n` frames."""
    return build_real(root, sessions=("07",), n=n)
