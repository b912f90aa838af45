import pandas as pd
import pytest

from sonnet_jax.data.labels import derive_labels, read_label_table, write_label_table
from sonnet_jax.data.session import DataError


def _events(lifts):
    return pd.DataFrame([("01", d, "food_lifted", int(t * 1000), int(t * 1000) + 400, "fork")
                         for d, ts in lifts.items() for t in ts],
                        columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])


def test_positive_and_negative_windows():
    # gaps: 20 s -> one negative (starts 6 s after, ends 8 s before the next); 15 s -> none (too short)
    lab = derive_labels(_events({"01_1": [10.0, 30.0, 45.0], "01_2": [3.0, 40.0]}))
    got = {(r.Name, r._4, r.label) for r in lab.itertuples()}
    assert ("01_1", 300 - 180, 1) in got and ("01_1", 900 - 180, 1) in got and ("01_1", 1350 - 180, 1) in got
    assert ("01_1", 300 + 180, 0) in got
    assert [r for r in got if r[0] == "01_1" and r[2] == 0] == [("01_1", 480, 0)]
    # 01_2: the lift at 3 s has no full window before it (start frame < 0): dropped; 37 s gap -> one negative
    assert {r for r in got if r[0] == "01_2"} == {("01_2", 1200 - 180, 1), ("01_2", 90 + 180, 0)}
    every = derive_labels(_events({"01_2": [3.0, 40.0]}), negatives_per_gap="all")
    assert sorted(every.loc[every.label == 0, "Start Frame"]) == [270, 450, 630, 810]


def test_windows_past_the_recording_are_dropped():
    lab = derive_labels(_events({"01_1": [10.0, 40.0]}), n_frames={"01": 1000})
    assert (lab["Start Frame"] + 180 <= 1000).all() and len(lab) == 2
    with pytest.raises(DataError, match="without features"):
        derive_labels(_events({"01_1": [10.0]}), n_frames={"02": 1000})


def test_label_table_round_trip_keeps_string_ids(tmp_path):
    lab = derive_labels(_events({"01_1": [10.0, 40.0]}))
    write_label_table(lab, tmp_path / "l.csv")
    back = read_label_table(tmp_path / "l.csv")
    assert back["Session Number"].tolist() == ["01"] * len(lab)
    pd.testing.assert_frame_equal(back, lab.reset_index(drop=True))


@pytest.mark.parametrize("per_gap", [1, "all"])
def test_random_negative_placement_stays_inside_the_gap(per_gap):
    lifts = {"01_1": [10.0, 60.0, 75.0, 130.0], "01_2": [5.0, 31.0, 90.0], "01_3": [12.0, 200.0]}
    ref = derive_labels(_events(lifts), negatives_per_gap=per_gap)
    rnd = derive_labels(_events(lifts), negatives_per_gap=per_gap, negative_start="random", seed=1)
    # same positives, same number of negatives per diner
    pos = lambda d: d.loc[d.label == 1, ["Name", "Start Frame"]].values.tolist()  # noqa: E731
    assert pos(ref) == pos(rnd)
    assert ref.groupby("Name").label.apply(lambda s: (s == 0).sum()).to_dict() == \
        rnd.groupby("Name").label.apply(lambda s: (s == 0).sum()).to_dict()
    # every random negative lies in its gap: >= one window after the earlier lift, ends >= one window before the next
    for r in rnd[rnd.label == 0].itertuples():
        f = sorted(int(t * 30) for t in lifts[r.Name])
        f1 = max(t for t in f if t <= r._4)
        f2 = min(t for t in f if t > r._4)
        assert r._4 >= f1 + 180 and r._4 + 180 <= f2 - 180
    # the offsets are not all zero (the reference placement), and are reproducible from the seed
    assert (rnd.loc[rnd.label == 0, "Start Frame"].values != ref.loc[ref.label == 0, "Start Frame"].values).any()
    again = derive_labels(_events(lifts), negatives_per_gap=per_gap, negative_start="random", seed=1)
    pd.testing.assert_frame_equal(rnd, again)
    other = derive_labels(_events(lifts), negatives_per_gap=per_gap, negative_start="random", seed=2)
    assert not rnd.equals(other)
    with pytest.raises(ValueError, match="negative_start"):
        derive_labels(_events(lifts), negative_start="middle")
