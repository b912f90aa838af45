"""Label windows (the reference rule and the random placement), the label table file, the `labels` command."""

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.cli import main
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import LABEL_COLUMNS, derive_labels, frames_of_ms, read_label_table, write_label_table

EVENT_COLUMNS = ["session", "diner", "tier", "start_ms", "end_ms", "value"]


def _events(lifts, session="01"):
    """food_lifted rows (times in ms) plus a food_to_mouth after each, for {diner: [ms, ...]}."""
    rows = []
    for d, ts in lifts.items():
        for t in ts:
            rows.append((session, d, "food_lifted", int(t), int(t) + 400, "fork"))
            rows.append((session, d, "food_to_mouth", int(t) + 1500, int(t) + 2500, "fork"))
    return pd.DataFrame(rows, columns=EVENT_COLUMNS)


def _reference_oracle(events):
    """The reference rule (docs/formats.md, "From events to windows"), written out plainly
    (independent of sonnet_jax.data.labels)."""
    rows = []
    for diner in sorted(set(events["diner"])):
        ms = events[(events["diner"] == diner) & (events["tier"] == "food_lifted")]["start_ms"]
        lifts = sorted(set(int(m * 0.030) for m in ms))
        for f in lifts:
            if f - 180 >= 0:
                rows.append((diner, diner[:2], int(diner[3]), f - 180, 1))
        for a, b in zip(lifts[:-1], lifts[1:]):
            for j in range(int((b - a) / 931)):
                rows.append((diner, diner[:2], int(diner[3]), a + 465 * (j + 1), 0))
    rows.sort(key=lambda r: (r[0], r[3], r[4]))
    return pd.DataFrame(rows, columns=list(LABEL_COLUMNS))


# lifts (ms) around every threshold of the rule: truncated frames (1033 ms -> frame 30, rounding would
# give 31), gaps of 930 / 931 / 1861 / 1862 frames, a long gap, a lift before 6 s, two lifts in one frame
FIXTURE = {
    "01_1": [7_033, 38_033, 69_067, 131_100, 193_166, 230_000, 500_000],
    "01_2": [3_000, 40_000, 40_010, 75_500, 100_200],
    "01_3": [6_000, 6_034, 48_999, 111_100],
}


def test_reference_rule_reproduces_an_independent_table_row_for_row():
    ev = _events(FIXTURE)
    got = derive_labels(ev)
    want = _reference_oracle(ev)
    pd.testing.assert_frame_equal(got, want, check_dtype=False)
    assert all(isinstance(v, str) for v in got["Name"]) and all(isinstance(v, str) for v in got["Session Number"])
    assert got.dtypes.iloc[2:].tolist() == [np.int64] * 3
    assert (got.label == 0).sum() >= 10 and (got.label == 1).sum() >= 12


def test_hand_checked_cases():
    def negatives(lifts_ms, diner="01_1"):
        lab = derive_labels(_events({diner: lifts_ms}))
        return lab.loc[lab.label == 0, "Start Frame"].tolist()

    assert negatives([10_000, 40_999]) == []  # 30.999 s gap (929 frames): none
    assert negatives([10_000, 41_000]) == []  # 31.0 s = 930 frames < 931: none
    assert negatives([10_000, 41_034]) == [300 + 465]  # 31.034 s = 931 frames: one, 15.5 s after
    assert negatives([10_000, 72_100]) == [300 + 465, 300 + 930]  # 62.1 s: two
    lab = derive_labels(_events({"01_1": [3_000, 20_000]}))  # a lift at 3 s: its window starts at -90
    assert lab.loc[lab.label == 1, "Start Frame"].tolist() == [600 - 180]
    # frames are truncated: 1033 ms * 0.030 = 30.99 -> 30; 7_033 ms -> 210 (rounding would give 211)
    assert frames_of_ms([1033, 7_033, 999]).tolist() == [30, 210, 29]
    lab = derive_labels(_events({"01_1": [7_033, 9_000]}))
    assert lab["Start Frame"].tolist() == [210 - 180, 270 - 180]


def test_windows_past_the_recording_are_dropped():
    lab = derive_labels(_events({"01_1": [10_000, 40_000, 80_000]}), n_frames={"01": 2000})
    assert (lab["Start Frame"] + 180 <= 2000).all()
    assert lab["Start Frame"].tolist() == [120, 1020, 1200 + 465]  # the positive ending at 2400 is gone
    with pytest.raises(DataError, match="without features"):
        derive_labels(_events({"01_1": [10_000]}), n_frames={"02": 1000})


def test_other_frame_rates_scale_the_constants():
    ev = _events({"01_1": [10_000, 72_100]})
    lab15 = derive_labels(ev, fps=15.0)
    # 15 fps: lifts at 150 and 1081, window 90, minimum gap 465.5, step 232.5 (offsets truncated)
    assert lab15.loc[lab15.label == 1, "Start Frame"].tolist() == [60, 991]
    assert lab15.loc[lab15.label == 0, "Start Frame"].tolist() == [150 + 232, 150 + 465]
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="fps"):
            derive_labels(ev, fps=bad)


def test_label_table_round_trip_keeps_string_ids(tmp_path):
    lab = derive_labels(_events(FIXTURE))
    write_label_table(lab, tmp_path / "l.csv")
    back = read_label_table(tmp_path / "l.csv")
    assert back["Session Number"].tolist() == ["01"] * len(lab)
    pd.testing.assert_frame_equal(back, lab)
    assert [p.name for p in tmp_path.iterdir()] == ["l.csv"]  # no temporary left behind


def _negatives_between(lab, name, a, b):
    s = lab[(lab.Name == name) & (lab.label == 0)]["Start Frame"]
    return sorted(s[(s >= a) & (s < b)])


def test_random_placement():
    lifts = {
        "01_1": [10_000, 60_000, 75_000, 200_000, 262_100],
        "01_2": [5_000, 31_000, 90_000],
        "01_3": [12_000, 300_000],
    }
    ev = _events(lifts)
    ref = derive_labels(ev)
    rnd = derive_labels(ev, negatives="random", seed=1)
    pos = lambda d: d.loc[d.label == 1, ["Name", "Start Frame"]].values.tolist()  # noqa: E731
    assert pos(ref) == pos(rnd)
    # same count in every gap; each random negative starts >= one window after the earlier lift and
    # ends >= one window before the next; negatives of one gap do not overlap
    for name, ms in lifts.items():
        f = sorted(int(m * 0.030) for m in ms)
        for a, b in zip(f[:-1], f[1:]):
            r, q = (_negatives_between(d, name, a, b) for d in (rnd, ref))
            assert len(r) == len(q) == int((b - a) / 931)
            assert all(a + 180 <= s and s + 180 <= b - 180 for s in r)
            assert all(y - x >= 180 for x, y in zip(r[:-1], r[1:]))
    # spread over the gap, not the fixed offsets; reproducible from the seed; another seed differs
    assert set(rnd.loc[rnd.label == 0, "Start Frame"]) != set(ref.loc[ref.label == 0, "Start Frame"])
    pd.testing.assert_frame_equal(rnd, derive_labels(ev, negatives="random", seed=1))
    assert not rnd.equals(derive_labels(ev, negatives="random", seed=2))
    with pytest.raises(ValueError, match="negatives"):
        derive_labels(ev, negatives="middle")


def test_random_placement_breaks_the_fixed_time_since_lift():
    # one diner, 40 gaps of 100 s (3 negatives each): the reference puts the negatives' last frames
    # 21.47 s after a lift, then +15.5 s
    ev = _events({"01_1": [10_000 + 100_000 * k for k in range(41)]})
    lift_frames = np.array([int((10_000 + 100_000 * k) * 0.030) for k in range(41)])

    def since_lift(lab):
        end = lab.loc[lab.label == 0, "Start Frame"].to_numpy() + 179  # the window's last frame
        prev = lift_frames[np.searchsorted(lift_frames, end) - 1]
        return (end - prev) / 30.0

    ref, rnd = since_lift(derive_labels(ev)), since_lift(derive_labels(ev, negatives="random", seed=0))
    assert set(np.round(ref, 2)) == {21.47, 36.97, 52.47}
    assert len(set(np.round(rnd, 2))) > 0.9 * len(rnd) and rnd.min() >= 359 / 30 and rnd.max() <= (3000 - 181) / 30


# ------------------------------------------------------------------------------- the `labels` command


def _write_events(path, lifts):
    _events(lifts).to_csv(path, index=False)
    return path


def test_labels_command(tmp_path, capsys):
    ev = _write_events(tmp_path / "events.csv", {"01_1": [3_000, 40_000, 72_000], "01_2": [9_000, 100_000]})
    out = tmp_path / "labels.csv"
    assert main(["labels", "--events", str(ev), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    want = _reference_oracle(pd.read_csv(ev, dtype={"session": str}))
    pd.testing.assert_frame_equal(read_label_table(out), want, check_dtype=False)
    # 01_1: lifts at frames 90 (dropped positive), 1200, 2160: gaps 1110, 960 -> 1 + 1; 01_2: gap 2730 -> 2
    assert "4 positives, 4 negatives" in text and "1 positive(s) dropped" in text
    assert "session 01: 4 positives, 4 negatives" in text
    # an existing file is not replaced without --overwrite; --overwrite replaces only a label table
    before = out.read_bytes()
    assert main(["labels", "--events", str(ev), "--out", str(out), "--negatives", "random"]) == 2
    assert "--overwrite" in capsys.readouterr().err and out.read_bytes() == before
    assert (
        main(["labels", "--events", str(ev), "--out", str(out), "--negatives", "random", "--seed", "3", "--overwrite"])
        == 0
    )
    rnd = read_label_table(out)
    neg = lambda d: set(d.loc[d.label == 0, "Start Frame"])  # noqa: E731
    assert (rnd.label == 0).sum() == 4 and neg(rnd) != neg(want)
    other = tmp_path / "notes.csv"
    other.write_text("my,own\n1,2\n")
    assert main(["labels", "--events", str(ev), "--out", str(other), "--overwrite"]) == 2
    assert "not a label table" in capsys.readouterr().err and other.read_text() == "my,own\n1,2\n"
    assert main(["labels", "--events", str(ev), "--out", str(ev), "--overwrite"]) == 2  # never the input
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path)]) == 2  # a folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["events.csv", "labels.csv", "notes.csv"]


def test_labels_command_bad_events(tmp_path, capsys):
    ev = tmp_path / "events.csv"
    ev.write_text("session,diner,tier,start_ms,end_ms,value\n01,01_1,food_lifted,1000.5,1400,fork\n")
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path / "l.csv")]) == 2
    err = capsys.readouterr().err
    assert str(ev) in err and "start_ms" in err and "line 2" in err
    ev.write_text("session,diner,tier,start_ms,end_ms,value\n01,01_1,mouth_open,1000,1400,\n")
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path / "l.csv")]) == 2
    assert "no food_lifted" in capsys.readouterr().err
    assert not (tmp_path / "l.csv").exists()
