"""Loaders for the real HHCD formats: fixtures built here in each format, values checked exactly."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.formats import (EAF_TIERS, import_real, load_all_samples, load_eaf, load_openpose_dir,
                                     load_rtgene_csv, load_speaking)
from sonnet_jax.data.labels import derive_labels, read_label_table, write_label_table
from sonnet_jax.data.session import DataError, load_events, load_session, read_meta
from sonnet_jax.spec import BODY25_KEEP, FEATURE_GROUPS, FRAME_WIDTH, group_slices

SL = group_slices()


# ----------------------------------------------------------------------------------------- fixture writers

def _person(rng, zero_body=(), zero_face=()):
    """Random OpenPose person: values on a 0.5 grid (exact in float32), confidences in (0, 1]."""
    body = np.column_stack([rng.integers(-300, 1600, 25) / 2, rng.integers(-200, 900, 25) / 2,
                            rng.integers(1, 10, 25) / 10])
    face = np.column_stack([rng.integers(-200, 900, 70) / 2, rng.integers(-200, 900, 70) / 2,
                            rng.integers(1, 10, 70) / 10])
    body[list(zero_body)] = 0.0
    face[list(zero_face)] = 0.0
    return body, face


def write_openpose(d, diner, people, *, name_fmt="{diner}_{i:012d}_keypoints.json"):
    """people: list of None (no detection) or (body (25,3), face (70,3))."""
    d.mkdir(parents=True, exist_ok=True)
    for i, p in enumerate(people):
        doc = {"version": 1.3, "people": []}
        if p is not None:
            doc["people"].append({"person_id": [-1], "pose_keypoints_2d": p[0].ravel().tolist(),
                                  "face_keypoints_2d": p[1].ravel().tolist(),
                                  "hand_left_keypoints_2d": [], "hand_right_keypoints_2d": []})
        (d / name_fmt.format(diner=diner, i=i)).write_text(json.dumps(doc))
    return d


def expected_openpose_row(p):
    if p is None:
        return np.full(168, np.nan)
    body, face = p
    b = body[list(BODY25_KEEP)].copy()
    f = face.copy()
    b[b[:, 2] == 0, :2] = np.nan
    f[f[:, 2] == 0, :2] = np.nan
    return np.concatenate([b[:, 0], b[:, 1], f[:, 0], f[:, 1]])


def write_rtgene(path, diner, frames, gaze, head):
    rows = [{"name": f"{diner}_{f:05d}", "gaze": f"[{g[0]}, {g[1]}]", "headpose": f"[{h[0]}, {h[1]}]"}
            for f, g, h in zip(frames, gaze, head)]
    pd.DataFrame(rows, columns=["name", "gaze", "headpose"]).to_csv(path)
    return path


def write_eaf(path, tiers: dict, all_tiers=True):
    import pympi
    e = pympi.Elan.Eaf()
    for t in (EAF_TIERS if all_tiers else ()):
        e.add_tier(t)
    for t, anns in tiers.items():
        if t not in e.get_tier_names():
            e.add_tier(t)
        for a in anns:
            e.add_annotation(t, *a)
    e.to_file(str(path))
    return path


# ----------------------------------------------------------------------------------------- OpenPose

def test_openpose_values_and_missing(tmp_path):
    rng = np.random.default_rng(0)
    people = [_person(rng), None, _person(rng, zero_body=(0, 4, 12, 20), zero_face=(3, 69))]
    d = write_openpose(tmp_path / "07_2", "07_2", people)
    a = load_openpose_dir(d)
    assert a.shape == (3, 168) and a.dtype == np.float32
    for i, p in enumerate(people):
        np.testing.assert_array_equal(a[i], expected_openpose_row(p).astype(np.float32))
    # explicit layout check on frame 0: body x block then body y block, face x then face y
    body, face = people[0]
    assert a[0, 0] == body[0, 0] and a[0, 14] == body[0, 1]
    assert a[0, 10] == body[12, 0] and a[0, 13] == body[17, 0]  # kept points 12 and 17 (leg/foot gaps skipped)
    assert a[0, 28] == face[0, 0] and a[0, 28 + 70] == face[0, 1] and a[0, 167] == face[69, 1]
    assert np.isnan(a[1]).all()
    # zero-confidence points: x and y NaN, others intact
    assert np.isnan(a[2, [0, 14, 4, 18, 10, 24]]).all()          # body 0, 4, 12 (kept index 10)
    assert np.isnan(a[2, [28 + 3, 98 + 3, 28 + 69, 98 + 69]]).all()
    assert np.isfinite(a[2, [1, 15]]).all()


def test_openpose_sorted_order_not_listing_order(tmp_path):
    rng = np.random.default_rng(1)
    people = [_person(rng) for _ in range(12)]
    d = write_openpose(tmp_path / "01_1", "01_1", people)
    a = load_openpose_dir(d)
    for i in (0, 9, 10, 11):
        assert a[i, 0] == people[i][0][0, 0]


def test_openpose_truncated_json(tmp_path):
    rng = np.random.default_rng(2)
    d = write_openpose(tmp_path / "07_2", "07_2", [_person(rng), _person(rng)])
    bad = sorted(d.iterdir())[1]
    bad.write_text(bad.read_text()[:100])
    with pytest.raises(DataError, match=bad.name) as e:
        load_openpose_dir(d)
    assert "JSON" in str(e.value)


def test_openpose_wrong_keypoint_length(tmp_path):
    rng = np.random.default_rng(3)
    d = write_openpose(tmp_path / "07_2", "07_2", [_person(rng), _person(rng)])
    bad = sorted(d.iterdir())[0]
    doc = json.loads(bad.read_text())
    doc["people"][0]["face_keypoints_2d"] = doc["people"][0]["face_keypoints_2d"][:-3]
    bad.write_text(json.dumps(doc))
    with pytest.raises(DataError, match=rf"{bad.name}.*face_keypoints_2d.*207"):
        load_openpose_dir(d)


def test_openpose_missing_frame_file(tmp_path):
    rng = np.random.default_rng(4)
    d = write_openpose(tmp_path / "07_2", "07_2", [_person(rng) for _ in range(4)])
    gone = sorted(d.iterdir())[2]
    gone.unlink()
    with pytest.raises(DataError, match="not consecutive"):
        load_openpose_dir(d)
    with pytest.raises(DataError, match="no such OpenPose directory"):
        load_openpose_dir(tmp_path / "nope")


# ----------------------------------------------------------------------------------------- RT-GENE

def test_rtgene_values_and_gap(tmp_path):
    gaze = [(0.125, -0.25), (0.5, 0.375), (-0.0625, 1.25)]
    head = [(1.5, -3.0), (0.25, 0.75), (-1.5, 0.5)]
    p = write_rtgene(tmp_path / "07_2.csv", "07_2", [0, 1, 3], gaze, head)
    a = load_rtgene_csv(p, n_frames=5)
    assert a.shape == (5, 4) and a.dtype == np.float32
    np.testing.assert_array_equal(a[[0, 1, 3]], np.hstack([gaze, head]).astype(np.float32))
    assert np.isnan(a[[2, 4]]).all()
    assert load_rtgene_csv(p).shape == (4, 4)
    with pytest.raises(DataError, match="07_2.csv.*frame 3"):
        load_rtgene_csv(p, n_frames=3)
    with pytest.raises(DataError, match="expected diner '07_1'"):
        load_rtgene_csv(p, diner="07_1")


@pytest.mark.parametrize("damage,match", [
    ("drop_headpose", "missing column"),
    ("bad_gaze", "cannot parse"),
    ("three_gaze", "cannot parse"),
    ("numeric_id", "7_2"),
    ("duplicate", "more than once"),
])
def test_rtgene_damage(tmp_path, damage, match):
    p = write_rtgene(tmp_path / "07_2.csv", "07_2", [0, 1, 2], [(0.1, 0.2)] * 3, [(0.3, 0.4)] * 3)
    df = pd.read_csv(p, index_col=0, dtype={"name": str, "gaze": str, "headpose": str})
    if damage == "drop_headpose":
        df = df.drop(columns="headpose")
    elif damage == "bad_gaze":
        df.loc[1, "gaze"] = "[0.1; 0.2]"
    elif damage == "three_gaze":
        df.loc[2, "gaze"] = "[0.1, 0.2, 0.3]"
    elif damage == "numeric_id":
        df["name"] = df["name"].str.replace("07_2", "7_2")
    elif damage == "duplicate":
        df.loc[2, "name"] = "07_2_00001"
    df.to_csv(p)
    with pytest.raises(DataError, match=match) as e:
        load_rtgene_csv(p)
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------------------- speaking

def test_speaking_csv_and_npy(tmp_path):
    c = tmp_path / "07_1.csv"
    pd.DataFrame({"frame": [0, 1, 2, 4], "speaking": [0, 1, 1, 0]}).to_csv(c, index=False)
    v = load_speaking(c, n_frames=6)
    np.testing.assert_array_equal(v, np.array([0, 1, 1, np.nan, 0, np.nan], np.float32))
    assert load_speaking(c).shape == (5,)
    n = tmp_path / "07_1.npy"
    np.save(n, np.array([True, False, True]))
    np.testing.assert_array_equal(load_speaking(n), [1, 0, 1])
    np.testing.assert_array_equal(load_speaking(n, n_frames=4)[:3], [1, 0, 1])
    assert np.isnan(load_speaking(n, n_frames=4)[3])
    with pytest.raises(DataError, match="07_1.npy.*3 frames"):
        load_speaking(n, n_frames=2)


@pytest.mark.parametrize("damage,match", [
    ("value2", "0 or 1"), ("text", "0 or 1"), ("nocol", "missing column"), ("negframe", "non-negative"),
    ("npy2d", "1-D"), ("npyval", "0 or 1"), ("suffix", ".csv"),
])
def test_speaking_damage(tmp_path, damage, match):
    if damage.startswith("npy"):
        p = tmp_path / "07_1.npy"
        np.save(p, np.zeros((4, 2)) if damage == "npy2d" else np.array([0, 1, 0.5]))
    elif damage == "suffix":
        p = tmp_path / "07_1.txt"
        p.write_text("0\n1\n")
    else:
        p = tmp_path / "07_1.csv"
        df = pd.DataFrame({"frame": ["0", "1", "2"], "speaking": ["0", "1", "0"]})
        if damage == "value2":
            df.loc[1, "speaking"] = "2"
        elif damage == "text":
            df.loc[1, "speaking"] = "yes"
        elif damage == "nocol":
            df = df.rename(columns={"speaking": "talking"})
        elif damage == "negframe":
            df.loc[0, "frame"] = "-1"
        df.to_csv(p, index=False)
    with pytest.raises(DataError, match=match) as e:
        load_speaking(p)
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------------------- ELAN

def test_eaf_events(tmp_path):
    p = write_eaf(tmp_path / "07_2.eaf", {
        "food_lifted": [(7000, 7400, "fork"), (1000, 1500, "Fork "), (20000, 20300, "")],
        "food_to_mouth": [(8000, 8200, "")],
        "disruption": [(30000, 31000, "phone")],
    })
    ev = load_eaf(p, "07_2")
    assert list(ev.columns) == ["session", "diner", "tier", "start_ms", "end_ms", "value"]
    assert (ev["session"] == "07").all() and (ev["diner"] == "07_2").all()
    fl = ev[ev["tier"] == "food_lifted"]
    assert fl["start_ms"].tolist() == [1000, 7000, 20000] and fl["end_ms"].tolist() == [1500, 7400, 20300]
    assert fl["value"].tolist() == ["fork", "fork", "empty"]
    assert ev[ev["tier"] == "disruption"][["start_ms", "end_ms", "value"]].values.tolist() == [[30000, 31000, "phone"]]
    assert len(ev) == 5 and "default" not in set(ev["tier"])
    lab = derive_labels(ev)
    assert lab[lab["label"] == 1]["Start Frame"].tolist() == [30, 420]  # 1000 ms drops (window before start)


@pytest.mark.parametrize("damage,match", [
    ("badvalue", "spork"), ("missingtier", "missing tier"), ("xml", "not a readable ELAN"), ("diner", "7_2"),
])
def test_eaf_damage(tmp_path, damage, match):
    p = tmp_path / "07_2.eaf"
    if damage == "missingtier":
        write_eaf(p, {"food_lifted": [(1000, 1200, "fork")]}, all_tiers=False)
    else:
        write_eaf(p, {"food_lifted": [(1000, 1200, "spork" if damage == "badvalue" else "fork")]})
    if damage == "xml":
        p.write_text(p.read_text()[:300])
    with pytest.raises(DataError, match=match) as e:
        load_eaf(p, "7_2" if damage == "diner" else "07_2")
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------------------- all_samples.npy

def _sample(rng, main_id, start, label, short_left=0, flat_speaking=True):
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
    return {"main_id": main_id, "start_frame": start, "label": label,
            "main": side(), "left": side(180 - short_left), "right": side()}


def _frame(side_dict):
    cols = []
    for name, w in FEATURE_GROUPS:
        a = np.asarray(side_dict[name], np.float64)
        cols.append(a.reshape(len(a), w))
    return np.concatenate(cols, axis=1)


def _save_samples(path, samples):
    arr = np.empty(len(samples), dtype=object)
    arr[:] = samples
    np.save(path, arr, allow_pickle=True)
    return path


def test_all_samples_layout_and_14_2_repair(tmp_path):
    rng = np.random.default_rng(5)
    samples = [_sample(rng, "07_2", 300, 1), _sample(rng, "14_2", 900, 0, short_left=3, flat_speaking=False),
               _sample(rng, "03_1", -40, 1), _sample(rng, "09_3", 5000, 0)]
    samples[3]["main"]["num_bites"] = np.linspace(0, 12, 180)
    p = _save_samples(tmp_path / "all_samples.npy", samples)
    with pytest.warns(UserWarning, match="14_2"):
        d = load_all_samples(p, fps=15)
    assert set(d) == {"x", "bite", "label", "session", "diner", "start_frame"}
    assert d["x"].shape == (3, 3, 90, FRAME_WIDTH) and d["x"].dtype == np.float32
    assert d["diner"].tolist() == ["07_2", "14_2", "09_3"] and d["session"].tolist() == ["07", "14", "09"]
    assert d["label"].dtype == np.int8 and d["label"].tolist() == [1, 0, 0]
    assert d["start_frame"].dtype == np.int64 and d["start_frame"].tolist() == [300, 900, 5000]
    for n, s in zip(range(3), (samples[0], samples[1], samples[3])):
        for k, side in enumerate(("main", "left", "right")):
            full = _frame(s[side])
            if len(full) < 180:  # the documented repair: pad with the last frame
                full = np.concatenate([full, np.repeat(full[-1:], 180 - len(full), axis=0)])
            np.testing.assert_array_equal(d["x"][n, k], full[::2].astype(np.float32))
    np.testing.assert_allclose(d["bite"][0], [2.0 + 179 / 30.0, 7.0], rtol=1e-6)
    np.testing.assert_allclose(d["bite"][2], [2.0 + 179 / 30.0, 12.0], rtol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d30, d5 = load_all_samples(p, fps=30), load_all_samples(p, fps=5)
    np.testing.assert_array_equal(d30["x"][0, 2], _frame(samples[0]["right"]).astype(np.float32))
    np.testing.assert_array_equal(d5["x"][0, 2], _frame(samples[0]["right"])[::6].astype(np.float32))
    with pytest.raises(ValueError, match="fps"):
        load_all_samples(p, fps=7)
    # speaking lands in the speaking column
    np.testing.assert_array_equal(d["x"][0, 0, :, SL["speaking"].start],
                                  np.asarray(samples[0]["main"]["speaking"])[::2].astype(np.float32))


@pytest.mark.parametrize("damage,match", [
    ("short_right", r"sample 1 \(diner 05_3\), right feature 'gaze': 170 frames"),
    ("short_main_14_2", r"sample 1 \(diner 14_2\), main feature 'face': 179 frames"),
    ("nan_label", "label"),
    ("nan_bite", r"sample 1 .*'num_bites'.*finite"),
    ("numeric_id", "main_id"),
    ("wrong_width", r"'body'.*shape"),
])
def test_all_samples_damage(tmp_path, damage, match):
    rng = np.random.default_rng(6)
    samples = [_sample(rng, "07_2", 300, 1), _sample(rng, "14_2" if "14_2" in damage else "05_3", 600, 0)]
    s = samples[1]
    if damage == "short_right":
        s["right"]["gaze"] = s["right"]["gaze"][:170]
    elif damage == "short_main_14_2":
        s["main"]["face"] = s["main"]["face"][:179]
    elif damage == "nan_label":
        s["label"] = float("nan")
    elif damage == "nan_bite":
        s["main"]["num_bites"][-1] = np.nan
    elif damage == "numeric_id":
        s["main_id"] = "5_3"
    elif damage == "wrong_width":
        s["left"]["body"] = s["left"]["body"][:, :26]
    p = _save_samples(tmp_path / "all_samples.npy", samples)
    with pytest.raises(DataError, match=match) as e:
        load_all_samples(p)
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------------------- import_real

N07 = 800  # 26.7 s at 30 fps: room for one negative window


def _build_real(root, sessions=("07", "09"), n=N07):
    rng = np.random.default_rng(7)
    truth = {}
    lifts = {1: [(7000, 7300, "fork"), (26000, 26500, "spoon")], 2: [(9000, 9100, "hand")], 3: []}
    for s in sessions:
        for pos in (1, 2, 3):
            d = f"{s}_{pos}"
            people = [None if (i % 50 == 7) else _person(rng, zero_body=(1,) if i % 3 == 0 else ())
                      for i in range(n)]
            write_openpose(root / "openpose" / d, d, people)
            frames = [f for f in range(n) if f % 40 != 5]
            gaze = rng.integers(-40, 40, (len(frames), 2)) / 64
            head = rng.integers(-100, 100, (len(frames), 2)) / 32
            (root / "rtgene").mkdir(parents=True, exist_ok=True)
            write_rtgene(root / "rtgene" / f"{d}.csv", d, frames, gaze, head)
            sp = (rng.random(n) > 0.6).astype(float)
            if s != "09":
                (root / "speaking").mkdir(parents=True, exist_ok=True)
                if pos == 2:
                    np.save(root / "speaking" / f"{d}.npy", sp[:n - 5])  # 5 frames short: padded + warning
                else:
                    pd.DataFrame({"frame": np.arange(n), "speaking": sp.astype(int)}).to_csv(
                        root / "speaking" / f"{d}.csv", index=False)
            (root / "eaf").mkdir(parents=True, exist_ok=True)
            write_eaf(root / "eaf" / f"{d}.eaf", {"food_lifted": lifts[pos], "mouth_open": [(6700, 6900, "")]})
            truth[d] = (people, frames, gaze, head, sp)
    return truth


def _roots(root):
    return dict(openpose_root=root / "openpose", rtgene_root=root / "rtgene", speaking_root=root / "speaking",
                eaf_root=root / "eaf")


def test_import_real_round_trip(tmp_path):
    truth = _build_real(tmp_path / "raw")
    with pytest.warns(UserWarning, match="NaN-padding"):
        out = import_real(tmp_path / "out", **_roots(tmp_path / "raw"))
    meta = read_meta(out)
    assert meta["sessions"] == ["07", "09"] and meta["source"] == "hhcd" and meta["fps"] == 30.0
    assert meta["params"]["openpose_root"] == str(tmp_path / "raw" / "openpose")
    s07, s09 = load_session(out, "07"), load_session(out, "09")
    assert s07.has_speaking and not s09.has_speaking
    assert s07.features.shape == (3, N07, FRAME_WIDTH)
    for s in (s07, s09):
        for k in range(3):
            d = f"{s.session}_{k + 1}"
            people, frames, gaze, head, sp = truth[d]
            f = s.features[k]
            for i in (0, 3, 7, 57, N07 - 1):
                np.testing.assert_array_equal(f[i, :168], expected_openpose_row(people[i]).astype(np.float32))
            np.testing.assert_array_equal(f[frames, SL["gaze"]], gaze.astype(np.float32))
            np.testing.assert_array_equal(f[frames, SL["headpose"]], head.astype(np.float32))
            assert np.isnan(f[5, SL["gaze"].start:SL["headpose"].stop]).all()
            spk = f[:, SL["speaking"].start]
            if s.session == "09":
                assert np.isnan(spk).all()
            else:
                m = N07 - 5 if k == 1 else N07
                np.testing.assert_array_equal(spk[:m], sp[:m].astype(np.float32))
                assert np.isnan(spk[m:]).all()
    ev = load_events(out)
    fl = ev[(ev["tier"] == "food_lifted") & (ev["session"] == "07")]
    assert fl[["diner", "start_ms", "value"]].values.tolist() == [
        ["07_1", 7000, "fork"], ["07_1", 26000, "spoon"], ["07_2", 9000, "hand"]]
    assert len(ev[ev["tier"] == "mouth_open"]) == 6
    lab = read_label_table(out / "labels.csv")
    l07 = lab[lab["Session Number"] == "07"]
    # reference rule: the 19 s gap of 07_1 (570 frames < 931) has no negative
    assert l07[["Name", "Start Frame", "label"]].values.tolist() == [
        ["07_1", 30, 1], ["07_1", 600, 1], ["07_2", 90, 1]]


def _tiny_real(root, n=200):
    return _build_real(root, sessions=("07",), n=n)


def test_import_real_label_table_and_unknown_session(tmp_path):
    raw = tmp_path / "raw"
    _tiny_real(raw)
    lt = pd.DataFrame({"Name": ["07_1", "07_3"], "Session Number": ["07", "07"], "Person Number": [1, 3],
                       "Start Frame": [10, 15], "label": [1, 0]})
    write_label_table(lt, tmp_path / "labels.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **_roots(raw), label_table=tmp_path / "labels.csv")
    back = read_label_table(out / "labels.csv")
    assert back[["Name", "Start Frame", "label"]].values.tolist() == [["07_1", 10, 1], ["07_3", 15, 0]]
    lt2 = pd.concat([lt, pd.DataFrame({"Name": ["12_1"], "Session Number": ["12"], "Person Number": [1],
                                       "Start Frame": [5], "label": [1]})])
    write_label_table(lt2, tmp_path / "labels2.csv")
    with pytest.raises(DataError, match=r"labels2.csv.*\['12'\]"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import_real(tmp_path / "out2", **_roots(raw), label_table=tmp_path / "labels2.csv")


@pytest.mark.parametrize("damage,match", [
    ("eaf_unknown_session", r"31_1.eaf.*unknown session"),
    ("numeric_dir", r"7_2.*'7_2'"),
    ("missing_rtgene", r"no RT-GENE .csv for diner 07_3"),
    ("partial_speaking", r"speaking files for"),
    ("truncated_speaking", r"07_1.npy.*max_pad_seconds"),
    ("both_speaking", r"more than one speaking entry for diner 07_2"),
    ("unknown_selected", r"session 08"),
])
def test_import_real_damage(tmp_path, damage, match):
    raw = tmp_path / "raw"
    _tiny_real(raw)
    kw = {}
    if damage == "eaf_unknown_session":
        write_eaf(raw / "eaf" / "31_1.eaf", {"food_lifted": [(9000, 9100, "fork")]})
    elif damage == "numeric_dir":
        (raw / "openpose" / "07_2").rename(raw / "openpose" / "7_2")
    elif damage == "missing_rtgene":
        (raw / "rtgene" / "07_3.csv").unlink()
    elif damage == "partial_speaking":
        (raw / "speaking" / "07_3.csv").unlink()
    elif damage == "truncated_speaking":
        (raw / "speaking" / "07_1.csv").unlink()
        np.save(raw / "speaking" / "07_1.npy", np.zeros(20))
        kw["max_pad_seconds"] = 2.0
    elif damage == "both_speaking":
        pd.DataFrame({"frame": [0], "speaking": [0]}).to_csv(raw / "speaking" / "07_2.csv", index=False)
    elif damage == "unknown_selected":
        kw["sessions"] = ["07", "08"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DataError, match=match):
            import_real(tmp_path / "out", **_roots(raw), **kw)
    assert not (tmp_path / "out" / "meta.json").exists()


def test_import_real_eaf_mapping(tmp_path):
    raw = tmp_path / "raw"
    _tiny_real(raw, n=250)
    mapping = {}
    for pos in (1, 2, 3):
        src = raw / "eaf" / f"07_{pos}.eaf"
        dst = raw / "eaf" / f"session7_person{pos}.eaf"
        src.rename(dst)
        mapping[f"07_{pos}"] = dst
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **{**_roots(raw), "eaf_root": mapping})
    ev = load_events(out)
    assert ev[ev["tier"] == "food_lifted"]["start_ms"].tolist() == [7000, 26000, 9000]
    assert sorted(read_meta(out)["params"]["eaf_root"]) == ["07_1", "07_2", "07_3"]
