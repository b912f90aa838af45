"""Loaders for the real HHCD formats: fixtures built here in each format, values checked exactly."""

from __future__ import annotations

import json
import os
import re
import warnings

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.formats import (
    import_real,
    load_all_samples,
    load_eaf,
    load_openpose_dir,
    load_rtgene_csv,
    load_speaking,
    load_speaking_status,
    speaking_of,
)
from sonnet_jax.data.labels import derive_labels, read_label_table, write_label_table
from sonnet_jax.data.session import load_events, load_session, read_meta
from sonnet_jax.spec import FEATURE_GROUPS, FRAME_WIDTH, codiners, group_slices
from tests.hhcd_fixtures import (
    N07,
    REFERENCE_SIDES,
    build_real,
    expected_openpose_row,
    person,
    real_roots,
    sample_entry,
    tiny_real,
    write_eaf,
    write_openpose,
)
from tests.hhcd_fixtures import write_rtgene as _write_rtgene

SL = group_slices()


def _person(rng, zero_body=(), zero_face=()):
    return person(rng, zero_body, zero_face)


def write_rtgene(path, diner, frames, gaze, head):
    return _write_rtgene(path, diner, frames, gaze, head, names="video", index=True)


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
    assert np.isnan(a[2, [0, 14, 4, 18, 10, 24]]).all()  # body 0, 4, 12 (kept index 10)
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


def test_openpose_deeply_nested_json_is_one_error(tmp_path):
    """A frame of 100,000 nested lists (valid JSON) overflows the parser's recursion: a one-line
    DataError naming the file (what the CLI prints), not a RecursionError."""
    rng = np.random.default_rng(2)
    d = write_openpose(tmp_path / "07_2", "07_2", [_person(rng), _person(rng)])
    bad = sorted(d.iterdir())[1]
    bad.write_text('{"people": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(DataError) as e:
        load_openpose_dir(d)
    assert str(e.value) == f"{bad}: JSON nested too deeply to be an OpenPose frame"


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


@pytest.mark.parametrize(
    "damage,match",
    [
        ("drop_headpose", "missing column"),
        ("bad_gaze", "cannot parse"),
        ("three_gaze", "cannot parse"),
        ("numeric_id", "7_2"),
        ("duplicate", "more than once"),
    ],
)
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


@pytest.mark.parametrize(
    "damage,match",
    [
        ("value2", "0 or 1"),
        ("text", "0 or 1"),
        ("nocol", "missing column"),
        ("negframe", "non-negative"),
        ("npy2d", "1-D"),
        ("npyval", "0 or 1"),
        ("suffix", ".csv"),
    ],
)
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
    p = write_eaf(
        tmp_path / "07_2.eaf",
        {
            "food_lifted": [(7000, 7400, "fork"), (1000, 1500, "Fork "), (20000, 20300, "")],
            "food_to_mouth": [(8000, 8200, "")],
            "disruption": [(30000, 31000, "phone")],
        },
    )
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


@pytest.mark.parametrize(
    "damage,match",
    [
        ("badvalue", "spork"),
        ("missingtier", "missing tier"),
        ("xml", "not a readable ELAN"),
        ("diner", "7_2"),
        (
            "duplicate_annotation",
            r"07_2.eaf: tier 'food_to_mouth' has two annotations starting at 8000 ms \(8000-8200 ms '' and "
            r"8000-8200 ms '': a duplicate annotation\)",
        ),
        (
            "two_at_one_start",
            r"07_2.eaf: tier 'food_lifted' has two annotations starting at 1000 ms \(1000-1200 ms 'fork' and "
            r"1000-1600 ms 'spoon': two annotations at one start\)",
        ),
    ],
)
def test_eaf_damage(tmp_path, damage, match):
    p = tmp_path / "07_2.eaf"
    if damage == "missingtier":
        write_eaf(p, {"food_lifted": [(1000, 1200, "fork")]}, all_tiers=False)
    elif damage == "duplicate_annotation":
        write_eaf(p, {"food_lifted": [(1000, 1200, "fork")], "food_to_mouth": [(8000, 8200, "")] * 2})
    elif damage == "two_at_one_start":
        write_eaf(p, {"food_lifted": [(1000, 1200, "fork"), (1000, 1600, "spoon")]})
    else:
        write_eaf(p, {"food_lifted": [(1000, 1200, "spork" if damage == "badvalue" else "fork")]})
    if damage == "xml":
        p.write_text(p.read_text()[:300])
    with pytest.raises(DataError, match=match) as e:
        load_eaf(p, "7_2" if damage == "diner" else "07_2")
    assert str(p) in str(e.value)


# ----------------------------------------------------------------------------------------- all_samples.npy


def _frame(side_dict):
    cols = []
    for name, w in FEATURE_GROUPS:
        a = np.asarray(side_dict[name], np.float64)
        cols.append(a.reshape(len(a), w))
    return np.concatenate(cols, axis=1)


def _file_side(pos, k):
    """Which of the file's sides (main/left/right, the reference's naming) fills cache row k (spec.codiners)."""
    seat = (pos, *codiners(pos))[k]
    return "main" if seat == pos else ("left" if seat == REFERENCE_SIDES[pos][0] else "right")


def _save_samples(path, samples):
    arr = np.empty(len(samples), dtype=object)
    arr[:] = samples
    np.save(path, arr, allow_pickle=True)
    return path


def test_all_samples_layout_and_14_2_repair(tmp_path):
    rng = np.random.default_rng(5)
    samples = [
        sample_entry(rng, "07_2", 300, 1),
        sample_entry(rng, "14_2", 900, 0, short_left=3, flat_speaking=False),
        sample_entry(rng, "03_1", -40, 1),
        sample_entry(rng, "09_3", 5000, 0),
    ]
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
        for k in range(3):
            side = _file_side(int(s["main_id"][3]), k)
            full = _frame(s[side])
            if len(full) < 180:  # the documented repair: pad with the last frame
                full = np.concatenate([full, np.repeat(full[-1:], 180 - len(full), axis=0)])
            np.testing.assert_array_equal(d["x"][n, k], full[::2].astype(np.float32))
    np.testing.assert_allclose(d["bite"][0], [2.0 + 179 / 30.0, 7.0], rtol=1e-6)
    np.testing.assert_allclose(d["bite"][2], [2.0 + 179 / 30.0, 12.0], rtol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        d30, d5 = load_all_samples(p, fps=30), load_all_samples(p, fps=5)
    r = _file_side(2, 2)
    np.testing.assert_array_equal(d30["x"][0, 2], _frame(samples[0][r]).astype(np.float32))
    np.testing.assert_array_equal(d5["x"][0, 2], _frame(samples[0][r])[::6].astype(np.float32))
    with pytest.raises(ValueError, match="fps"):
        load_all_samples(p, fps=7)
    # speaking lands in the speaking column
    np.testing.assert_array_equal(
        d["x"][0, 0, :, SL["speaking"].start], np.asarray(samples[0]["main"]["speaking"])[::2].astype(np.float32)
    )


@pytest.mark.parametrize(
    "damage,match",
    [
        ("short_right", r"sample 1 \(diner 05_3\), right feature 'gaze': 170 frames"),
        ("short_main_14_2", r"sample 1 \(diner 14_2\), main feature 'face': 179 frames"),
        ("nan_label", "label"),
        ("nan_bite", r"sample 1 .*'num_bites'.*finite"),
        ("numeric_id", "main_id"),
        ("wrong_width", r"'body'.*shape"),
    ],
)
def test_all_samples_damage(tmp_path, damage, match):
    rng = np.random.default_rng(6)
    samples = [sample_entry(rng, "07_2", 300, 1), sample_entry(rng, "14_2" if "14_2" in damage else "05_3", 600, 0)]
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


def test_import_real_round_trip(tmp_path):
    truth = build_real(tmp_path / "raw")
    with pytest.warns(UserWarning, match="NaN-padding"):
        out = import_real(tmp_path / "out", **real_roots(tmp_path / "raw"))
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
            assert np.isnan(f[5, SL["gaze"].start : SL["headpose"].stop]).all()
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
        ["07_1", 7000, "fork"],
        ["07_1", 26000, "spoon"],
        ["07_2", 9000, "hand"],
    ]
    assert len(ev[ev["tier"] == "mouth_open"]) == 6
    lab = read_label_table(out / "labels.csv")
    expect = derive_labels(ev, fps=30, n_frames={"07": N07, "09": N07})
    assert lab.values.tolist() == expect.values.tolist()
    l07 = lab[lab["Session Number"] == "07"]
    # reference rule: the 19 s gap of 07_1 (570 frames < 931) has no negative
    assert l07[["Name", "Start Frame", "label"]].values.tolist() == [["07_1", 30, 1], ["07_1", 600, 1], ["07_2", 90, 1]]


def test_import_real_label_table_and_unknown_session(tmp_path):
    raw = tmp_path / "raw"
    tiny_real(raw)
    lt = pd.DataFrame(
        {
            "Name": ["07_1", "07_3"],
            "Session Number": ["07", "07"],
            "Person Number": [1, 3],
            "Start Frame": [10, 15],
            "label": [1, 0],
        }
    )
    write_label_table(lt, tmp_path / "labels.csv")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **real_roots(raw), label_table=tmp_path / "labels.csv")
    back = read_label_table(out / "labels.csv")
    assert back[["Name", "Start Frame", "label"]].values.tolist() == [["07_1", 10, 1], ["07_3", 15, 0]]
    lt2 = pd.concat(
        [
            lt,
            pd.DataFrame(
                {"Name": ["12_1"], "Session Number": ["12"], "Person Number": [1], "Start Frame": [5], "label": [1]}
            ),
        ]
    )
    write_label_table(lt2, tmp_path / "labels2.csv")
    with pytest.raises(DataError, match=r"labels2.csv.*\['12'\]"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import_real(tmp_path / "out2", **real_roots(raw), label_table=tmp_path / "labels2.csv")


@pytest.mark.parametrize(
    "damage,match",
    [
        ("eaf_unknown_session", r"31_1.eaf.*unknown session"),
        ("numeric_dir", r"7_2.*'7_2'"),
        ("missing_rtgene", r"no RT-GENE .csv for diner 07_3"),
        ("partial_speaking", r"speaking files for"),
        ("truncated_speaking", r"07_1.npy.*max_pad_seconds"),
        ("both_speaking", r"more than one speaking entry for diner 07_2"),
        ("unknown_selected", r"session 08"),
        ("duplicate_eaf_annotation", r"07_3.eaf: tier 'food_to_mouth' has two annotations starting at 9000 ms"),
    ],
)
def test_import_real_damage(tmp_path, damage, match):
    raw = tmp_path / "raw"
    tiny_real(raw)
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
    elif damage == "duplicate_eaf_annotation":  # a bite annotated twice would double num_bites
        write_eaf(
            raw / "eaf" / "07_3.eaf", {"food_lifted": [(7000, 7100, "fork")], "food_to_mouth": [(9000, 9300, "")] * 2}
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(DataError, match=match):
            import_real(tmp_path / "out", **real_roots(raw), **kw)
    assert not (tmp_path / "out" / "meta.json").exists()


def test_import_real_eaf_mapping(tmp_path):
    raw = tmp_path / "raw"
    tiny_real(raw, n=250)
    mapping = {}
    for pos in (1, 2, 3):
        src = raw / "eaf" / f"07_{pos}.eaf"
        dst = raw / "eaf" / f"session7_person{pos}.eaf"
        src.rename(dst)
        mapping[f"07_{pos}"] = dst
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **{**real_roots(raw), "eaf_root": mapping})
    ev = load_events(out)
    assert ev[ev["tier"] == "food_lifted"]["start_ms"].tolist() == [7000, 26000, 9000]
    assert sorted(read_meta(out)["params"]["eaf_root"]) == ["07_1", "07_2", "07_3"]


# ----------------------------------------------------------------------------------------- real layouts


def test_openpose_empty_face_list_null_and_infinity(tmp_path):
    rng = np.random.default_rng(20)
    people = [person(rng), (person(rng)[0], None), person(rng)]
    d = write_openpose(tmp_path / "07_2", "07_2", people)
    f2 = sorted(d.iterdir())[2]
    doc = json.loads(f2.read_text())
    doc["people"][0]["pose_keypoints_2d"][3 * 3] = None  # body point 3: x is null
    doc["people"][0]["face_keypoints_2d"][5 * 3 + 2] = float("inf")  # face point 5: confidence Infinity
    doc["people"][0]["face_keypoints_2d"][6 * 3 + 1] = float("-inf")  # face point 6: y -Infinity
    f2.write_text(json.dumps(doc))
    assert "Infinity" in f2.read_text() and "null" in f2.read_text()
    stats = {}
    with pytest.warns(UserWarning, match="07_2: 2 infinite keypoint value"):
        a = load_openpose_dir(d, stats=stats)
    assert stats["inf"] == 2
    np.testing.assert_array_equal(a[0], expected_openpose_row(people[0]).astype(np.float32))
    np.testing.assert_array_equal(a[1], expected_openpose_row(people[1]).astype(np.float32))
    assert np.isfinite(a[1, :28]).all() and np.isnan(a[1, 28:]).all()  # empty face list: face missing only
    want = expected_openpose_row(people[2])
    want[[3, 17]] = np.nan  # body point 3 (kept index 3): x and y
    want[[28 + 5, 98 + 5, 28 + 6, 98 + 6]] = np.nan  # face points 5 and 6
    np.testing.assert_array_equal(a[2], want.astype(np.float32))


@pytest.mark.parametrize("value,shown", [(True, "true"), ("12.5", '"12.5"'), ([1], "[1]")])
def test_openpose_non_numbers_refused(tmp_path, value, shown):
    rng = np.random.default_rng(21)
    d = write_openpose(tmp_path / "07_2", "07_2", [person(rng), person(rng)])
    f = sorted(d.iterdir())[1]
    doc = json.loads(f.read_text())
    doc["people"][0]["pose_keypoints_2d"][4] = value
    f.write_text(json.dumps(doc))
    with pytest.raises(DataError, match=rf"{f.name}: people\[0\].pose_keypoints_2d\[4\] is {re.escape(shown)}"):
        load_openpose_dir(d)


def test_rtgene_plain_frame_numbers_as_the_reference_reads_them(tmp_path):
    gaze = [(0.125, -0.25), (0.5, 0.375), (-0.0625, 1.25)]
    head = [(1.5, -3.0), (0.25, 0.75), (-1.5, 0.5)]
    ref = load_rtgene_csv(write_rtgene(tmp_path / "a.csv", "07_2", [0, 1, 3], gaze, head), n_frames=5)
    for index in (False, True):
        p = _write_rtgene(tmp_path / f"07_2_{index}.csv", "07_2", [0, 1, 3], gaze, head, names="plain", index=index)
        assert pd.read_csv(p)["name"].tolist() == [0, 1, 3]  # what the reference's int(name) reads
        np.testing.assert_array_equal(load_rtgene_csv(p, n_frames=5), ref)
    p = _write_rtgene(tmp_path / "mixed.csv", "07_2", [0, 1, 3], gaze, head, names="plain")
    df = pd.read_csv(p, dtype=str)
    df.loc[1, "name"] = "07_2_00001"
    df.to_csv(p, index=False)
    with pytest.raises(DataError, match="mixed.csv: 'name' mixes plain frame numbers"):
        load_rtgene_csv(p)


def test_rtgene_inf_read_as_missing(tmp_path):
    p = tmp_path / "07_2.csv"
    pd.DataFrame(
        {
            "name": ["0", "1", "2"],
            "gaze": ["[0.5, inf]", "[0.25, 0.5]", "[-Infinity, 0.125]"],
            "headpose": ["[1.0, 2.0]", "[inf, -inf]", "[0.5, 0.5]"],
        }
    ).to_csv(p, index=False)
    stats = {}
    with pytest.warns(UserWarning, match=r"07_2.csv: 4 infinite gaze/head-pose value\(s\) read as missing"):
        a = load_rtgene_csv(p, stats=stats)
    assert stats["inf"] == 4
    expect = np.array([[0.5, np.nan, 1, 2], [0.25, 0.5, np.nan, np.nan], [np.nan, 0.125, 0.5, 0.5]], np.float32)
    np.testing.assert_array_equal(a, expect)


def test_speaking_status_per_session(tmp_path):
    p = tmp_path / "07.npy"
    np.save(p, np.array([0, 1, 2, 3, 3, 0, 2]))
    st = load_speaking_status(p)
    for seat in (1, 2, 3):
        np.testing.assert_array_equal(speaking_of(st, seat), (np.array([0, 1, 2, 3, 3, 0, 2]) == seat))
    np.save(p, np.array([0.0, np.nan, 2.0]))
    v = speaking_of(load_speaking_status(p), 2)
    assert v[0] == 0 and np.isnan(v[1]) and v[2] == 1
    for bad, frag in [
        (np.array([0, 4]), "got 4.0 at frame 1"),
        (np.array([0, 2.5]), "got 2.5 at frame 1"),
        (np.array([1, -1]), "at frame 1"),
        (np.array([0, np.inf]), "got inf at frame 1"),
        (np.array([True, False]), "dtype bool"),
    ]:
        np.save(p, bad)
        with pytest.raises(DataError, match=rf"07.npy: .*{re.escape(frag)}"):
            load_speaking_status(p)


def _reference_raw(root, n=300):
    """Two sessions in the reference's layouts: OpenPose JSON folders, RT-GENE CSVs with plain frame
    numbers, speaking/{session}.npy seat status (none for 09), one ELAN file per diner."""
    rng = np.random.default_rng(22)
    truth = {"status": {}}
    for s in ("07", "09"):
        st = rng.integers(0, 4, n)
        if s != "09":
            (root / "speaking").mkdir(parents=True, exist_ok=True)
            np.save(root / "speaking" / f"{s}.npy", st)
            truth["status"][s] = st
        for pos in (1, 2, 3):
            d = f"{s}_{pos}"
            people = [None if i % 60 == 9 else (person(rng)[0], None) if i % 45 == 4 else person(rng) for i in range(n)]
            write_openpose(root / "openpose" / d, d, people)
            frames = [f for f in range(n) if f % 25 != 3]
            gaze = rng.integers(-40, 40, (len(frames), 2)) / 64
            head = rng.integers(-100, 100, (len(frames), 2)) / 32
            (root / "rtgene").mkdir(parents=True, exist_ok=True)
            _write_rtgene(root / "rtgene" / f"{d}.csv", d, frames, gaze, head, names="plain")
            (root / "eaf").mkdir(parents=True, exist_ok=True)
            write_eaf(
                root / "eaf" / f"{d}.eaf", {"food_lifted": [(7000, 7300, "fork")], "food_to_mouth": [(8100, 8600, "")]}
            )
            truth[d] = (people, frames, gaze, head)
    f = root / "openpose" / "07_3" / "07_3_000000000010_keypoints.json"
    doc = json.loads(f.read_text())
    doc["people"][0]["pose_keypoints_2d"][0] = float("inf")
    f.write_text(json.dumps(doc))
    return truth


def test_import_reference_layout_and_cache(tmp_path):
    from sonnet_jax.data.cache import load_windows
    from sonnet_jax.data.windows import build_windows

    raw = tmp_path / "raw"
    truth = _reference_raw(raw)
    with pytest.warns(UserWarning, match="infinite keypoint"):
        out = import_real(tmp_path / "out", **real_roots(raw))
    meta = read_meta(out)
    assert meta["inf_read_as_missing"] == {"07": 1, "09": 0}
    s07, s09 = load_session(out, "07"), load_session(out, "09")
    assert s07.has_speaking and not s09.has_speaking
    for s in (s07, s09):
        for k in range(3):
            d = f"{s.session}_{k + 1}"
            people, frames, gaze, head = truth[d]
            f = s.features[k]
            for i in (0, 4, 9, 49, 299):
                want = expected_openpose_row(people[i])
                np.testing.assert_array_equal(f[i, :168], want.astype(np.float32))
            np.testing.assert_array_equal(f[frames, SL["gaze"]], gaze.astype(np.float32))
            np.testing.assert_array_equal(f[frames, SL["headpose"]], head.astype(np.float32))
            spk = f[:, SL["speaking"].start]
            if s.session == "09":
                assert np.isnan(spk).all()
            else:
                np.testing.assert_array_equal(spk, (truth["status"]["07"] == k + 1).astype(np.float32))
    assert np.isnan(s07.features[2, 10, [0, 14]]).all()  # the Infinity point is missing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cache = build_windows(out, tmp_path / "cache", fps=15.0)
    w, _ = load_windows(cache)
    assert len(w) > 0 and np.isfinite(np.asarray(w.x)).all()
    assert w.manifest["nonfinite_per_session"]["07"]["inf"] == 1
    assert w.manifest["sessions_without_speaking"] == ["09"]


def test_import_refuses_both_speaking_kinds(tmp_path):
    raw = tmp_path / "raw"
    _reference_raw(raw, n=120)
    np.save(raw / "speaking" / "07_1.npy", np.zeros(120))
    with pytest.raises(DataError, match="session 07 has both a per-session speaking file"):
        import_real(tmp_path / "out", **real_roots(raw))
    (raw / "speaking" / "07_1.npy").unlink()
    np.save(raw / "speaking" / "7.npy", np.zeros(120))
    with pytest.raises(DataError, match=r"7.npy: name: .*2-digit session id"):
        import_real(tmp_path / "out", **real_roots(raw))


def _reference_world(rng, sessions=("14", "09"), n=900):
    feats, status, rows, lab = {}, {}, [], []
    for s in sessions:
        f = (rng.integers(-400, 400, (3, n, FRAME_WIDTH)) / 4).astype(np.float64)
        f[:, 50:60, : SL["face"].stop] = np.nan
        st = rng.integers(0, 4, n) if s != "09" else None
        for q in (1, 2, 3):
            rows += [
                (s, f"{s}_{q}", "food_lifted", 6000 + 1000 * q, 6300 + 1000 * q, "fork"),
                (s, f"{s}_{q}", "food_to_mouth", 7000 + 1000 * q, 7300 + 1000 * q, ""),
            ]
            lab += [(f"{s}_{q}", s, q, start, k % 2) for k, start in enumerate((0, 240, 600))]
        feats[s], status[s] = f, st
    ev = pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    labels = pd.DataFrame(lab, columns=["Name", "Session Number", "Person Number", "Start Frame", "label"])
    return feats, status, ev, labels


def test_all_samples_reference_layout(tmp_path):
    """all_samples.npy as the reference writes it: None speaking in session 09, the one shorter left
    co-diner array of 14_2, an Inf value; co-diners land in spec.codiners's order."""
    from tests.hhcd_fixtures import reference_samples, save_samples

    rng = np.random.default_rng(23)
    feats, status, ev, labels = _reference_world(rng)
    samples = reference_samples(feats, ev, labels, status)
    k142 = [i for i, s in enumerate(samples) if s["main_id"] == "14_2"][1]
    for g in ("body", "face", "gaze", "headpose", "speaking"):
        samples[k142]["left"][g] = samples[k142]["left"][g][:177]
    samples[0]["main"]["gaze"][5, 1] = np.inf
    p = save_samples(tmp_path / "all_samples.npy", samples)
    report = {}
    with pytest.warns(UserWarning) as rec:
        d = load_all_samples(p, fps=30, report=report)
    msgs = " ".join(str(r.message) for r in rec)
    assert "14_2" in msgs and "1 infinite feature value" in msgs
    assert report["sessions_without_speaking"] == ["09"]
    assert report["nonfinite_per_session"]["14"]["inf"] == 1
    x = d["x"]
    assert np.isnan(x[0, 0, 5, SL["gaze"].start + 1]) and not np.isinf(x).any()
    for n, s in enumerate(samples):
        pos = int(s["main_id"][3])
        start = int(s["start_frame"])
        for k, seat in enumerate((pos, *codiners(pos))):
            want = feats[s["main_id"][:2]][seat - 1, start : start + 180].copy()
            if s["main_id"][:2] == "09":
                want[:, SL["speaking"].start] = np.nan
            else:
                want[:, SL["speaking"].start] = status[s["main_id"][:2]][start : start + 180] == seat
            if n == k142 and _file_side(pos, k) == "left":
                want[177:] = want[176]
            if n == 0 and k == 0:
                want[5, SL["gaze"].start + 1] = np.nan
            np.testing.assert_array_equal(x[n, k], want.astype(np.float32))
        assert d["bite"][n].tolist() == pytest.approx(
            [s["main"]["time_since_last_bite"][-1], s["main"]["num_bites"][-1]]
        )
    # the food_to_mouth column, not the food_lifted one the file also holds
    assert any(abs(s["main"]["time_since_last_lifted"][-1] - d["bite"][n, 0]) > 0.5 for n, s in enumerate(samples))


class _Evil:
    """Pickles as a call to os.system: what a hostile all_samples.npy would hold."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _EvilEval:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (eval, (f"open({str(self.marker)!r}, 'w')",))


@pytest.mark.parametrize("cls,shown", [(_Evil, "posix.system"), (_EvilEval, "builtins.eval")])
def test_all_samples_malicious_pickle_does_not_run(tmp_path, cls, shown):
    from sonnet_jax.cli import main

    marker = tmp_path / "pwned"
    rng = np.random.default_rng(24)
    samples = [sample_entry(rng, "07_2", 300, 1), sample_entry(rng, "07_1", 600, 0)]
    samples[1]["label"] = cls(marker)
    p = tmp_path / "evil.npy"
    np.save(p, np.array(samples, dtype=object), allow_pickle=True)
    np.load(p, allow_pickle=True)  # numpy's own loader runs the payload: the file is hostile
    assert marker.exists()
    marker.unlink()
    with pytest.raises(DataError, match=rf"evil.npy: unsafe or damaged pickle: refuses to import {shown}"):
        load_all_samples(p)
    assert main(["windows", str(p), "--out", str(tmp_path / "cache"), "--quiet"]) == 2
    assert not marker.exists() and not (tmp_path / "cache").exists()


def test_all_samples_not_an_object_array(tmp_path):
    p = tmp_path / "all_samples.npy"
    np.save(p, np.zeros((3, 4)))
    with pytest.raises(DataError, match=r"all_samples.npy: holds a float64 array of shape \(3, 4\)"):
        load_all_samples(p)
    p.write_bytes(b"not numpy at all")
    with pytest.raises(DataError, match="all_samples.npy: not a readable .npy file"):
        load_all_samples(p)
    rng = np.random.default_rng(25)
    samples = [sample_entry(rng, "09_2", 300, 1), sample_entry(rng, "09_1", 600, 0)]
    samples[1]["main"]["speaking"] = None
    np.save(p, np.array(samples, dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match=r"sample 1 \(diner 09_1\): speaking is None for \['main'\]"):
        load_all_samples(p)


def test_all_samples_written_by_numpy_1(tmp_path):
    """The reference ran numpy 1.x, whose pickles name numpy.core.multiarray: read the same."""
    rng = np.random.default_rng(26)
    p = tmp_path / "all_samples.npy"
    samples = [sample_entry(rng, "07_2", 300, 1), sample_entry(rng, "07_1", 600, 0)]
    np.save(p, np.array(samples, dtype=object), allow_pickle=True)
    new = load_all_samples(p)
    b = p.read_bytes()
    assert b"\x8cnumpy._core.multiarray".replace(b"\x8c", b"\x8c\x16") in b
    p.write_bytes(b.replace(b"\x8c\x16numpy._core.multiarray", b"\x8c\x15numpy.core.multiarray"))
    assert b"numpy._core" not in p.read_bytes()
    old = load_all_samples(p)
    for k in new:
        np.testing.assert_array_equal(old[k], new[k])
