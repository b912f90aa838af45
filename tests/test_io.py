"""Locks and the output-directory policy (sonnet_jax.io)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sonnet_jax.io import outdir
from sonnet_jax.io.locks import FileLock, pid_alive
from sonnet_jax.io.outdir import (
    LockedOutput,
    OutputError,
    check_output,
    check_run_mode,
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


def _product(path: Path, kind: str, **extra):
    path.mkdir(parents=True)
    marker = outdir.KINDS[kind][0]
    fmt = {
        "sessions": "sonnet-jax-sessions/1",
        "windows": "sonnet-jax-windows/1",
        "run": "sonnet-jax-run/1",
        "bundle": "sonnet-jax-bundle/1",
        "sweep": "sonnet-jax-sweep/1",
    }[kind]
    (path / marker).write_text(json.dumps({"format": fmt, **extra}))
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


def _dead_pid() -> int:
    p = _py("import os; print(os.getpid())")
    return int(p.communicate()[0])


def test_stale_temps_match_the_exact_name_only(tmp_path):
    """Writing `c` never sweeps the temporaries of `cache` (nor of `c-1`, `c.old`), dead owner or not."""
    pid = _dead_pid()
    foreign = [tmp_path / f".tmp-{n}-{pid}{r}" for n in ("cache", "c-1", "c.old", "cc") for r in ("", ".old", ".del")]
    for f in foreign:
        f.mkdir()
    mine = [tmp_path / f".tmp-c-{pid}", tmp_path / f".tmp-c-{pid}.del"]
    for f in mine:
        f.mkdir()
    assert sorted(clean_stale_temps(tmp_path / "c")) == sorted(mine)
    assert all(f.is_dir() for f in foreign) and not any(f.exists() for f in mine)
    # the name may itself end in -DIGITS or .old: the pid is always the last number
    odd = [tmp_path / f".tmp-c-1-{pid}", tmp_path / f".tmp-c-1-{pid}.del"]
    assert sorted(clean_stale_temps(tmp_path / "c-1")) == odd and not any(f.exists() for f in odd)
    # an old copy is never simply deleted: with nothing at c-1 it is moved back there
    assert (tmp_path / "c-1").is_dir() and not (tmp_path / f".tmp-c-1-{pid}.old").exists()


def test_a_folder_of_foreign_temporaries_is_not_empty(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    (d / ".tmp-x-1").mkdir()
    (d / ".tmp-x-1" / "keep").write_text("someone's")
    (d / ".tmp-y-2").write_text("a file")
    for kind in ("windows", "bundle", "sessions"):
        with pytest.raises(OutputError, match="non-empty folder"):
            check_output(d, kind)
    tmp = temp_sibling(d)
    with pytest.raises(OutputError, match="changed while"):
        replace_dir(tmp, d, "windows")
    assert (d / ".tmp-x-1" / "keep").read_text() == "someone's" and (d / ".tmp-y-2").read_text() == "a file"
    empty = tmp_path / "e"
    empty.mkdir()
    assert check_output(empty, "windows") == "new"


class _Killed(BaseException):
    """A simulated kill at a replace step (BaseException: nothing may catch it on the way)."""


def _snap(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("point", ["aside", "swap", "retire", "delete"])
def test_replace_killed_at_each_step_is_recovered_by_the_next_start(tmp_path, monkeypatch, point):
    """Each step of replace_dir killed in turn (the owner then counts as dead): a start writing
    another name (`b`, a prefix of `bundle`) touches nothing; the next start writing `bundle` leaves
    exactly the old or the new product there, whole, and no temporary behind."""
    final = _product(tmp_path / "bundle", "bundle", v="old")
    (final / "weights").write_bytes(b"old weights")
    old = _snap(final)
    tmp = temp_sibling(final)
    (tmp / "manifest.json").write_text(json.dumps({"format": "sonnet-jax-bundle/1", "v": "new"}))
    (tmp / "weights").write_bytes(b"new weights")
    new = _snap(tmp)

    def hook(p):
        if p == point:
            if p == "delete":  # killed half-way through deleting the retired copy
                (next(tmp_path.glob(".tmp-bundle-*.del")) / "manifest.json").unlink()
            raise _Killed(p)

    monkeypatch.setattr(outdir, "FAULT_HOOK", hook)
    with pytest.raises(_Killed):
        replace_dir(tmp, final, "bundle")
    monkeypatch.setattr(outdir, "FAULT_HOOK", None)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert any(n.startswith(".tmp-bundle-") for n in left)  # something to recover at every step
    me = os.getpid()
    monkeypatch.setattr(outdir, "pid_alive", lambda pid: pid != me and pid_alive(pid))  # the killed owner

    assert clean_stale_temps(tmp_path / "b") == [] and sorted(p.name for p in tmp_path.iterdir()) == left
    with LockedOutput(tmp_path / "bundle", "bundle"):  # the next command writing there
        pass
    assert _snap(final) in (old, new)
    assert _snap(final) == (old if point in ("aside", "swap") else new)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_old_copy_is_kept_when_the_name_holds_something_else(tmp_path):
    """An old copy whose name now holds a user's folder: neither is deleted, the start is refused."""
    pid = _dead_pid()
    old = _product(tmp_path / f".tmp-cache-{pid}.old", "windows")
    user = tmp_path / "cache"
    user.mkdir()
    (user / "notes").write_text("mine")
    with pytest.raises(OutputError, match="interrupted.*neither is deleted"):
        with LockedOutput(user, "windows"):
            pass
    assert kind_of(old) == "windows" and (user / "notes").read_text() == "mine"
    (user / "notes").unlink()
    user.rmdir()
    with LockedOutput(user, "windows"):  # the name free again: the old copy is moved back
        pass
    assert kind_of(user) == "windows" and not old.exists()


@pytest.mark.parametrize("outer", ["sessions", "windows", "run", "bundle"])
def test_no_output_inside_another_product(tmp_path, outer):
    prod = _product(tmp_path / "p", outer)
    for kind in outdir.KINDS:
        for out in (prod / "x", prod / "deep" / "er"):
            with pytest.raises(OutputError, match=f"lies inside the sonnet-jax {outer}"):
                check_output(out, kind)
    link = tmp_path / "link"
    link.symlink_to(prod)
    with pytest.raises(OutputError, match="lies inside"):  # through a symbolic link too
        check_output(link / "x", "run")
    sweep = _product(tmp_path / "sw", "sweep")
    assert check_output(sweep / "points" / "a", "run") == "new"  # a sweep holds its points' runs
    assert check_output(sweep / "data" / "c", "windows") == "new"


@pytest.mark.parametrize("inner", ["sessions", "windows", "run", "bundle"])
def test_a_product_holding_another_is_not_replaced(tmp_path, inner):
    outer = "windows" if inner != "windows" else "bundle"
    prod = _product(tmp_path / "p", outer)
    _product(prod / "sub" / "nested", inner)
    with pytest.raises(OutputError, match=f"holds the sonnet-jax {inner}"):
        check_output(prod, outer)
    tmp = temp_sibling(prod)
    with pytest.raises(OutputError, match=f"holds the sonnet-jax {inner}"):
        replace_dir(tmp, prod, outer)
    assert kind_of(prod / "sub" / "nested") == inner and kind_of(prod) == outer
    sweep = _product(tmp_path / "sw", "sweep")
    _product(sweep / "points" / "a", "run")
    assert check_output(sweep, "sweep") == "same"


def test_check_run_mode(tmp_path):
    loso = _product(tmp_path / "l", "run", mode="loso")
    dep = _product(tmp_path / "d", "run", mode="deploy")
    check_run_mode(loso, "loso")
    check_run_mode(dep, "deploy")
    check_run_mode(tmp_path / "new", "deploy")
    with pytest.raises(OutputError, match="holds a LOSO run.*not a train-deploy run"):
        check_run_mode(loso, "deploy")
    with pytest.raises(OutputError, match="holds a train-deploy run.*not a LOSO run"):
        check_run_mode(dep, "loso")
