"""Shared fixtures: a small hand-made sessions directory (independent of the generator)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.labels import derive_labels
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.spec import FRAME_WIDTH, group_slices


def make_sessions(root, *, n_sessions=4, minutes=1.5, fps=10.0, seed=0, no_speaking=("03",)):
    """Random features (with NaN gaps) and regular food_lifted events; returns (root, sessions, events)."""
    rng = np.random.default_rng(seed)
    sessions, rows = [], []
    sl = group_slices()
    for i in range(1, n_sessions + 1):
        sid = f"{i:02d}"
        n = int(minutes * 60 * fps)
        f = rng.normal(100, 20, size=(3, n, FRAME_WIDTH)).astype(np.float32)
        f[..., sl["speaking"]] = rng.random((3, n, 1)) < 0.3
        f[0, 10:15, sl["gaze"]] = np.nan  # RT-GENE gap
        f[1, 20:25, : sl["face"].stop] = np.nan  # OpenPose miss
        has_sp = sid not in no_speaking
        if not has_sp:
            f[..., sl["speaking"]] = np.nan
        sessions.append(Session(sid, fps, f, has_speaking=has_sp))
        for pos in (1, 2, 3):
            t = 8.0 + rng.uniform(0, 3)
            while t < minutes * 60 - 1:
                ms = int(t * 1000)
                rows.append((sid, f"{sid}_{pos}", "food_lifted", ms, ms + 500, "fork"))
                t += rng.choice([4.0, 7.0, 25.0, 31.0]) + rng.uniform(0, 2)
    events = pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    n30 = {s.session: int(s.n_frames * 30 / fps) for s in sessions}
    labels = derive_labels(events, n_frames=n30)
    write_sessions_dir(root, sessions, events, labels, source="test", params={"seed": seed})
    return root, sessions, events


@pytest.fixture
def sessions_dir(tmp_path):
    return make_sessions(tmp_path / "sessions")
