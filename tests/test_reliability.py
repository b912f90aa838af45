"""Reliability findings of issue 36: the fold chunk when XLA's memory analysis fails, `plan`'s
arguments and projection, sparse and NUL-filled inputs, bites closer than the minimum gap, excluded
sessions the cache does not have, and the errors that must say what is wrong."""

from __future__ import annotations

import types
import warnings

import numpy as np
import pytest

from sonnet_jax.config import ExecConfig


# ---------------------------------------------------------------------------------------------------
# auto_fold_chunk: a failed memory analysis gives the smallest chunk and a warning
# ---------------------------------------------------------------------------------------------------
def _fake_engine(memory):
    """What auto_fold_chunk reads of an engine: the host windows, the batch size, the analysis."""
    return types.SimpleNamespace(
        x_host=np.zeros((4, 3, 2, 2), np.float32),
        tcfg=types.SimpleNamespace(batch_size=8),
        epoch_memory_bytes=memory,
    )


def test_failed_memory_analysis_gives_one_slot_and_a_warning():
    from sonnet_jax.train.memory import auto_fold_chunk

    exe = ExecConfig(memory_gib=1.0)
    asked = []

    def fits(k, steps):
        asked.append(k)
        return 1

    assert auto_fold_chunk(_fake_engine(fits), 12, 100, exe) == 12 and asked == [12]

    def fails(k, steps):
        raise RuntimeError("memory_analysis is not supported on this backend")

    with pytest.warns(RuntimeWarning, match=r"memory analysis of a 12-slot epoch failed.*not supported.*one task"):
        assert auto_fold_chunk(_fake_engine(fails), 12, 100, exe) == 1
    # a chunk set by hand never asks the analysis, and warns of nothing
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert auto_fold_chunk(_fake_engine(fails), 12, 100, ExecConfig(fold_chunk=3)) == 3


# ---------------------------------------------------------------------------------------------------
# plan: --steps, --nodes, --points must be positive
# ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv",
    [
        ["plan", "--steps", "0"],
        ["plan", "--steps", "-1"],
        ["plan", "--nodes", "0"],
        ["plan", "--points", "-2"],
        ["loso", "--dry-run", "--nodes", "-1"],
        ["sweep", "sweeps/quick.toml", "--dry-run", "--steps", "0"],
    ],
)
def test_plan_counts_must_be_positive(argv, tmp_path, capsys):
    """Refused by the parser with the option and the value, before any data is read (the cache
    named here does not exist)."""
    from sonnet_jax.cli import main

    opt, val = argv[-2], argv[-1]
    if argv[0] != "sweep":
        argv += ["--model", "triplet-tcn", "--cache", str(tmp_path / "nothing")]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {opt}: must be an integer >= 1, got {val!r}" in err


def test_plan_run_refuses_non_positive_steps():
    from sonnet_jax.plan import plan_run

    for kw in ({"steps": 0}, {"nodes": -1}, {"points": 0}):
        with pytest.raises(ValueError, match=f"{next(iter(kw))} must be an integer >= 1"):
            plan_run("no-such-cache", None, None, **kw)


# ---------------------------------------------------------------------------------------------------
# a sparse, NUL-filled events.csv; quoted values in error messages are cut
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    from tests.conftest import make_sessions

    root = tmp_path_factory.mktemp("rel") / "sessions"
    make_sessions(root, n_sessions=2, minutes=0.3, no_speaking=())
    return root


def _copy_sessions(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.mark.slow
@pytest.mark.parametrize("header", [False, True], ids=["all-nul", "header-then-nul"])
def test_sparse_nul_events_are_refused_at_once_with_a_short_message(sessions, tmp_path, capsys, header):
    """A 1 GB sparse events.csv (zeros; a header first, or not): `windows` and `labels` refuse it at
    its first NUL byte, naming the file and the byte, in a short message and in about no time (the
    file is never parsed: before, 13.7 GB of memory and a 2.1 GB message)."""
    import os
    import time

    from sonnet_jax.cli import main

    root = _copy_sessions(sessions, tmp_path / "s")
    ev = root / "events.csv"
    head = ev.read_text().splitlines()[0] + "\n" if header else ""
    ev.write_text(head)
    os.truncate(ev, 2**30)  # sparse: no disk blocks
    t0 = time.perf_counter()
    assert main(["windows", str(root), "--out", str(tmp_path / "cache"), "--fps", "5", "--quiet"]) == 2
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path / "labels.csv")]) == 2
    assert time.perf_counter() - t0 < 20
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(f"{ev}: byte {len(head)} of {2**30} is a NUL byte" in e for e in err)
    assert max(map(len, err)) < 300
    assert not (tmp_path / "cache").exists() and not (tmp_path / "labels.csv").exists()


def test_a_huge_value_is_quoted_in_a_few_dozen_characters(sessions, tmp_path, capsys):
    """A 1 MB session id (no NUL) is refused naming the field, quoting 40 characters and the length."""
    from sonnet_jax.cli import main

    ev = tmp_path / "events.csv"
    lines = (sessions / "events.csv").read_text().splitlines()
    ev.write_text("\n".join([lines[0], "A" * 2**20 + lines[1][lines[1].index(",") :]]) + "\n")
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path / "labels.csv")]) == 2
    err = capsys.readouterr().err
    assert "session ids must be 2-digit strings" in err and f"'{'A' * 40}'... ({2**20} characters)" in err
    assert len(err) < 300


def test_short_message_cuts_every_long_quoted_value():
    from sonnet_jax.cli import short_message

    msg = f"f.csv: line 2: got {'x' * 500!r} and {'y' * 70!r}; the diner's id 'ok'"
    out = short_message(msg)
    cut = f"got '{'x' * 60}...' (500 characters) and '{'y' * 60}...' (70 characters)"
    assert out == f"f.csv: line 2: {cut}; the diner's id 'ok'"
    assert short_message("a" * 10_000).endswith("... (10000 characters)") and len(short_message("a" * 10_000)) < 4100


# ---------------------------------------------------------------------------------------------------
# two lifts or bites of one diner closer than the minimum gap
# ---------------------------------------------------------------------------------------------------
def _events(rows):
    import pandas as pd

    from sonnet_jax.data.events import EVENT_COLUMNS

    return pd.DataFrame(rows, columns=list(EVENT_COLUMNS)).astype({"start_ms": "int64", "end_ms": "int64"})


@pytest.mark.parametrize("tier", ["food_to_mouth", "food_lifted"])
def test_a_second_bite_100_ms_after_the_first_is_refused_naming_both_rows(sessions, tmp_path, capsys, tier):
    from sonnet_jax.cli import main
    from sonnet_jax.data.errors import DataError
    from sonnet_jax.data.events import MIN_EVENT_GAP_MS, check_events

    ok = [
        ("01", "01_1", tier, 10_000, 10_400, "fork"),
        ("01", "01_2", tier, 10_100, 10_500, "fork"),  # another diner: fine
        ("01", "01_1", "mouth_open", 10_100, 10_300, ""),  # another tier: fine
        ("01", "01_1", tier, 10_000 + MIN_EVENT_GAP_MS, 11_000, "fork"),  # exactly the gap: fine
    ]
    assert len(check_events(_events(ok))) == 4
    bad = ok + [("01", "01_1", tier, 10_100, 10_600, "spoon")]
    with pytest.raises(
        DataError, match=rf"row 5 .* starts 100 ms from row 1: {tier} of diner '01_1' at 10000 and 10100 ms"
    ):
        check_events(_events(bad), "ev.csv")
    # through the command that reads the file: named the same way
    ev = tmp_path / "events.csv"
    _events(bad).to_csv(ev, index=False)
    assert main(["labels", "--events", str(ev), "--out", str(tmp_path / "l.csv")]) == 2
    assert "starts 100 ms from row 1" in capsys.readouterr().err and not (tmp_path / "l.csv").exists()


# ---------------------------------------------------------------------------------------------------
# data.exclude_sessions naming a session the cache does not have
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cache(sessions, tmp_path_factory):
    from sonnet_jax.data.windows import build_windows

    return build_windows(sessions, tmp_path_factory.mktemp("relcache") / "cache", fps=5.0)


def test_excluding_a_session_the_cache_lacks_is_refused_naming_its_sessions(cache, tmp_path, capsys):
    from sonnet_jax.cli import main
    from sonnet_jax.data.cache import load_windows
    from sonnet_jax.data.errors import DataError

    w, _ = load_windows(cache, exclude_sessions=("02",))
    assert set(w.session) == {"01"}  # a session it has: left out
    with pytest.raises(DataError, match=r"exclude_sessions names session\(s\) \['99'\] .* it has \['01', '02'\]"):
        load_windows(cache, exclude_sessions=("01", "99"))
    out = tmp_path / "run"
    argv = ["loso", "--cache", str(cache), "--model", "svm", "--preset", "tiny", "--set", "data.fps=5"]
    assert main([*argv, "--set", "data.exclude_sessions=99", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "['99'] the cache does not have; it has ['01', '02']" in err and not (out / "summary.json").exists()


# ---------------------------------------------------------------------------------------------------
# errors that say what is wrong: a session of zero frames, always-feed on a header-only label table
# ---------------------------------------------------------------------------------------------------
def test_a_session_with_zero_frames_is_refused_naming_the_file(sessions, tmp_path, capsys):
    from sonnet_jax.cli import main

    root = _copy_sessions(sessions, tmp_path / "s")
    npz = root / "sessions" / "01.npz"
    arrays = dict(np.load(npz))
    arrays["features"] = np.zeros((3, 0, 173), np.float32)
    np.savez(npz, **arrays)
    assert main(["windows", str(root), "--out", str(tmp_path / "cache"), "--fps", "5", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{npz}: array 'features': session 01: features hold no frames (shape (3, 0, 173))" in err


def test_always_feed_on_a_header_only_label_table_says_so(sessions, tmp_path, capsys):
    from sonnet_jax.cli import main
    from sonnet_jax.data.errors import DataError
    from sonnet_jax.data.labels import read_label_table
    from sonnet_jax.models.baselines import always_feed_loso

    table = tmp_path / "labels.csv"
    table.write_text((sessions / "labels.csv").read_text().splitlines()[0] + "\n")
    assert main(["loso", "--model", "always-feed", "--events", str(table)]) == 2
    assert f"{table}: the label table holds no rows (a header only?)" in capsys.readouterr().err
    with pytest.raises(DataError, match="holds no rows"):
        always_feed_loso(read_label_table(table))
    # a session to exclude that the table does not have: refused, naming the table's sessions
    assert (
        main(
            [
                "loso",
                "--model",
                "always-feed",
                "--events",
                str(sessions / "labels.csv"),
                "--set",
                "data.exclude_sessions=07",
            ]
        )
        == 2
    )
    assert "['07'] the label table does not have; it has ['01', '02']" in capsys.readouterr().err
    full = read_label_table(sessions / "labels.csv")
    assert always_feed_loso(full, exclude_sessions=("07",))["folds"] == 2  # the library ignores absent ids
