"""The native library's build time, per number of translation units compiled at once (sonnet_jax/ops/native.py
:func:`~sonnet_jax.ops.native.build`, ``SONNET_JAX_BUILD_JOBS``): each build from scratch into its own empty cache
directory, the settings alternated round by round (this box's load moves between rounds; compare the rounds).

    python -m benchmarks build --jobs 1,2 --rounds 2

A build compiles each unit to an object apart (the oneDNN unit, the Winograd kernels, the fused batch norm, the
opaque identity), as many at once as the setting says, then links them.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

_CHILD = "from sonnet_jax.ops import native; native.build(force=True)"


def build_seconds(jobs: int) -> float:
    """Seconds of one build from scratch with ``jobs`` units compiled at once, in a child process (a fresh cache)."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, SONNET_JAX_CACHE=cache, SONNET_JAX_BUILD_JOBS=str(jobs))
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True, text=True)
        s = time.perf_counter() - t
    if proc.returncode != 0:
        raise RuntimeError(f"the build with {jobs} jobs failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}")
    return s


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", default="1,2", help="units compiled at once, per setting (comma-separated)")
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    from sonnet_jax.hostenv import cpu_line

    jobs = [int(j) for j in a.jobs.split(",")]
    print(f"[build] {cpu_line()}; the native library from scratch, {a.rounds} rounds")
    rows = []
    for r in range(a.rounds):
        order = jobs if r % 2 == 0 else jobs[::-1]
        times = {j: build_seconds(j) for j in order}
        base = times[jobs[0]]
        for j in jobs:
            rows.append({"round": r, "jobs": j, "s": times[j], "vs_first": times[j] / base})
            print(f"[build] round {r}: {j} at once: {times[j]:.1f} s ({times[j] / base:.2f}x {jobs[0]} at once)")
    return rows
