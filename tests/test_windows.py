import json

import numpy as np
import pytest

from sonnet_jax.data import windows as W
from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import DataError
from sonnet_jax.spec import FeatureSpec, codiners, group_slices


def test_cache_matches_direct_slicing(sessions_dir, tmp_path):
    root, sessions, events = sessions_dir
    out = W.build_windows(root, tmp_path / "cache", fps=5.0)
    w, spec = W.load_windows(out)
    labels = read_label_table(root / "labels.csv")
    assert len(w) == len(labels) and w.x.shape[1:] == (3, 30, 173)
    rng = np.random.default_rng(1)
    by_id = {s.session: W.clean_features(s.features) for s in sessions}
    for i in rng.choice(len(w), 12, replace=False):
        s, pos = w.session[i], int(w.diner[i][3])
        start10 = int(round(w.start_frame[i] * 10 / 30))
        idx = start10 + np.arange(0, 60, 2)
        for j, p in enumerate((pos,) + codiners(pos)):
            np.testing.assert_array_equal(w.x[i, j], by_id[s][p - 1, idx])
        lifted = np.sort(events[(events.diner == w.diner[i]) & (events.tier == "food_lifted")].start_ms / 1000.0)
        t_end = (w.start_frame[i] + 179) / 30.0
        before = lifted[lifted < t_end]
        assert w.bite[i, 1] == len(before)
        expect = t_end - (before.max() if len(before) else 0.0)
        assert w.bite[i, 0] == pytest.approx(expect, abs=1e-4)
    assert not np.isnan(np.asarray(w.x)).any()
    pos_rows = w.label == 1
    # a positive window ends where its food_lifted starts: that bite is not yet counted
    assert (w.bite[pos_rows, 0] > 0).all()


def test_rtgene_gap_interpolated_and_openpose_zero():
    f = np.ones((3, 10, 173), np.float32)
    sl = group_slices()
    f[0, :, sl["gaze"].start] = np.arange(10)
    f[0, 3:6, sl["gaze"].start] = np.nan
    f[1, 2, sl["body"]] = np.nan
    c = W.clean_features(f)
    np.testing.assert_allclose(c[0, :, sl["gaze"].start], np.arange(10))
    assert (c[1, 2, sl["body"]] == 0).all()


def test_reuse_and_rebuild(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    m1 = (out / "manifest.json").stat().st_mtime_ns
    W.build_windows(root, tmp_path / "c", fps=5.0)
    assert (out / "manifest.json").stat().st_mtime_ns == m1  # reused
    W.build_windows(root, tmp_path / "c", fps=10.0)          # other fps: rebuilt in place
    man = json.loads((out / "manifest.json").read_text())
    assert man["fps"] == 10.0 and man["frames"] == 60


def test_killed_build_leaves_no_cache(sessions_dir, tmp_path, monkeypatch):
    root, _, _ = sessions_dir

    real = W.bite_features
    calls = {"n": 0}

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt("killed")
        return real(*a, **k)

    monkeypatch.setattr(W, "bite_features", dying)
    with pytest.raises(KeyboardInterrupt):
        W.build_windows(root, tmp_path / "c", fps=5.0)
    assert not (tmp_path / "c").exists()
    assert not list(tmp_path.glob(".tmp-*"))
    with pytest.raises(DataError, match="not a window cache"):
        W.load_windows(tmp_path / "c")
    monkeypatch.setattr(W, "bite_features", real)
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    assert (out / "manifest.json").exists()


def test_stale_temp_folder_is_removed(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    stale = tmp_path / ".tmp-c-99999"
    stale.mkdir()
    (stale / "x.npy").write_bytes(b"half")
    W.build_windows(root, tmp_path / "c", fps=5.0)
    assert not stale.exists()


def test_feature_drop_and_speaking_sessions(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    full, _ = W.load_windows(out, FeatureSpec.from_drop((), fps=5.0))
    assert "03" not in full.sessions  # speaking used -> the session without speaking status is dropped
    nosp, spec = W.load_windows(out, FeatureSpec.from_drop(("speaking",), fps=5.0))
    assert "03" in nosp.sessions and nosp.x.shape[-1] == 172 and spec.width == 172
    bf, spec = W.load_windows(out, FeatureSpec.from_drop(("body_face", "speaking"), fps=5.0))
    assert bf.x.shape[-1] == 4
    i = 0
    np.testing.assert_array_equal(bf.x[i], nosp.x[i][..., 168:172])
    # a cache built without a group cannot serve a run that needs it
    small = W.build_windows(root, tmp_path / "small", fps=5.0, drop=("body_face",))
    with pytest.raises(DataError, match="no \\['body'"):
        W.load_windows(small, FeatureSpec.from_drop((), fps=5.0))
    with pytest.raises(DataError, match="fps"):
        W.load_windows(out, FeatureSpec.from_drop((), fps=15.0))


def test_bad_sources(tmp_path, sessions_dir):
    root, _, _ = sessions_dir
    with pytest.raises(DataError, match="no such"):
        W.build_windows(tmp_path / "nope", tmp_path / "c")
    with pytest.raises(DataError, match="integer ratio"):
        W.build_windows(root, tmp_path / "c", fps=3.0)
    # a label table naming a session without features
    lab = (root / "labels.csv").read_text().splitlines()
    lab.append(lab[-1].split(",", 1)[0] + "9,99_1,99,1,300,1")
    (root / "labels.csv").write_text("\n".join(lab) + "\n")
    with pytest.raises(DataError, match="unknown session"):
        W.build_windows(root, tmp_path / "c", fps=5.0)
