"""The window cache: content (cleaning, co-diner order, food_to_mouth bite features) on both paths
into it, reuse and rebuild, killed builds."""

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data import cache as C
from sonnet_jax.data import windows as W
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.io.outdir import OutputError
from sonnet_jax.spec import FRAME_WIDTH, FeatureSpec, codiners, group_slices
from tests.hhcd_fixtures import reference_samples, reference_time_count, save_samples

SL = group_slices()


def _oracle_bites(events_csv, diner, last_frame, tier="food_to_mouth"):
    """Independent computation from events.csv: the reference's per-frame loop, read at the last frame."""
    ev = pd.read_csv(events_csv, dtype={"session": str, "diner": str})
    starts = ev.loc[(ev["diner"] == diner) & (ev["tier"] == tier), "start_ms"]
    since, count = reference_time_count(starts, last_frame + 1)
    return since[last_frame], count[last_frame]


def _with_bites(sessions_dir, tmp_path, seed=3):
    """The conftest sessions plus food_to_mouth annotations 0.5-3 s after each lift (some on exact
    30 fps frame times, to test that a bite counts from the frame its start reaches)."""
    root, sessions, events = sessions_dir
    rng = np.random.default_rng(seed)
    lifts = events[events["tier"] == "food_lifted"]
    mouth = lifts.copy()
    mouth["tier"] = "food_to_mouth"
    mouth["start_ms"] = lifts["start_ms"] + rng.integers(500, 3000, len(lifts))
    mouth.loc[mouth.index[::4], "start_ms"] = (mouth["start_ms"].iloc[::4] // 100) * 100  # on frame times
    mouth["end_ms"] = mouth["start_ms"] + 300
    ev = pd.concat([events, mouth], ignore_index=True)
    labels = read_label_table(root / "labels.csv")
    out = write_sessions_dir(tmp_path / "bites", sessions, ev, labels, source="test", params={})
    return out, sessions, ev


def test_cache_matches_direct_slicing(sessions_dir, tmp_path):
    root, sessions, events = _with_bites(sessions_dir, tmp_path)
    out = W.build_windows(root, tmp_path / "cache", fps=5.0)
    w, spec = C.load_windows(out)
    labels = read_label_table(root / "labels.csv")
    assert len(w) == len(labels) and w.x.shape[1:] == (3, 30, 173)
    by_id = {s.session: W.clean_features(s.features) for s in sessions}
    differs_from_lifts = 0
    for i in range(len(w)):
        s, pos = w.session[i], int(w.diner[i][3])
        start10 = int(round(w.start_frame[i] * 10 / 30))
        idx = start10 + np.arange(0, 60, 2)
        for j, p in enumerate((pos,) + codiners(pos)):
            np.testing.assert_array_equal(w.x[i, j], by_id[s][p - 1, idx])
        last = int(w.start_frame[i]) + 179
        since, count = _oracle_bites(root / "events.csv", w.diner[i], last)
        assert w.bite[i, 1] == count
        assert w.bite[i, 0] == pytest.approx(since, abs=1e-4)
        lifted_since = _oracle_bites(root / "events.csv", w.diner[i], last, "food_lifted")[0]
        differs_from_lifts += abs(float(w.bite[i, 0]) - lifted_since) > 0.1
    assert differs_from_lifts > 0  # the oracle tells food_to_mouth from food_lifted on this data
    assert np.isfinite(np.asarray(w.x)).all()
    assert w.manifest["bite_tier"] == "food_to_mouth"


# The reference window builder's (left, right) co-diners of a target at seat 1, 2, 3, written out here
# (not read from sonnet_jax.spec): change the project's table and these tests fail.
REFERENCE_CODINERS = {1: (3, 2), 2: (1, 3), 3: (2, 1)}


def test_codiner_table_is_the_reference():
    assert {p: codiners(p) for p in (1, 2, 3)} == REFERENCE_CODINERS
    with pytest.raises(ValueError, match="position must be 1, 2 or 3"):
        codiners(4)


def test_codiner_rows_are_the_reference_seats_on_both_paths(tmp_path):
    """Each seat's frames carry its seat number: a sessions directory and an all_samples.npy (whose
    left/right dicts the fixture fills by its own literal table) both give the cache rows
    (target, left, right) = (p, *REFERENCE_CODINERS[p])."""
    n = 400
    f = np.zeros((3, n, FRAME_WIDTH), np.float32)
    for seat in (1, 2, 3):
        f[seat - 1, :, SL["body"]] = seat
    labels = pd.DataFrame(
        {
            "Name": ["01_1", "01_2", "01_3"],
            "Session Number": ["01"] * 3,
            "Person Number": [1, 2, 3],
            "Start Frame": [0, 30, 60],
            "label": [1, 0, 1],
        }
    )
    ev = pd.DataFrame(columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    root = write_sessions_dir(tmp_path / "s", [Session("01", 30.0, f)], ev, labels, source="test", params={})
    npy = save_samples(tmp_path / "all_samples.npy", reference_samples({"01": f}, ev, labels, {"01": None}))
    for src, out in ((root, "c"), (npy, "ca")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no food_to_mouth annotations at all: warned
            w, _ = C.load_windows(W.build_windows(src, tmp_path / out, fps=15.0))
        seen = {}
        for i in range(3):
            pos = int(w.diner[i][3])
            seen[pos] = tuple(int(w.x[i, j, 0, 0]) for j in range(3))
        assert seen == {p: (p, *REFERENCE_CODINERS[p]) for p in (1, 2, 3)}, src


def test_both_paths_give_the_same_cache(tmp_path):
    """A sessions directory and the reference's all_samples.npy of the same recording: equal caches,
    and both equal the seats of spec.codiners and the bite features recomputed from events.csv."""
    rng = np.random.default_rng(11)
    n = 1200
    feats, status, sessions, rows, lab = {}, {}, [], [], []
    for sess in ("05", "09"):
        f = (rng.integers(-400, 400, (3, n, FRAME_WIDTH)) / 4).astype(np.float32)
        f[1, 100:130, : SL["face"].stop] = np.nan  # OpenPose found nobody
        st = rng.integers(0, 4, n) if sess != "09" else None
        for q in (1, 2, 3):
            f[q - 1, :, SL["speaking"].start] = np.nan if st is None else (st == q)
            t = 500 + int(rng.integers(0, 900))
            while t < n / 30 * 1000 - 200:
                rows.append((sess, f"{sess}_{q}", "food_lifted", t, t + 300, "fork"))
                m = t + int(rng.integers(400, 2500)) // 100 * 100
                rows.append((sess, f"{sess}_{q}", "food_to_mouth", m, m + 300, ""))
                t += int(rng.integers(2000, 9000))
            for k, start in enumerate((0, 170, 400, 1019)):
                lab.append((f"{sess}_{q}", sess, q, start, k % 2))
        feats[sess], status[sess] = f.copy(), st
        sessions.append(Session(sess, 30.0, f, has_speaking=st is not None))
    ev = pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    labels = pd.DataFrame(lab, columns=["Name", "Session Number", "Person Number", "Start Frame", "label"])
    root = write_sessions_dir(tmp_path / "s", sessions, ev, labels, source="test", params={})
    npy = save_samples(tmp_path / "all_samples.npy", reference_samples(feats, ev, labels, status))
    a, _ = C.load_windows(W.build_windows(root, tmp_path / "ca", fps=15.0))
    b, _ = C.load_windows(W.build_windows(npy, tmp_path / "cb", fps=15.0))
    for name in ("label", "session", "diner", "start_frame"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))
    np.testing.assert_allclose(a.bite, b.bite, rtol=0, atol=1e-5)
    assert a.manifest["sessions_without_speaking"] == b.manifest["sessions_without_speaking"] == ["09"]
    for w in (a, b):
        x = np.asarray(w.x)
        assert np.isfinite(x).all()
        for i in range(len(w)):
            s, pos, start = w.session[i], int(w.diner[i][3]), int(w.start_frame[i])
            for j, q in enumerate((pos, *codiners(pos))):
                expect = W.clean_features(feats[s])[q - 1, start : start + 180 : 2]
                np.testing.assert_array_equal(x[i, j], expect)
            since, count = _oracle_bites(root / "events.csv", w.diner[i], start + 179)
            assert (float(w.bite[i, 0]), float(w.bite[i, 1])) == pytest.approx((since, count), abs=1e-4)


def test_rtgene_gap_interpolated_openpose_zero_inf_missing():
    f = np.ones((3, 10, 173), np.float32)
    f[0, :, SL["gaze"].start] = np.arange(10)
    f[0, 3:6, SL["gaze"].start] = np.nan
    f[0, 7, SL["gaze"].start] = np.inf
    f[1, 2, SL["body"]] = np.nan
    f[2, 4, SL["face"].start] = -np.inf
    c = W.clean_features(f)
    np.testing.assert_allclose(c[0, :, SL["gaze"].start], np.arange(10))
    assert (c[1, 2, SL["body"]] == 0).all() and c[2, 4, SL["face"].start] == 0
    assert np.isfinite(c).all()


def test_inf_in_a_session_is_missing_and_counted(sessions_dir, tmp_path):
    root, sessions, events = sessions_dir
    s = sessions[0]
    f = s.features.copy()
    f[0, 40:43, SL["body"].start] = np.inf
    f[2, 50, SL["headpose"].start] = -np.inf
    bad = [Session(s.session, s.fps, f, s.has_speaking)] + sessions[1:]
    r2 = write_sessions_dir(tmp_path / "inf", bad, events, read_label_table(root / "labels.csv"), source="t", params={})
    with pytest.warns(UserWarning, match=r"4 infinite feature value"):
        out = W.build_windows(r2, tmp_path / "c", fps=5.0)
    w, _ = C.load_windows(out)
    assert np.isfinite(np.asarray(w.x)).all()
    counts = w.manifest["nonfinite_per_session"]
    assert counts[s.session] == {"nan": int(np.isnan(f).sum()), "inf": 4}
    assert counts[sessions[1].session]["inf"] == 0


def test_reuse_and_rebuild(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    m1 = (out / "manifest.json").stat().st_mtime_ns
    W.build_windows(root, tmp_path / "c", fps=5.0)
    assert (out / "manifest.json").stat().st_mtime_ns == m1  # reused
    with pytest.raises(OutputError, match=r"other inputs or settings \(fps 5.0 -> 10.0\).*--overwrite"):
        W.build_windows(root, tmp_path / "c", fps=10.0)
    assert json.loads((out / "manifest.json").read_text())["fps"] == 5.0  # untouched
    W.build_windows(root, tmp_path / "c", fps=10.0, overwrite=True)
    man = json.loads((out / "manifest.json").read_text())
    assert man["fps"] == 10.0 and man["frames"] == 60
    m2 = (out / "manifest.json").stat().st_mtime_ns
    W.build_windows(root, tmp_path / "c", fps=10.0, force=True)  # force: rebuilt although it matches
    assert (out / "manifest.json").stat().st_mtime_ns != m2


def test_reuse_key_covers_every_session_file(sessions_dir, tmp_path):
    root, sessions, _ = sessions_dir
    k1 = W.source_key(root, 5.0, ("body",))["key"]
    W.build_windows(root, tmp_path / "c", fps=5.0)
    p = root / "sessions" / f"{sessions[1].session}.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["features"][0, 0, 0] += 1.0
    np.savez(p, **arrays)
    assert W.source_key(root, 5.0, ("body",))["key"] != k1
    with pytest.raises(OutputError, match="source files differ"):
        W.build_windows(root, tmp_path / "c", fps=5.0)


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
        C.load_windows(tmp_path / "c")
    monkeypatch.setattr(W, "bite_features", real)
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    assert (out / "manifest.json").exists()


def test_stale_temp_folder_is_removed(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    stale = tmp_path / ".tmp-c-99999999"
    stale.mkdir()
    (stale / "x.npy").write_bytes(b"half")
    W.build_windows(root, tmp_path / "c", fps=5.0)
    assert not stale.exists()


def test_feature_drop_and_speaking_sessions(sessions_dir, tmp_path):
    root, _, _ = sessions_dir
    out = W.build_windows(root, tmp_path / "c", fps=5.0)
    full, _ = C.load_windows(out, FeatureSpec.from_drop((), fps=5.0))
    assert "03" not in full.sessions  # speaking used -> the session without speaking status is dropped
    nosp, spec = C.load_windows(out, FeatureSpec.from_drop(("speaking",), fps=5.0))
    assert "03" in nosp.sessions and nosp.x.shape[-1] == 172 and spec.width == 172
    bf, spec = C.load_windows(out, FeatureSpec.from_drop(("body_face", "speaking"), fps=5.0))
    assert bf.x.shape[-1] == 4
    i = 0
    np.testing.assert_array_equal(bf.x[i], nosp.x[i][..., 168:172])
    # a cache built without a group cannot serve a run that needs it
    small = W.build_windows(root, tmp_path / "small", fps=5.0, drop=("body_face",))
    with pytest.raises(DataError, match="no \\['body'"):
        C.load_windows(small, FeatureSpec.from_drop((), fps=5.0))
    with pytest.raises(DataError, match="fps"):
        C.load_windows(out, FeatureSpec.from_drop((), fps=15.0))


def test_columns_within_a_cache_of_fewer_groups_are_the_same_features():
    """FeatureSpec.columns(within=have) picks, from a frame holding only the groups `have` (a cache
    built with some dropped), the same values as columns() picks from the full 173-wide frame."""
    frame = np.arange(FRAME_WIDTH) * 10
    for have_drop, want_drop in [
        ((), ("face",)),
        (("face",), ("face", "gaze")),
        (("body_face",), ("body_face", "speaking")),
    ]:
        have = FeatureSpec.from_drop(have_drop).groups
        want = FeatureSpec.from_drop(want_drop)
        stored = frame[FeatureSpec(groups=have).columns()]
        np.testing.assert_array_equal(stored[want.columns(within=have)], frame[want.columns()])
    assert FeatureSpec().columns() == list(range(FRAME_WIDTH))


def test_bad_sources(tmp_path, sessions_dir):
    root, _, _ = sessions_dir
    with pytest.raises(DataError, match="no such"):
        W.build_windows(tmp_path / "nope", tmp_path / "c")
    with pytest.raises(DataError, match="integer ratio"):
        W.build_windows(root, tmp_path / "c", fps=3.0)
    for fps in (0, -5, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="fps must be a finite number > 0"):
            W.build_windows(root, tmp_path / "c", fps=fps)
    # a label table naming a session without features
    lab = (root / "labels.csv").read_text().splitlines()
    lab.append(lab[-1].split(",", 1)[0] + "9,99_1,99,1,300,1")
    (root / "labels.csv").write_text("\n".join(lab) + "\n")
    with pytest.raises(DataError, match="unknown session"):
        W.build_windows(root, tmp_path / "c", fps=5.0)
    assert not (tmp_path / "c").exists()
