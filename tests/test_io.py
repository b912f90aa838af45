"""Locks and the output-directory policy (sonnet_jax.io)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sonnet_jax.io.locks import FileLock, pid_alive
from sonnet_jax.io.outdir import (
    LockedOutput,
    OutputError,
    check_output,
    clean_stale_temps,
    kind_of,
    replace_dir,
    temp_sibling,
)

ROOT = Path(__file__).resolve().parent.parent


def _py(code: str, **kw):
    return subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        **kw,
    )


def test_lock_is_exclusive_and_released_by_death(tmp_path):
    path = tmp_path / "x.lock"
    holder = _py(
        f"import time; from sonnet_jax.io.locks import FileLock; l = FileLock({str(path)!r}); "
        "assert l.try_acquire(); print('held', flush=True); time.sleep(60)"
    )
    try:
        assert holder.stdout.readline().strip() == b"held"
        mine = FileLock(path)
        assert not mine.try_acquire() and not mine.is_stale()
        assert str(holder.pid) in mine.describe_holder()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert path.exists() and mine.is_stale()  # a dead holder's file is left, and nobody holds it
    assert mine.try_acquire() and mine.held
    mine.release()
    assert not path.exists() and not mine.held


def test_stale_lock_race_has_one_winner(tmp_path):
    """Many processes at once on a lock left by a killed holder: the lock is never held twice."""
    path = tmp_path / "p.lock"
    log = tmp_path / "log"
    dead = _py(
        f"from sonnet_jax.io.locks import FileLock; l = FileLock({str(path)!r}); assert l.try_acquire(); "
        "import os; os._exit(0)"
    )  # exits holding: the file stays
    dead.wait()
    assert path.exists()
    code = (
        f"import os, time; from sonnet_jax.io.locks import FileLock; l = FileLock({str(path)!r}, wait=True, "
        f"poll=0.01); l.acquire(); f = open({str(log)!r}, 'a'); f.write(f'in {{os.getpid()}}\\n'); f.flush(); "
        "time.sleep(0.05); f.write(f'out {os.getpid()}\\n'); f.flush(); l.release()"
    )
    procs = [_py(code) for _ in range(8)]
    for p in procs:
        p.wait(timeout=60)
        assert p.returncode == 0, p.stderr.read().decode()
    lines = log.read_text().split()
    events = list(zip(lines[0::2], lines[1::2]))
    assert len(events) == 16
    for i in range(0, 16, 2):  # strictly alternating in/out of the same process: never two holders
        assert events[i][0] == "in" and events[i + 1] == ("out", events[i][1])


def test_pid_alive():
    assert pid_alive(os.getpid()) and not pid_alive(-1) and not pid_alive(0)


def _product(path: Path, kind: str):
    path.mkdir(parents=True)
    marker = {"sessions": "meta.json", "windows": "manifest.json", "run": "config.json", "sweep": "sweep.json"}[kind]
    fmt = {
        "sessions": "sonnet-jax-sessions/1",
        "windows": "sonnet-jax-windows/1",
        "run": "sonnet-jax-run/1",
        "sweep": "sonnet-jax-sweep/1",
    }[kind]
    (path / marker).write_text(json.dumps({"format": fmt}))
    return path


def test_check_output_policy(tmp_path):
    assert check_output(tmp_path / "new", "windows") == "new"
    (tmp_path / "empty").mkdir()
    assert check_output(tmp_path / "empty", "windows") == "new"
    cache = _product(tmp_path / "cache", "windows")
    assert kind_of(cache) == "windows" and check_output(cache, "windows") == "same"
    user = tmp_path / "mine"
    user.mkdir()
    (user / "thesis.tex").write_text("precious")
    with pytest.raises(OutputError, match="not a sonnet-jax windows"):
        check_output(user, "windows")
    with pytest.raises(OutputError, match="holds a sonnet-jax windows product, not a bundle"):
        check_output(cache, "bundle")
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="not a folder"):
        check_output(tmp_path / "file", "run")
    sessions = _product(tmp_path / "sessions", "sessions")
    for bad in (sessions, tmp_path, sessions / "sub"):  # the source itself, its parent, inside it
        with pytest.raises(OutputError, match="overlap the input"):
            check_output(bad, "windows", protect=(sessions,))
    link = tmp_path / "dangling"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(OutputError, match="dangling"):
        check_output(link, "windows")
    assert (user / "thesis.tex").read_text() == "precious"


def test_replace_dir_swaps_same_kind_only(tmp_path):
    final = _product(tmp_path / "c", "windows")
    (final / "old.npy").write_text("old")
    tmp = temp_sibling(final)
    (tmp / "manifest.json").write_text(json.dumps({"format": "sonnet-jax-windows/1", "new": True}))
    replace_dir(tmp, final, "windows")
    assert json.loads((final / "manifest.json").read_text())["new"] and not (final / "old.npy").exists()
    assert not [e for e in tmp_path.iterdir() if e.name.startswith(".tmp-")]
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep").write_text("k")
    tmp2 = temp_sibling(other)
    with pytest.raises(OutputError, match="changed while"):
        replace_dir(tmp2, other, "windows")
    assert (other / "keep").read_text() == "k"


def test_stale_temps_cleaned_and_lock_refuses_second_writer(tmp_path):
    out = tmp_path / "cache"
    dead = _py("import os; print(os.getpid())")
    pid = int(dead.communicate()[0])
    stale = tmp_path / f".tmp-cache-{pid}"
    stale.mkdir()
    live = tmp_path / f".tmp-cache-{os.getpid()}"
    live.mkdir()
    assert clean_stale_temps(out) == [stale] and live.exists() and not stale.exists()
    with LockedOutput(out, "windows"):
        with pytest.raises(OutputError, match="another sonnet-jax process"):
            with LockedOutput(out, "windows"):
                pass
    with LockedOutput(out, "windows"):  # released: free again
        pass
