"""Paper scale on this machine: what one LOSO run and the paper's gamma x lr grid would take here.

For each neural model at the paper preset (its window shape, widths and batch 128), one training
step (forward, backward, Adam) of sonnet-jax (the trainer's conv choice, ``exec.conv_impl="auto"``)
and of the reference Keras model (benchmarks/keras_ref.py, Keras 3 on TensorFlow without XLA, as the
reference ran) is timed after a warm-up step. A SoNNET step at batch 128 takes tens of seconds on a
small box, so the SoNNETs are timed at batch ``SONNET_BATCH`` and scaled linearly to 128 (the report
says so; a conv step's cost is linear in the batch once it is past a few windows). Seconds per
fold-epoch = seconds per step x steps per epoch; the hours come from
:func:`sonnet_jax.plan.projection` with HHCD's size (29 folds, ``HHCD_WINDOWS`` windows without
session 09: /work/shared/reference/hhcd.md), the paper preset's patience and epoch cap, folds one
after another (the reference's way; sonnet-jax batches folds, which on a CPU costs about the
same per fold-step), and the grid of sweeps/gamma_lr.toml.
"""

from __future__ import annotations

import math
import os
import time
import tomllib
from pathlib import Path

import numpy as np

HHCD_FOLDS = 29
HHCD_WINDOWS = 8834  # 9,316 rows - 19 dropped - 463 of session 09 (hhcd.md, "Samples")
SONNET_BATCH = 4
GRID_FILE = Path(__file__).resolve().parent.parent / "sweeps" / "gamma_lr.toml"


def grid_points(path: Path = GRID_FILE) -> tuple[int, str]:
    """(points per model, 'gamma 4 x lr 3') of the paper's gamma x lr grid file."""
    g = tomllib.loads(path.read_text())["grid"]
    return len(g["gamma"]) * len(g["lr"]), f"gamma {len(g['gamma'])} x lr {len(g['lr'])}"


def paper_steps_per_epoch(batch: int, val_fraction: float) -> int:
    """Steps of one fold's epoch at HHCD's size: the other 28 sessions' windows minus validation."""
    n_train = round(HHCD_WINDOWS * (HHCD_FOLDS - 1) / HHCD_FOLDS * (1 - val_fraction))
    return max(1, -(-n_train // batch))


def _jax_step_s(name: str, B: int, reps: int) -> tuple[float, float]:
    """(seconds per step, compile seconds) of one sonnet-jax step at paper shapes, batch B."""
    import jax

    from benchmarks.bench_models import make_batch, make_step
    from benchmarks.cases import shape_spec
    from sonnet_jax.models.registry import get_model, model_config

    spec, _ = shape_spec("paper")
    cfg = model_config(name, "paper")
    model = get_model(name)
    opt, step = make_step(model, cfg, spec)
    v = model.init(jax.random.PRNGKey(0), cfg, spec)
    st = [v["params"], v["batch_stats"], opt.init(v["params"])]
    batch, y = make_batch(spec, B)
    rng = jax.random.PRNGKey(1)
    t0 = time.perf_counter()
    fn = jax.jit(step, donate_argnums=(0, 1, 2)).lower(*st, batch, y, rng).compile()
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(reps + 1):  # the first call warms up
        t = time.perf_counter()
        *st, loss = fn(*st, batch, y, rng)
        jax.block_until_ready(loss)
        if i:
            times.append(time.perf_counter() - t)
    return min(times), compile_s


NODE = {"cpus": 16, "memory": 15 * 2**30}  # a 16-core 16 GB Ray node (`ray start --memory` 15 GiB)


def node_fit(name: str) -> dict | None:
    """How one paper fold of a SoNNET (a Ray task of fold chunk 1) fits a :data:`NODE`: exec.remat's
    auto choice for the node's budget, the task's memory (sonnet_jax/train/memory.py: sonnet_fold_bytes,
    fitted to XLA's plan, plus HHCD's windows and the process) and sonnet_jax/sweep/ray_loso.py:
    size_tasks. None for the TCNs (no estimate without compiling)."""
    from dataclasses import replace

    from sonnet_jax.presets import resolve
    from sonnet_jax.spec import FeatureSpec
    from sonnet_jax.train.memory import TASK_OVERHEAD_BYTES, resolve_remat, size_tasks, sonnet_fold_bytes

    if "sonnet" not in name:
        return None
    run, exe = resolve("paper", name, {})
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    windows = HHCD_WINDOWS * 3 * spec.frames * spec.width * 4
    remat = resolve_remat(run, replace(exe, memory_gib=0.6 * NODE["memory"] / 2**30), spec, windows)
    need = sonnet_fold_bytes(run, spec, remat) + windows + TASK_OVERHEAD_BYTES
    s = size_tasks(need, [NODE])
    return {
        "remat": remat,
        "task_gib": need / 2**30,
        "tasks_per_node": s["tasks_per_node"][0],
        "cpus": s["cpus_per_task"],
    }


def _keras_step_s(name: str, B: int, reps: int) -> float:
    """Seconds per train_on_batch of the reference Keras model at paper shapes, batch B."""
    os.environ.setdefault("KERAS_BACKEND", "tensorflow")
    import keras

    from benchmarks import keras_ref
    from benchmarks.bench_models import make_batch
    from benchmarks.cases import shape_spec
    from sonnet_jax.models.registry import model_config

    spec, _ = shape_spec("paper")
    cfg = model_config(name, "paper")
    triplet = name.startswith("triplet")
    batch, y = make_batch(spec, B)
    batch = {k: np.asarray(a) for k, a in batch.items()}
    if "sonnet" in name:
        model = keras_ref.build_keras_sonnet(cfg, spec, triplet=triplet)
        xs = keras_ref.sonnet_inputs(batch, triplet=triplet, use_bite=spec.use_bite)
    else:
        model = keras_ref.build_keras_tcn(cfg, spec, triplet=triplet)
        xs = keras_ref.tcn_inputs(batch, triplet=triplet, use_bite=spec.use_bite)
    model.compile(
        optimizer=keras.optimizers.Adam(1e-4), loss=keras.losses.BinaryCrossentropy(from_logits=True), jit_compile=False
    )
    yk = np.asarray(y)[:, None]
    model.train_on_batch(xs, yk)  # traces
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        model.train_on_batch(xs, yk)
        times.append(time.perf_counter() - t)
    keras.backend.clear_session()
    return min(times)


def run_paper_scale(*, keras: bool = True, reps: int = 1, log=print, deadline: float | None = None) -> dict:
    """Rows {model, framework, batch_timed, s_per_step (at batch 128), s_per_fold_epoch, hours_loso,
    hours_grid} plus the assumptions; a model whose framework is missing or over the deadline is listed
    in "skipped"."""
    from sonnet_jax.config import NEURAL_MODELS
    from sonnet_jax.plan import projection
    from sonnet_jax.presets import resolve

    points, grid_text = grid_points()
    out = {"rows": [], "skipped": [], "grid": grid_text, "grid_points": points, "folds": HHCD_FOLDS}
    have_keras = keras
    if keras:
        try:
            import tcn  # noqa: F401
            import tensorflow  # noqa: F401
        except ImportError as e:
            have_keras = False
            out["skipped"].append({"label": "keras", "why": f"not installed ({e})"})
    for name in NEURAL_MODELS:
        run, _ = resolve("paper", name, {})
        t = run.train
        S = paper_steps_per_epoch(t.batch_size, t.val_fraction)
        B = SONNET_BATCH if "sonnet" in name else t.batch_size
        out.update(patience=t.patience, epoch_cap=t.max_epochs, batch=t.batch_size, steps_per_epoch=S)
        for fw in ("sonnet-jax", "keras") if have_keras else ("sonnet-jax",):
            if deadline is not None and time.perf_counter() > deadline:
                out["skipped"].append({"label": f"{name} {fw}", "why": "time budget spent"})
                continue
            t0 = time.perf_counter()
            try:
                if fw == "sonnet-jax":
                    s, comp = _jax_step_s(name, B, reps)
                else:
                    s, comp = _keras_step_s(name, B, reps), math.nan
            except Exception as e:  # noqa: BLE001 - one failing model is reported, the rest still run
                out["skipped"].append({"label": f"{name} {fw}", "why": f"{type(e).__name__}: {e}"})
                continue
            s128 = s * t.batch_size / B
            p1 = projection(s128, S, HHCD_FOLDS, t.max_epochs, t.patience, 1)
            pg = projection(s128, S, HHCD_FOLDS, t.max_epochs, t.patience, 1, points=points)
            out["rows"].append(
                {
                    "model": name,
                    "framework": fw,
                    "batch_timed": B,
                    "s_per_step_timed": s,
                    "compile_s": comp,
                    "s_per_step": s128,
                    "s_per_fold_epoch": s128 * S,
                    "hours_loso_typical": p1["seconds_typical"] / 3600,
                    "hours_loso_max": p1["seconds_max"] / 3600,
                    "hours_grid_typical": pg["seconds_typical"] / 3600,
                    "epochs_per_fold_typical": p1["epochs_per_task_typical"],
                    "node_fit": node_fit(name) if fw == "sonnet-jax" else None,
                }
            )
            log(
                f"[bench] paper scale {name} {fw}: {s:.3g} s/step at B={B}, {s128 * S:.0f} s per fold-epoch "
                f"[{time.perf_counter() - t0:.0f} s]"
            )
    return out


def paper_scale_section(res: dict) -> list[str]:
    """The report section "paper scale on this machine" (benchmarks/report.py SECTIONS)."""
    ps = res.get("paper_scale")
    if not ps:
        return []
    L = [
        "",
        "## Paper scale on this machine",
        "",
        (
            f"One training step at the paper preset (batch {ps.get('batch', 128)}), timed here after a warm-up; "
            f"SoNNETs timed at batch {SONNET_BATCH} and scaled linearly to {ps.get('batch', 128)}. A fold-epoch is "
            f"{ps.get('steps_per_epoch', '-')} steps (HHCD: {HHCD_WINDOWS} windows, {ps['folds']} folds, "
            "20 % validation). Hours from `sonnet_jax.plan.projection` with folds one after another: typical = "
            f"{ps.get('patience', '-')} epochs of patience after a best epoch at {ps.get('patience', '-')} "
            f"({2 * ps.get('patience', 0) + 1} epochs a fold), at most = the epoch cap "
            f"({ps.get('epoch_cap', '-')}); the grid is sweeps/gamma_lr.toml ({ps['grid']} = "
            f"{ps['grid_points']} runs a model). On N Ray nodes divide by about N "
            "(`sonnet-jax plan --nodes N --node-cpus C --node-memory-gib M`). Ray tasks per 16-core 16 GB node "
            "(15 GiB for Ray): one fold a task, its memory the fitted XLA plan under `exec.remat=auto` plus the "
            "windows and the process, its CPUs the node's shared among them (sonnet_jax/sweep/ray_loso.py)."
        ),
        "",
        "| model | framework | s/step (B=128) | s per fold-epoch | h per LOSO run (typical) | h per LOSO run "
        "(epoch cap) | h per gamma x lr grid (typical) | vs Keras | Ray tasks per 16-core 16 GB node |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    keras = {r["model"]: r for r in ps["rows"] if r["framework"] == "keras"}
    for r in ps["rows"]:
        k = keras.get(r["model"])
        vs = f"{k['s_per_step'] / r['s_per_step']:.2f}x" if k and r["framework"] == "sonnet-jax" else ""
        nf = r.get("node_fit")
        fit = (
            f"{nf['tasks_per_node']} x {nf['cpus']} CPUs ({nf['task_gib']:.1f} GiB, remat {nf['remat']})" if nf else ""
        )
        L.append(
            f"| {r['model']} | {r['framework']} | {r['s_per_step']:.3g} | {r['s_per_fold_epoch']:,.0f} | "
            f"{r['hours_loso_typical']:,.1f} | {r['hours_loso_max']:,.0f} | {r['hours_grid_typical']:,.0f} | {vs} | "
            f"{fit} |"
        )
    for s in ps["skipped"]:
        L.append(f"- skipped {s['label']}: {s['why']}")
    return L
