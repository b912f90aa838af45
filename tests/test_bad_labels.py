"""Bad label tables and events tables: each is refused with a DataError naming the file, the line and the field."""

import pandas as pd
import pytest

from sonnet_jax.data.labels import read_events_table, read_label_table
from sonnet_jax.data.session import DataError, load_events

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
]


@pytest.mark.parametrize("case,row,says", BAD_EVENTS, ids=[c for c, _, _ in BAD_EVENTS])
def test_bad_events_are_refused(tmp_path, case, row, says):
    p = tmp_path / "events.csv"
    p.write_text(EV_HEADER + "".join(r + "\n" for r in EV_GOOD + [row]))
    with pytest.raises(DataError) as e:
        read_events_table(p)
    for s in says + [str(p)]:
        assert s in str(e.value), (s, str(e.value))
    if case.endswith("_ms") or "_ms" in case:
        # a sessions directory's events.csv goes through the same check (session.check_events)
        with pytest.raises(DataError, match="whole, non-negative number of milliseconds"):
            load_events(tmp_path)


def test_good_events_read_as_integers(tmp_path):
    p = tmp_path / "events.csv"
    p.write_text(EV_HEADER + "".join(r + "\n" for r in EV_GOOD + ["01,01_2,food_lifted,7000.0,7400,"]))
    ev = read_events_table(p)
    assert ev["start_ms"].tolist() == [1000, 2500, 7000] and str(ev["start_ms"].dtype) == "int64"
    assert ev["value"].tolist() == ["fork", "fork", ""]
    pd.testing.assert_frame_equal(ev, load_events(tmp_path))
