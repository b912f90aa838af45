"""Fresh pages per training step, per allocator setting: the Triplet-SoNNET step (forward, backward, Adam)
timed with its minor page faults (getrusage), each setting in its own process (glibc reads its tunables
at process start).

    python -m benchmarks alloc --w 1 --batch 64 --steps 4 --impl winograd_native

XLA CPU allocates a step's buffers at every execution; glibc serves blocks above its mmap threshold
(at most 32 MiB) with fresh mmaps and unmaps them when freed, so each step faults its whole working set
in again. The settings (``GLIBC_TUNABLES``): ``default`` (none, huge pages off), ``hugetlb`` (what the
``sonnet-jax`` command sets: transparent huge pages behind malloc, sonnet_jax/hostenv.py),
``nommap`` (``glibc.malloc.mmap_max=0`` and a trim threshold above the working set: not enough alone,
a thread's arena still mmaps a block larger than its heap), ``keep`` (those and
``glibc.malloc.arena_max=1``: every block comes from the main heap and freed memory stays there for the
next step; sonnet_jax/allocenv.py) and ``hugetlb+keep`` (what ``SONNET_JAX_MALLOC_KEEP=1`` gives the
``sonnet-jax`` command). Peak RSS is the child's maximum resident set.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from sonnet_jax.allocenv import KEEP_TUNABLES
from sonnet_jax.hostenv import HUGETLB

KEEP = ":".join(KEEP_TUNABLES)
SETTINGS = {
    "default": "",
    "hugetlb": HUGETLB,
    "nommap": "glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=68719476736",  # without arena_max=1
    "keep": KEEP,
    "hugetlb+keep": f"{HUGETLB}:{KEEP}",  # what SONNET_JAX_MALLOC_KEEP=1 gives the sonnet-jax command
}


def child(w: float, batch: int, steps: int, impl: str) -> dict:
    """In this process: compile the step, run one untimed, then ``steps`` timed ones -> {s, faults, maxrss}."""
    import resource
    import time

    from benchmarks.bench_winograd import prepare_step
    from sonnet_jax.models.registry import model_config
    from sonnet_jax.ops import native
    from sonnet_jax.spec import FeatureSpec

    native.ensure_built()
    run, _, _ = prepare_step(model_config("triplet-sonnet", "paper", w=w), FeatureSpec(), batch, impl)
    run()
    times, faults, sys_s, user_s = [], [], [], []
    for _ in range(steps):
        r0, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        faults.append(r1.ru_minflt - r0.ru_minflt)
        sys_s.append(r1.ru_stime - r0.ru_stime)
        user_s.append(r1.ru_utime - r0.ru_utime)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return {"times": times, "faults": faults, "sys_s": sys_s, "user_s": user_s, "maxrss_gb": rss}


def run_setting(name: str, w: float, batch: int, steps: int, impl: str) -> dict:
    """One setting's row, from a child process started with its GLIBC_TUNABLES."""
    env = dict(os.environ, SONNET_JAX_HUGEPAGES="0", GLIBC_TUNABLES=SETTINGS[name])
    args = [sys.executable, "-m", "benchmarks", "alloc", "--child", "--w", str(w), "--batch", str(batch)]
    proc = subprocess.run(
        [*args, "--steps", str(steps), "--impl", impl], env=env, capture_output=True, text=True, check=False
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"setting": name, "error": (proc.stderr.strip().splitlines() or ["no output"])[-1]}
    rec = json.loads(lines[-1])
    med = {k: sorted(rec[k])[len(rec[k]) // 2] for k in ("times", "faults", "sys_s", "user_s")}
    return {
        "setting": name,
        "s_per_step": med["times"],
        "faults_per_step": med["faults"],
        "sys_s_per_step": med["sys_s"],
        "user_s_per_step": med["user_s"],
        **rec,
    }


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--w", type=float, default=1.0)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--impl", default="winograd_native")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(child(a.w, a.batch, a.steps, a.impl)), flush=True)
        return []
    from sonnet_jax.hostenv import cpu_line

    print(f"[alloc] {cpu_line()}; Triplet-SoNNET step w={a.w:g} B={a.batch} {a.impl}, median of {a.steps} steps")
    rows = []
    for name in a.settings.split(","):
        r = run_setting(name, a.w, a.batch, a.steps, a.impl)
        rows.append(r)
        if "error" in r:
            print(f"[alloc] {name}: {r['error']}", flush=True)
        else:
            print(
                f"[alloc] {name:15s} {r['s_per_step']:.3f} s/step (CPU: user {r['user_s_per_step']:.2f} s, "
                f"system {r['sys_s_per_step']:.2f} s), {r['faults_per_step']} minor faults/step, "
                f"peak RSS {r['maxrss_gb']:.1f} GB ({SETTINGS[name] or 'no tunables'})",
                flush=True,
            )
    return rows
