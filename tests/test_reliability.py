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
    from sonnet_jax.train.runners import auto_fold_chunk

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
