"""What a run's memory needs, planned before it trains: the budget, a SoNNET fold's step under each
``exec.remat`` mode, the fold chunk that fits (XLA's own memory analysis of the compiled epoch), and
how the tasks of a chunk fit the nodes of a Ray cluster (``plan --node-cpus``, sweep/ray_loso.py)."""

from __future__ import annotations

import os
import warnings

from sonnet_jax.arch import sonnet_filters
from sonnet_jax.config import ConfigError, ExecConfig, RunConfig
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.folds import steps_per_epoch

TASK_OVERHEAD_BYTES = 1 << 30  # a task's process beyond XLA's plan and the windows: Python, JAX, the runtime
# full-resolution (T x F x round(32w)) float32 maps XLA plans per SoNNET block and window, per exec.remat
# mode: fitted to XLA's plan of one paper Triplet-SoNNET fold step (B = 128, w = 2, 90 x 173; compile
# only): off 14.35 GiB, conv 7.13 GiB, full 6.18 GiB (docs/sweeps.md)
ACTIVATIONS_PER_BLOCK = {"off": 3.36, "conv": 1.67, "full": 1.45}


def memory_budget_bytes(exe: ExecConfig, x_bytes: int = 0) -> float:
    """The bytes a run may plan for: exec.memory_gib, else 60 % of this machine's RAM less the windows."""
    if exe.memory_gib > 0:
        return exe.memory_gib * 2**30
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        total = 16 * 2**30
    return 0.6 * total - x_bytes


def sonnet_fold_bytes(run: RunConfig, spec: FeatureSpec, remat: str = "off") -> int:
    """A SoNNET fold's training step as XLA plans it under ``remat`` (0 for other models): blocks x
    ACTIVATIONS_PER_BLOCK[remat] x batch x T x F x round(32w) float32 values."""
    name = run.model.name
    if "sonnet" not in name:
        return 0
    blocks = 9 if name.startswith("triplet") else 6
    c = sonnet_filters(run.model.w)[0]
    return int(blocks * ACTIVATIONS_PER_BLOCK[remat] * run.train.batch_size * spec.frames * spec.width * c * 4)


def resolve_remat(run: RunConfig, exe: ExecConfig, spec: FeatureSpec, x_bytes: int = 0) -> str:
    """exec.remat for this run's model: "off" for models without conv blocks (the TCNs, the baselines);
    "auto" = "full" where one SoNNET fold's step without remat would not fit the memory budget, else
    "off". (Full over conv: it keeps the least, and its step cost the same as conv's where measured,
    docs/sweeps.md.)"""
    if "sonnet" not in run.model.name:
        return "off"
    if exe.remat != "auto":
        return exe.remat
    return "off" if sonnet_fold_bytes(run, spec) <= memory_budget_bytes(exe, x_bytes) else "full"


def auto_fold_chunk(engine, n_tasks: int, max_train: int, exe: ExecConfig) -> int:
    """Slots per chunk: exec.fold_chunk if set, else the most tasks whose compiled epoch fits the
    memory budget (XLA's own memory analysis; halving from all tasks, compiles are reused). When the
    analysis fails, one slot (the smallest footprint) with a warning naming the reason."""
    if exe.strategy == "sequential" or n_tasks == 1:
        return 1
    if exe.fold_chunk > 0:
        return min(exe.fold_chunk, n_tasks)
    budget = memory_budget_bytes(exe, engine.x_host.nbytes)
    steps = steps_per_epoch(max_train, engine.tcfg.batch_size)
    k = n_tasks
    while k > 1:
        try:
            need = engine.epoch_memory_bytes(k, steps)
        except Exception as e:  # memory analysis is best effort on some backends: the smallest chunk
            warnings.warn(
                f"exec.fold_chunk=0: XLA's memory analysis of a {k}-slot epoch failed "
                f"({type(e).__name__}: {str(e)[:200]}); training one task at a time. Set "
                "exec.fold_chunk to choose the chunk",
                RuntimeWarning,
                stacklevel=2,
            )
            return 1
        if need <= budget:
            return k
        k = max(1, min(k // 2, int(k * budget / max(need, 1))))
    return 1


def size_tasks(need_bytes: int, nodes: list[dict], cpus_per_task: int = 0) -> dict:
    """How the tasks of one fold chunk fit the nodes (pure arithmetic; ``plan --nodes`` prints it).

    ``need_bytes``: one task's memory (its chunk's estimate); ``nodes``: [{"cpus", "memory"}];
    ``cpus_per_task``: the setting (0 = derived). Derived: every node runs as many tasks as its memory
    holds (at most one a CPU) and shares its CPUs among them; a task asks for the least such share over
    the nodes, so it fits on each. Returns {"cpus_per_task", "memory" (bytes a task requests: the need,
    capped at the largest node's), "tasks_per_node" [per node], "capped" (the need exceeded every node)}.
    """
    if not nodes:
        raise ConfigError("the Ray cluster has no alive node with CPUs")
    need = max(int(need_bytes), 1)
    biggest = max(n["memory"] for n in nodes)
    capped = biggest > 0 and need > biggest
    memory = min(need, biggest) if biggest > 0 else need
    if cpus_per_task > 0:
        most = max(n["cpus"] for n in nodes)
        if cpus_per_task > most:
            raise ConfigError(
                f"exec.cpus_per_task={cpus_per_task}: no node of the cluster has that many CPUs (the most is "
                f"{most}); a task asking for them would never start"
            )
        cpus = cpus_per_task
    else:
        share = []
        for n in nodes:
            fit = max(1, min(n["cpus"], n["memory"] // memory if n["memory"] > 0 else n["cpus"]))
            share.append(max(1, n["cpus"] // fit))
        cpus = min(share)
    per_node = [min(n["cpus"] // cpus, n["memory"] // memory if n["memory"] > 0 else n["cpus"]) for n in nodes]
    return {"cpus_per_task": int(cpus), "memory": int(memory), "tasks_per_node": per_node, "capped": capped}


def task_memory_bytes(engine, n_slots: int, max_train: int) -> int:
    """One task's memory: XLA's plan for its compiled epoch (``engine.epoch_memory_bytes``), its copy of
    the windows and TASK_OVERHEAD_BYTES."""
    steps = steps_per_epoch(max_train, engine.tcfg.batch_size)
    return int(engine.epoch_memory_bytes(n_slots, steps)) + int(engine.x_host.nbytes) + TASK_OVERHEAD_BYTES
