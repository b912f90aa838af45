"""SONNET_JAX_MALLOC_KEEP (sonnet_jax/allocenv.py): the environment the sonnet-jax command re-executes
with, and what it changes in a process: a large block freed and allocated again from a worker thread (as
XLA CPU does a step's temporaries) no longer faults its pages in afresh."""

from __future__ import annotations

import subprocess
import sys

import pytest

from sonnet_jax import allocenv, hostenv

# A worker thread mallocs 256 MiB, touches every page and frees it, four times; prints the minor page
# faults of the last three rounds.
CHILD = r"""
import ctypes, resource, threading
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 256 << 20
faults = []
def once():
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
for i in range(4):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    t = threading.Thread(target=once); t.start(); t.join()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(sum(faults[1:]))
"""


def _faults(tunables: str) -> int:
    env = {"GLIBC_TUNABLES": tunables, "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, check=True)
    return int(out.stdout.split()[-1])


def test_keep_joins_the_hugepage_reexec_only_when_asked():
    base = {"PATH": "/usr/bin"}
    plain = hostenv.hugepage_env(base, thp="madvise", glibc_ok=True)
    assert plain["GLIBC_TUNABLES"] == hostenv.HUGETLB
    kept = hostenv.hugepage_env({**base, allocenv.KEEP_ENV: "1"}, thp="madvise", glibc_ok=True)
    assert kept["GLIBC_TUNABLES"].split(":") == [hostenv.HUGETLB, *allocenv.KEEP_TUNABLES]
    mine = hostenv.hugepage_env(
        {**base, allocenv.KEEP_ENV: "1", "GLIBC_TUNABLES": "glibc.malloc.arena_max=4"}, thp="madvise", glibc_ok=True
    )
    assert "glibc.malloc.arena_max=4" in mine["GLIBC_TUNABLES"] and "arena_max=1" not in mine["GLIBC_TUNABLES"]


@pytest.mark.skipif(sys.platform != "linux", reason="glibc tunables: Linux only")
def test_keep_stops_a_threads_large_block_from_faulting_in_again():
    base = _faults("")
    kept = _faults(allocenv.with_keep("", {allocenv.KEEP_ENV: "1"}))
    assert base > 3 * (256 << 20) // 4096 // 2  # each round faults its 65536 pages in again
    assert kept < base // 20
