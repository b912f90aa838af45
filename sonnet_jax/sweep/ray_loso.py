"""One LOSO run across the nodes of a Ray cluster: `sonnet-jax loso ... --backend ray [--address A]`.

The folds not yet done are split into chunks of the run's fold chunk (``exec.fold_chunk``, or what
fits this machine's memory when 0); each chunk is one Ray task running the same fold-batched job the
local run does (sonnet_jax/train/runners.py: train_fold_chunk), on one node. The driver saves each
task's fold results into the run directory as they arrive (checkpoints/fold-SS: a killed driver
resumes from them, re-running only unfinished chunks), then evaluates and writes every result file
exactly as a local run does (same config.json and run key, same report). A task whose node dies is
re-run elsewhere (Ray's ``max_retries``). Workers read the window cache at the driver's path (a
shared filesystem, or the same path on every node); nothing else is shared.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from sonnet_jax.config import ExecConfig, RunConfig


def _chunk_task(cache: str, run: RunConfig, exe: ExecConfig, fold_ids: list[int], hook=None, points=None, folded=False):
    """Ray task body; ``hook(fold_ids)`` runs first (tests: to hold or crash a task)."""
    if hook is not None:
        hook(fold_ids)
    from sonnet_jax.train.runners import train_fold_chunk

    return train_fold_chunk(cache, run, exe, fold_ids, points=points, folded=folded)


def ray_init(address: str | None, num_cpus: int | None, quiet: bool) -> bool:
    """Connect to (``address``) or start a Ray instance unless one is up; True when this call started it."""
    import ray

    if ray.is_initialized():
        return False
    env = {}
    if not address:  # a local instance: workers import sonnet_jax from this checkout
        pkg_root = str(Path(__file__).resolve().parent.parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, os.environ.get("PYTHONPATH", "")) if x)
    kw = {"runtime_env": {"env_vars": env}, "logging_level": "ERROR", "log_to_driver": not quiet}
    if address:
        ray.init(address=address, **kw)
    else:
        # address="local": a new instance of this process's own, never one another process started
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, **kw)
    return True


def ray_fold_runner(cache, run: RunConfig, exe: ExecConfig, *, cpus_per_task=1.0, max_retries=3, hook=None, quiet=True):
    """A ``remote`` for run_loso: the folds in chunks of ``n_slots``, one Ray task each."""
    import ray

    task = ray.remote(num_cpus=cpus_per_task, max_retries=max_retries)(_chunk_task)

    def remote(plans, n_slots, save, points=None, folded=False, run_=None):
        r = run if run_ is None else run_
        ids = [p.fold_id for p in plans]
        chunks = [ids[i : i + n_slots] for i in range(0, len(ids), max(1, n_slots))]
        pending = {task.remote(str(cache), r, exe, c, hook, points, folded): c for c in chunks}
        if not quiet:
            print(f"[ray] {len(ids)} folds in {len(chunks)} tasks of up to {n_slots}", file=sys.stderr)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            chunk = pending.pop(done[0])
            for res in ray.get(done[0]):  # a task that failed after its retries raises here: the run stops
                save(res)
            if not quiet:
                print(f"[ray] folds {chunk} done; {len(pending)} tasks left", file=sys.stderr)

    return remote


def run_loso_ray(
    cache,
    run: RunConfig,
    out,
    exe: ExecConfig = ExecConfig(),
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_task: float = 1.0,
    max_retries: int = 3,
    quiet: bool = False,
    overwrite: bool = False,
    hook=None,
) -> dict:
    """`run_loso` with the training spread over Ray tasks of fold chunks; returns summary.json's content."""
    import ray

    from sonnet_jax.train.runners import run_loso

    started = ray_init(address, num_cpus, quiet)
    try:
        remote = ray_fold_runner(
            Path(cache).absolute(),
            run,
            exe,
            cpus_per_task=cpus_per_task,
            max_retries=max_retries,
            hook=hook,
            quiet=quiet,
        )
        return run_loso(cache, run, out, exe, quiet=quiet, overwrite=overwrite, remote=remote)
    finally:
        if started:
            ray.shutdown()
