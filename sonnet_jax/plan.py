"""Time to result before anything trains: `sonnet-jax plan`, `loso --dry-run`, `sweep --dry-run`.

Three parts:

- :func:`projection` (pure arithmetic, tested with a given step time): fold-epochs to expect and the
  wall time on one machine and on N Ray nodes of the same kind.
- :func:`calibrate`: a few steps of the run's own compiled epoch (the real Engine, the run's fold
  chunk, batches and shapes), timed after the compile, plus one validation pass of the chunk.
- :func:`plan_run` / :func:`format_plan`: both for one RunConfig over a window cache.

The model of the time. A LOSO run is ``points x folds`` tasks (a grid point's fold); the trainer
holds ``fold_chunk`` of them at once in the slots of one compiled step, so one step advances
``fold_chunk`` tasks by one batch. A task runs until its stopping criterion has not improved for
``patience`` epochs, or ``epoch_cap`` epochs: at least ``patience + 1`` epochs (the best epoch is the
first), typically ``best_epoch + patience + 1`` (``best_epoch`` defaults to ``patience``: an
assumption, stated in the output), at most ``epoch_cap``. Locally the slots are refilled as tasks
finish, so the run costs ``fold_epochs / fold_chunk`` epoch calls. On Ray the tasks are split into
``ceil(points x folds / fold_chunk)`` chunks, one Ray task each (sonnet_jax/sweep/ray_loso.py); a
chunk takes as long as its longest task plus one compile, and ``nodes`` nodes run
``ceil(chunks / nodes)`` waves of them.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import tempfile
import time

import numpy as np

from sonnet_jax.config import BASELINE_MODELS
from sonnet_jax.train.engine import evaluate_folds
from sonnet_jax.train.folds import epoch_batches, steps_per_epoch
from sonnet_jax.train.memory import auto_fold_chunk, size_tasks, task_memory_bytes
from sonnet_jax.train.progress import human
from sonnet_jax.train.rundir import RunDir
from sonnet_jax.train.runners import fold_plans, load_run_data, make_engine
from sonnet_jax.train.scheduler import Progress, SlotRun, train_folds


def projection(
    step_time_s: float,
    steps_per_epoch: int,
    folds: int,
    epoch_cap: int,
    patience: int,
    fold_chunk: int,
    nodes: int = 1,
    *,
    points: int = 1,
    val_time_s: float = 0.0,
    compile_s: float = 0.0,
    best_epoch: int | None = None,
    save_time_s: float = 0.0,
    setup_s: float = 0.0,
    task_s: float = 0.0,
    recompiles_typical: int = 0,
    recompiles_max: int = 0,
) -> dict:
    """Fold-epochs and wall seconds of a LOSO run (or a grid of ``points`` runs) from a measured step.

    ``step_time_s``: one optimizer step of a full chunk (``fold_chunk`` slots); ``val_time_s``: one
    validation pass of a full chunk (every epoch ends with one); ``compile_s``: compiling the epoch
    (once per process: once locally, once per Ray task). ``save_time_s``: the resume checkpoints of one
    epoch call (a save over ``exec.checkpoint_every``); ``setup_s``: the first use of the host-side
    programs (a fold's init, its slot's update, validation and test metrics), once per process;
    ``task_s``: what a task costs beyond its epochs (init into a slot, the fold checkpoint, evaluation
    at its shapes); ``recompiles_typical`` / ``recompiles_max``: further compiles of the epoch (each
    ``compile_s``) for the other steps-per-epoch and slot counts it may meet (every distinct one
    typically, every pairing at most). Returns fold_epochs_{min,typical,max},
    epochs_per_task_{min,typical,max}, tasks, chunks, waves, and seconds_{min,typical,max} (this
    machine, the local backend) and ray_seconds_{min,typical,max} (``nodes`` nodes)."""
    for name, v in (
        ("step_time_s", step_time_s),
        ("val_time_s", val_time_s),
        ("compile_s", compile_s),
        ("save_time_s", save_time_s),
        ("setup_s", setup_s),
        ("task_s", task_s),
    ):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {v}")
    for name, v in (
        ("steps_per_epoch", steps_per_epoch),
        ("folds", folds),
        ("epoch_cap", epoch_cap),
        ("patience", patience),
        ("fold_chunk", fold_chunk),
        ("nodes", nodes),
        ("points", points),
    ):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v}")
    if not (0 <= recompiles_typical <= recompiles_max):
        raise ValueError(f"need 0 <= recompiles_typical <= recompiles_max, got {recompiles_typical}, {recompiles_max}")
    best = patience if best_epoch is None else int(best_epoch)
    if best < 0:
        raise ValueError(f"best_epoch must be >= 0, got {best_epoch}")
    tasks = points * folds
    chunk = min(fold_chunk, tasks)
    per_task = {
        "min": min(epoch_cap, patience + 1),
        "typical": min(epoch_cap, best + patience + 1),
        "max": epoch_cap,
    }
    epoch_call = steps_per_epoch * step_time_s + val_time_s + save_time_s  # one epoch of a full chunk
    chunks = math.ceil(tasks / chunk)
    waves = math.ceil(chunks / nodes)
    out = {
        "tasks": tasks,
        "fold_chunk": chunk,
        "chunks": chunks,
        "nodes": nodes,
        "waves": waves,
        "epoch_call_s": epoch_call,
        "best_epoch_assumed": best,
        "recompiles_typical": recompiles_typical,
        "recompiles_max": recompiles_max,
    }
    once = setup_s + compile_s  # a process's (a Ray task's) first compiles
    recompiles = {"min": 0, "typical": recompiles_typical, "max": recompiles_max}
    for k, e in per_task.items():
        extra = recompiles[k] * compile_s
        out[f"epochs_per_task_{k}"] = e
        out[f"fold_epochs_{k}"] = tasks * e
        out[f"seconds_{k}"] = once + extra + tasks * e / chunk * epoch_call + tasks * task_s
        out[f"ray_seconds_{k}"] = waves * (once + extra + e * epoch_call + chunk * task_s)
    return out


# ---------------------------------------------------------------------------------------------------
# calibration: the run's own compiled epoch, a few steps
# ---------------------------------------------------------------------------------------------------
def calibrate(engine, plans, n_slots: int, *, steps: int = 3, reps: int = 2, rehearse: bool = False) -> dict:
    """Seconds of one optimizer step and one validation pass for a full chunk of ``n_slots`` folds,
    with the engine's own compiled program (its epoch driver, conv implementation, shapes), on the
    first folds' real batches. The epoch is compiled for ``steps`` steps first (compile_s); then
    ``reps`` calls are timed and the fastest is kept (a shared machine only ever slows a call).
    With ``rehearse``, also what the run costs beyond its epochs (:func:`rehearse_tasks`)."""
    B = engine.tcfg.batch_size
    chosen = [plans[i % len(plans)] for i in range(n_slots)]
    run = SlotRun(engine, list({p.fold_id: p for p in chosen}.values()), None)
    t0 = time.perf_counter()
    run.start(run.tasks, n_slots)
    start_s = time.perf_counter() - t0
    K = len(run.slots)
    idx = np.zeros((steps, K, B), np.int32)
    for k, t in enumerate(run.slots):
        b = epoch_batches(run.plan(t), seed=engine.tcfg.seed, epoch=0, batch_size=B)
        idx[:, k] = b[np.arange(steps) % len(b)]
    active = np.ones((steps, K), bool)
    fold_ids = np.array([t[1] for t in run.slots], np.int32)
    epochs = np.zeros(K, np.int32)
    c0 = engine.compile_seconds
    t0 = time.perf_counter()
    st, loss = engine.run_epoch(run.st, run.scaler, idx, active, fold_ids, epochs)
    np.asarray(loss)
    first = time.perf_counter() - t0
    compile_s = engine.compile_seconds - c0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        st, loss = engine.run_epoch(st, run.scaler, idx, active, fold_ids, epochs)
        np.asarray(loss)
        times.append(time.perf_counter() - t0)
    run.st = st
    run.validate()  # compiles the evaluation program
    vt = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run.validate()
        vt.append(time.perf_counter() - t0)
    out = {
        "step_time_s": min(times) / steps,
        "val_time_s": min(vt),
        "compile_s": compile_s if compile_s > 0 else first,
        "calibration_steps": steps,
        "fold_chunk": K,
        "loss_finite": bool(np.all(np.isfinite(np.asarray(loss)))),
    }
    if rehearse:
        out.update(rehearse_tasks(engine, plans, run, K, steps, start_s, epoch_s=min(times) + min(vt)))
    return out


def rehearse_tasks(engine, plans, run, K: int, steps: int, start_s: float, epoch_s: float) -> dict:
    """What a run costs beyond its epochs, measured: a resume checkpoint of the calibration's slots
    (``save_s``), then twice K whole tasks of one epoch of ``steps`` steps (the folds' own validation
    and test windows, their fold checkpoints and evaluation, into a temporary run directory). The
    second round's time less its epoch call is ``task_s`` x K; the first round's surplus over the
    second, plus the first slot fill, is ``setup_s`` (first use of the host-side programs)."""
    B = engine.tcfg.batch_size
    eng = copy.copy(engine)  # one epoch a task; the compiled programs are shared
    eng.tcfg = dataclasses.replace(engine.tcfg, max_epochs=1)
    short = [dataclasses.replace(p, train_idx=np.asarray(p.train_idx)[: steps * B]) for p in plans]
    with tempfile.TemporaryDirectory(prefix="sonnet-jax-plan-") as tmp:
        rd = RunDir(tmp)
        state = run.state()
        rd.save_state(state)  # the first write imports and opens what the later ones reuse
        t0 = time.perf_counter()
        rd.save_state(state)
        save_s = time.perf_counter() - t0
        rounds = []
        for r in range(2):
            part = [short[(r * K + i) % len(short)] for i in range(K)]
            part = list({p.fold_id: p for p in part}.values())
            t0 = time.perf_counter()
            res, _ = train_folds(
                eng, part, n_slots=K, progress=Progress(on_fold_done=rd.save_fold, save_state=rd.save_state)
            )
            evaluate_folds(eng, res, n_slots=K)
            rounds.append((time.perf_counter() - t0, len(part)))
    (t1, n1), (t2, n2) = rounds
    task_s = max(0.0, t2 - epoch_s - save_s) / n2
    return {
        "save_s": save_s,
        "task_s": task_s,
        "setup_s": start_s + max(0.0, t1 - t2 * n1 / n2),
        "rehearsed_tasks": n1 + n2,
    }


def node_projection(proj: dict, sizing: dict, nodes: int, compile_s: float, here_cpus: int) -> dict:
    """Wall seconds on ``nodes`` Ray nodes whose tasks are sized by ``sizing`` (sonnet_jax/sweep/ray_loso.py:
    size_tasks): ``tasks_per_node`` tasks of ``cpus_per_task`` CPUs at once on each node, so
    ``ceil(chunks / (nodes x tasks_per_node))`` waves, and a task's epoch takes the one measured here
    (``here_cpus`` CPUs) times here_cpus / cpus_per_task (assumed: the step time scales with the CPUs)."""
    per_node = max(1, min(sizing["tasks_per_node"]))
    waves = math.ceil(proj["chunks"] / (nodes * per_node))
    speed = here_cpus / max(1, sizing["cpus_per_task"])
    out = {
        "node_tasks_per_node": per_node,
        "node_cpus_per_task": sizing["cpus_per_task"],
        "node_task_memory": sizing["memory"],
        "node_task_memory_capped": sizing["capped"],
        "node_waves": waves,
        "node_speed_factor": speed,
    }
    for k in ("min", "typical", "max"):
        out[f"node_seconds_{k}"] = waves * (compile_s + proj[f"epochs_per_task_{k}"] * proj["epoch_call_s"] * speed)
    return out


def plan_run(
    cache,
    run,
    exe,
    *,
    nodes: int = 1,
    points: int = 1,
    steps: int = 3,
    best_epoch: int | None = None,
    windows=None,
    node_cpus: int | None = None,
    node_memory_gib: float | None = None,
) -> dict:
    """The plan of `run` (``points`` runs of its shapes, e.g. a gamma x lr grid) over a window cache:
    what it will train and how long it should take here and on ``nodes`` Ray nodes; with ``node_cpus``
    and ``node_memory_gib`` also how its Ray tasks fit such nodes (:func:`node_projection`)."""
    for name, v in (("nodes", nodes), ("points", points), ("steps", steps)):
        if isinstance(v, bool) or int(v) != v or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if windows is None:
        windows, spec = load_run_data(cache, run)
    else:
        windows, spec = windows
    plans = fold_plans(windows, run)
    t = run.train
    base = {
        "model": run.model.name,
        "folds": len(plans),
        "points": points,
        "windows": len(windows),
        "train_windows_max": max(len(p.train_idx) for p in plans),
        "train_windows": [len(p.train_idx) for p in plans],
        "batch_size": t.batch_size,
        "epoch_cap": t.max_epochs,
        "patience": t.patience,
        "nodes": nodes,
    }
    if run.model.name in BASELINE_MODELS:
        return {**base, "neural": False}
    S = steps_per_epoch(base["train_windows_max"], t.batch_size)
    engine = make_engine(run, exe, spec, windows)
    chunk = auto_fold_chunk(engine, len(plans) * points, base["train_windows_max"], exe)
    cal = calibrate(engine, plans, min(chunk, len(plans)), steps=min(steps, S), rehearse=True)
    # a chunk wider than one run's folds (a grid): its step costs about chunk / K times the one measured
    scale = chunk / cal["fold_chunk"]
    every = exe.checkpoint_every
    typ, most = epoch_shapes(plans, t.batch_size, min(chunk, len(plans) * points))
    proj = projection(
        cal["step_time_s"] * scale,
        S,
        len(plans),
        t.max_epochs,
        t.patience,
        chunk,
        nodes,
        points=points,
        val_time_s=cal["val_time_s"] * scale,
        compile_s=cal["compile_s"],
        best_epoch=best_epoch,
        save_time_s=cal["save_s"] * scale / every if every else 0.0,
        setup_s=cal["setup_s"],
        task_s=cal["task_s"],
        recompiles_typical=typ - 1,
        recompiles_max=most - 1,
    )
    out = {**base, "neural": True, "steps_per_epoch": S, "calibration": cal, "chunk_scale": scale, **proj}
    if node_cpus is not None or node_memory_gib is not None:
        for name, v in (("node_cpus", node_cpus), ("node_memory_gib", node_memory_gib)):
            if v is None or not v > 0:
                raise ValueError(f"plan: --node-cpus and --node-memory-gib go together, each > 0 (got {name}={v})")
        need = exe.task_memory_gib * 2**30 or task_memory_bytes(engine, chunk, base["train_windows_max"])
        node = {"cpus": int(node_cpus), "memory": int(node_memory_gib * 2**30)}
        sizing = size_tasks(need, [node] * nodes, exe.cpus_per_task)
        out.update(node_cpus=int(node_cpus), node_memory_gib=float(node_memory_gib), node_task_need=int(need))
        out.update(node_projection(proj, sizing, nodes, cal["compile_s"], os.cpu_count() or 1))
    return out


def epoch_shapes(plans, batch_size: int, chunk: int) -> tuple[int, int]:
    """How many epoch programs a run compiles: typically one per distinct steps-per-epoch of its folds
    (an epoch call runs its slots' longest); at most that times the slot counts compaction halves the
    chunk to (sonnet_jax/train/scheduler.py)."""
    n_steps = len({steps_per_epoch(len(p.train_idx), batch_size) for p in plans})
    sizes, k = 1, chunk
    while k > 1:
        k //= 2
        sizes += 1
    return n_steps, n_steps * sizes


def format_plan(p: dict) -> str:
    """The plan as the lines `sonnet-jax plan` prints."""
    pts = f"{p['points']} x " if p["points"] > 1 else ""
    head = f"{p['model']}: {pts}{p['folds']} folds"
    if not p.get("neural"):
        return f"{head}, {p['windows']} windows: a baseline, no training epochs (seconds)"
    c = p["calibration"]
    lines = [
        f"{head}, {p['windows']} windows, at most {p['train_windows_max']} training windows a fold "
        f"-> {p['steps_per_epoch']} steps of batch {p['batch_size']} an epoch",
        f"  fold-epochs: at most {p['fold_epochs_max']} ({p['tasks']} tasks x epoch cap {p['epoch_cap']}); "
        f"at least {p['fold_epochs_min']} (patience {p['patience']}); typical {p['fold_epochs_typical']} "
        f"(assuming the best epoch at {p['best_epoch_assumed']})",
        f"  step time here: {c['step_time_s']:.4g} s per step of {c['fold_chunk']} fold slots "
        f"({c['calibration_steps']} steps of the compiled epoch timed after a {c['compile_s']:.1f} s compile); "
        f"validation {c['val_time_s']:.3g} s an epoch",
        f"  fold chunk {p['fold_chunk']}"
        + (f" (step scaled x{p['chunk_scale']:.2g})" if p["chunk_scale"] != 1 else ""),
        f"  beyond the epochs (rehearsed on {c['rehearsed_tasks']} one-epoch tasks): {c['setup_s']:.1f} s first use, "
        f"{c['task_s']:.2g} s a task (init, fold checkpoint, evaluation), {c['save_s']:.2g} s a resume checkpoint; "
        f"at most {p['recompiles_max']} more compiles of the epoch ({p['recompiles_typical']} typical)",
        f"  this machine: typical {human(p['seconds_typical'])} "
        f"(at least {human(p['seconds_min'])}, at most {human(p['seconds_max'])})",
        f"  {p['nodes']} Ray node{'s' if p['nodes'] > 1 else ''} of this kind: {p['chunks']} tasks in "
        f"{p['waves']} wave{'s' if p['waves'] > 1 else ''}, typical {human(p['ray_seconds_typical'])} "
        f"(at least {human(p['ray_seconds_min'])}, at most {human(p['ray_seconds_max'])})",
    ]
    if "node_tasks_per_node" in p:
        gib = 2**30
        lines.append(
            f"  {p['nodes']} node{'s' if p['nodes'] > 1 else ''} of {p['node_cpus']} CPUs and "
            f"{p['node_memory_gib']:g} GiB: "
            f"a task needs {p['node_task_need'] / gib:.1f} GiB and asks for {p['node_task_memory'] / gib:.1f} GiB"
            + (" (capped at the node's: it may not fit)" if p["node_task_memory_capped"] else "")
            + f" and {p['node_cpus_per_task']} CPUs; {p['node_tasks_per_node']} tasks per node at once, "
            f"{p['node_waves']} wave{'s' if p['node_waves'] > 1 else ''}, typical {human(p['node_seconds_typical'])} "
            f"(at least {human(p['node_seconds_min'])}, at most {human(p['node_seconds_max'])}; "
            f"a task's step assumed {p['node_speed_factor']:.2g}x the one measured here)"
        )
    return "\n".join(lines)
