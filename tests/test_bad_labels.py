"""Bad label tables and events tables: each is refused with a DataError naming the file, the line and the field."""

import pandas as pd
import pytest

from sonnet_jax.data import windows as W
from sonnet_jax.data.errors import DataError
from sonnet_jax.data.labels import read_events_table, read_label_table
from sonnet_jax.data.session import load_events

HEADER = ",Name,Session Number,Person Number,Start Frame,label\n"
GOOD = ["0,01_1,01,1,1024,1", "1,01_1,01,1,2000,0", "2,01_2,01,2,-29,1"]


def _table(tmp_path, rows, header=HEADER):
    p = tmp_path / "labels.csv"
    p.write_text(header + "".join(r + "\n" for r in rows))
    return p


# (case, the row put after the good rows (line 5 of the file), what the message must say)
BAD_ROWS = [
    ("fractional label", "3,01_1,01,1,3000,0.7", ["line 5", "'label'", "'0.7'", "not an integer"]),
    ("label written as a float", "3,01_1,01,1,3000,1.0", ["line 5", "'label'", "'1.0'"]),
    ("label 2", "3,01_1,01,1,3000,2", ["line 5", "'label'", "0 or 1"]),
    ("empty label", "3,01_1,01,1,3000,", ["line 5", "'label'", "not an integer"]),
    ("fractional start frame", "3,01_1,01,1,1204.7,1", ["line 5", "'Start Frame'", "'1204.7'"]),
    ("start frame with an exponent", "3,01_1,01,1,1e3,1", ["line 5", "'Start Frame'", "'1e3'"]),
    ("start frame as text", "3,01_1,01,1,frame12,1", ["line 5", "'Start Frame'"]),
    ("overflowing start frame", "3,01_1,01,1,99999999999999999999,1", ["line 5", "'Start Frame'", "out of range"]),
    ("overflowing negative frame", "3,01_1,01,1,-9223372036854775809,1", ["line 5", "out of range"]),
    ("start frame at 2**31", "3,01_1,01,1,2147483648,1", ["line 5", "out of range"]),
    ("fractional person number", "3,01_1,01,1.0,3000,1", ["line 5", "'Person Number'", "'1.0'"]),
    ("person number disagrees with Name", "3,01_1,01,2,3000,1", ["line 5", "Person Number", "'01_1'"]),
    ("diner id saved as a number", "3,1_1,01,1,3000,1", ["line 5", "'Name'", "'1_1'"]),
    ("diner position 4", "3,01_4,01,4,3000,1", ["line 5", "'Name'", "'01_4'"]),
    ("session saved as a number", "3,01_1,1,1,3000,1", ["line 5", "'Session Number'", "'1'"]),
    ("Name in another session", "3,02_1,01,1,3000,1", ["line 5", "'02_1'", "'01'"]),
    ("duplicate row", "3,01_1,01,1,1024,1", ["the same row appears twice", "lines 2, 5", "'01_1'"]),
    ("window labelled 0 and 1", "3,01_1,01,1,2000,1", ["labelled both 0 and 1", "lines 3, 5", "2000"]),
    ("duplicate of a dropped negative-start row", "3,01_2,01,2,-29,1", ["appears twice", "lines 4, 5"]),
]


@pytest.mark.parametrize("case,row,says", BAD_ROWS, ids=[c for c, _, _ in BAD_ROWS])
def test_bad_label_rows_are_refused(tmp_path, case, row, says):
    p = _table(tmp_path, GOOD + [row])
    with pytest.raises(DataError) as e:
        read_label_table(p)
    msg = str(e.value)
    assert str(p) in msg, msg
    for s in says:
        assert s in msg, (s, msg)


BAD_FILES = [
    (
        "missing column",
        lambda p: p.write_text(",Name,Session Number,Start Frame,label\n0,01_1,01,5,1\n"),
        ["missing column(s) ['Person Number']"],
    ),
    ("empty file", lambda p: p.write_text(""), ["empty file"]),
    ("not UTF-8", lambda p: p.write_bytes(HEADER.encode() + b"0,01_1,01,1,\xff\xfe,1\n"), ["not UTF-8"]),
    ("a folder", lambda p: p.mkdir(), ["not a file"]),
    ("no such file", lambda p: None, ["no such label table"]),
]


@pytest.mark.parametrize("case,make,says", BAD_FILES, ids=[c for c, _, _ in BAD_FILES])
def test_bad_label_files_are_refused(tmp_path, case, make, says):
    p = tmp_path / "labels.csv"
    make(p)
    with pytest.raises(DataError) as e:
        read_label_table(p)
    for s in says + [str(p)]:
        assert s in str(e.value), (s, str(e.value))


def test_good_table_reads_exactly(tmp_path):
    lab = read_label_table(_table(tmp_path, GOOD + ["3,01_3,01,3,+5,0", "4,09_3,09, 3 ,7,1"]))
    # the negative-start row is dropped; ids stay strings, values exact
    assert lab.values.tolist() == [
        ["01_1", "01", 1, 1024, 1],
        ["01_1", "01", 1, 2000, 0],
        ["01_3", "01", 3, 5, 0],
        ["09_3", "09", 3, 7, 1],
    ]


# ------------------------------------------------------------------------------- events tables

EV_HEADER = "session,diner,tier,start_ms,end_ms,value\n"
EV_GOOD = ["01,01_1,food_lifted,1000,1400,fork", "01,01_1,food_to_mouth,2500,3000,fork"]
BAD_EVENTS = [
    ("negative start_ms", "01,01_2,food_lifted,-5,1400,fork", ["'start_ms'", "'-5'", "line 4"]),
    ("fractional start_ms", "01,01_2,food_lifted,1000.5,1400,fork", ["'start_ms'", "1000.5", "line 4"]),
    ("start_ms as text", "01,01_2,food_lifted,soon,1400,fork", ["'start_ms'", "soon"]),
    ("empty start_ms", "01,01_2,food_lifted,,1400,fork", ["'start_ms'", "line 4"]),
    ("huge start_ms", "01,01_2,food_lifted,1e300,1400,fork", ["'start_ms'", "1e300"]),
    ("fractional end_ms", "01,01_2,food_lifted,1000,1400.25,fork", ["'end_ms'", "1400.25"]),
    ("negative end_ms", "01,01_2,food_lifted,1000,-1,fork", ["'end_ms'"]),
    ("diner id saved as a number", "01,1_2,food_lifted,1000,1400,fork", ["'diner'", "'1_2'", "line 4"]),
    ("diner of another session", "01,02_2,food_lifted,1000,1400,fork", ["'02_2'", "session '01'", "line 4"]),
    ("session saved as a number", "1,01_2,food_lifted,1000,1400,fork", ["2-digit", "'1'"]),
    # the good rows are rows 1 and 2 (lines 2 and 3); the bad row is row 3 (line 4)
    (
        "exact duplicate row",
        "01,01_1,food_lifted,1000,1400,fork",
        ["row 3 (line 4 of a CSV) repeats row 1", "food_lifted of diner '01_1' at 1000 ms"],
    ),
    (
        "two events of one tier and diner at one start",
        "01,01_1,food_to_mouth,2500,3100,spoon",
        [
            "row 3 (line 4 of a CSV) starts at the same time as row 2 (end_ms 3000, value 'fork')",
            "food_to_mouth of diner '01_1' at 2500 ms (end_ms 3100, value 'spoon')",
        ],
    ),
]


@pytest.mark.parametrize("case,row,says", BAD_EVENTS, ids=[c for c, _, _ in BAD_EVENTS])
def test_bad_events_are_refused(tmp_path, case, row, says):
    p = tmp_path / "events.csv"
    p.write_text(EV_HEADER + "".join(r + "\n" for r in EV_GOOD + [row]))
    with pytest.raises(DataError) as e:
        read_events_table(p)
    for s in says + [str(p)]:
        assert s in str(e.value), (s, str(e.value))
    # a sessions directory's events.csv (windows, replay) goes through the same check (events.check_events)
    with pytest.raises(DataError) as e2:
        load_events(tmp_path)
    # load_events reads start_ms / end_ms as numbers: 1e300 is quoted as pandas prints it
    assert str(e2.value) == str(e.value).replace("'1e300'", "'1e+300'")


def test_events_at_one_start_of_other_diners_or_tiers_are_kept(tmp_path):
    p = tmp_path / "events.csv"
    rows = EV_GOOD + [
        "01,01_2,food_lifted,1000,1400,fork",
        "01,01_1,mouth_open,1000,1400,",
        "02,02_1,food_lifted,1000,1400,",
    ]
    p.write_text(EV_HEADER + "".join(r + "\n" for r in rows))
    assert len(read_events_table(p)) == len(load_events(tmp_path)) == 5


def test_good_events_read_as_integers(tmp_path):
    p = tmp_path / "events.csv"
    p.write_text(EV_HEADER + "".join(r + "\n" for r in EV_GOOD + ["01,01_2,food_lifted,7000.0,7400,"]))
    ev = read_events_table(p)
    assert ev["start_ms"].tolist() == [1000, 2500, 7000] and str(ev["start_ms"].dtype) == "int64"
    assert ev["value"].tolist() == ["fork", "fork", ""]
    pd.testing.assert_frame_equal(ev, load_events(tmp_path))


# ------------------------------------------------------------------------------- every reader of events


def _dup_row(lines):
    return lines[1]


def _same_start(lines):
    sess, diner, tier, start, end, _ = lines[1].split(",")
    return f"{sess},{diner},{tier},{start},{int(end) + 250},spoon"


def _misfiled(lines):
    return "01,02_1,food_to_mouth,5000,5300,"


EVENT_DAMAGE = [
    # case, the row appended to a good events.csv of N rows (it is row N + 1), what the message says
    ("exact duplicate row", _dup_row, "repeats row 1: food_lifted of diner '01_1' at"),
    ("two events of one tier and diner at one start", _same_start, "starts at the same time as row 1 (end_ms"),
    ("diner filed under another session", _misfiled, "diner '02_1' is not in session '01'"),
]
READERS = {
    "labels": lambda root, tmp: read_events_table(root / "events.csv"),
    "windows": lambda root, tmp: W.build_windows(root, tmp / "cache", fps=5.0),
    "replay and every sessions-directory reader": lambda root, tmp: load_events(root),
}


@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("case,row,says", EVENT_DAMAGE, ids=[c for c, _, _ in EVENT_DAMAGE])
def test_duplicate_or_misfiled_events_are_refused_by_every_reader(tmp_path, reader, case, row, says):
    """(The import path: tests/test_formats.py, test_eaf_damage and test_import_real_damage; replay
    end to end: tests/test_replay.py.)"""
    from tests.conftest import make_sessions

    root, _, _ = make_sessions(tmp_path / "s", n_sessions=2, minutes=0.5)
    p = root / "events.csv"
    lines = p.read_text().splitlines()
    n = len(lines) - 1
    p.write_text("\n".join(lines + [row(lines)]) + "\n")
    with pytest.raises(DataError) as e:
        READERS[reader](root, tmp_path)
    msg = str(e.value)
    assert msg.startswith(f"{p}: row {n + 1} (line {n + 2} of a CSV)") and says in msg, msg
