"""The LOSO-epoch case: compile and time one ``Engine.run_epoch`` call (S steps for K fold slots)
of the project's trainer on synthetic random windows of a preset's shape.

Result fields (one dict per case, in report.json's ``loso`` list): ``case`` (the :class:`Case`),
``label``, ``chunk`` / ``n_chunks`` (folds per call, calls per K folds), ``batch``, ``frames``,
``features``, ``driver`` (the epoch driver that ran), ``params``, ``compile_s``,
``xla_epoch_bytes`` (XLA's planned temp bytes + 3x the train state, per chunk),
``xla_gflop_per_step`` (cost analysis, see :func:`flops_per_step`), optional ``flops_note`` /
``memory_note`` / ``error``; for timed cases also ``warmup_s``, ``call_s`` (each timed call),
``call_median_s``, ``epoch_s``, ``fold_windows_per_s``, ``loss_finite``, ``peak_rss_bytes``,
``rss_before_bytes``, ``warmup_only`` and, with a sequential partner, ``paired_seq_call_s``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, replace

import numpy as np

from benchmarks.cases import SHAPES, Case, shape_spec
from benchmarks.machine import available_bytes, peak_rss_bytes, reset_peak_rss


class RandomWindows:
    """Synthetic random windows of one shape, shared by every case of that shape."""

    def __init__(self, shapes: str, seed: int = 0):
        self.spec, self.batch = shape_spec(shapes)
        n = SHAPES[shapes]["windows"]
        rng = np.random.default_rng(seed)
        self.x = rng.normal(size=(n, 3, self.spec.frames, self.spec.width)).astype(np.float32)
        self.bite = rng.uniform(0, 3, size=(n, 2)).astype(np.float32)
        self.y = (rng.uniform(size=n) < 0.4).astype(np.int32)
        self.rng = rng


def epoch_compiled(engine):
    """The compiled program of one epoch call: the whole-epoch scan, or the per-step program of the loop driver."""
    name = "epoch" if engine.epoch_driver == "scan" else "step"
    return next(v for k, v in engine._cache.items() if k[0] == name)  # noqa: SLF001 (benchmark introspection)


def flops_per_step(compiled) -> float:
    """XLA cost-analysis flops of one step of all K slots: the loop driver's step program, or the scan
    driver's epoch program, whose while-loop body XLA's HLO cost analysis counts once (it does not
    multiply by the trip count; checked: S = 4 and S = 8 report the same count)."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def xla_miscounts(conv_impl: str, params) -> bool:
    """True when some conv of the model may resolve to an impl whose flops XLA's cost analysis does
    not see: the native kernels "onednn" and "winograd_native" (custom calls count as 0). The kernel
    shape does not carry the stride, so a strided wide conv counts too: at worst one extra compile of
    the lax program for the recount."""
    import jax

    from sonnet_jax.ops.conv import resolve_impl

    kernels = [
        leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
        if getattr(path[-1], "key", None) == "kernel" and getattr(leaf, "ndim", 0) == 4
    ]
    return any(resolve_impl(conv_impl, k.shape) in ("onednn", "winograd_native") for k in kernels)


def case_configs(case: Case, batch: int, conv_impl: str | None = None):
    """(RunConfig, ExecConfig) of a case: its model at its shapes' preset, the data's batch size, the
    case's strategy and epoch driver, and optionally another conv formulation."""
    from sonnet_jax.presets import resolve

    sets = {
        "train.batch_size": batch,
        "exec.strategy": case.strategy,
        "exec.epoch_driver": case.driver,
        "exec.remat": case.remat,
    }
    run, exe = resolve(SHAPES[case.shapes]["preset"], case.model, sets)
    return run, (replace(exe, conv_impl=conv_impl) if conv_impl else exe)


def make_engine(case: Case, data: RandomWindows, conv_impl: str | None = None):
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train.engine import Engine
    from sonnet_jax.train.folddata import uses_scaling

    run, exe = case_configs(case, data.batch, conv_impl)
    return Engine(get_model(case.model), run, data.spec, data.x, data.bite, data.y, exe=exe, scale=uses_scaling(run))


def reps_within(case_reps: int, t_warm: float, deadline: float | None) -> int:
    """Timed calls after the warm-up: as planned, but no more than the time budget leaves room for
    (0: the warm-up call is the only timing; the result says so)."""
    if deadline is None:
        return max(1, case_reps)
    return max(0, min(case_reps, int((deadline - time.perf_counter()) / max(t_warm, 1e-9))))


def run_epoch_case(
    case: Case,
    data: RandomWindows,
    *,
    per_fold_bytes: float | None = None,
    mem_budget: float | None = None,
    deadline: float | None = None,
    partner=None,
):
    """Compile and time one epoch call of `case` (K folds in chunks that fit memory) -> (result, call):
    call() times one more epoch call (None when nothing ran).

    partner: the call of this case's sequential twin (same model, shapes, driver); each timed call
    is then followed by one partner call, and the result gets ``paired_seq_call_s``: the twin timed
    right next to this case, round by round, so that the vmap/sequential ratio sees the same load."""
    import jax
    import jax.numpy as jnp

    from sonnet_jax.models.registry import param_count

    tmap = jax.tree_util.tree_map
    K = case.folds if case.strategy == "vmap" else 1
    S, B, N = case.steps, data.batch, data.x.shape[0]
    budget = mem_budget if mem_budget is not None else 0.6 * available_bytes()
    chunk = K
    if per_fold_bytes and per_fold_bytes * K > budget:
        chunk = max(1, int(budget // per_fold_bytes))
    out = {
        "case": asdict(case),
        "label": case.label,
        "chunk": chunk,
        "n_chunks": math.ceil(K / chunk),
        "batch": B,
        "frames": data.spec.frames,
        "features": data.spec.width,
    }
    reset_peak_rss()
    rss0 = peak_rss_bytes()
    engine = make_engine(case, data)
    out["driver"] = engine.epoch_driver
    one = engine.init_fold(0)
    out["params"] = param_count(one.params)
    st = tmap(lambda *a: jnp.stack(a), *[engine.init_fold(f) for f in range(chunk)])
    F = data.spec.width
    sc = (jnp.zeros((chunk, 3, F), jnp.float32), jnp.ones((chunk, 3, F), jnp.float32))
    idx = data.rng.integers(0, N, size=(S, chunk, B)).astype(np.int32)
    active = np.ones((S, chunk), bool)
    fold_ids = np.arange(chunk, dtype=np.int32)
    epochs = np.zeros(chunk, np.int32)
    # memory analysis compiles the exact program run_epoch uses (same shapes: cached, not recompiled)
    while True:
        try:
            mem = engine.epoch_memory_bytes(chunk, S)
        except Exception as e:  # noqa: BLE001 - memory analysis is best effort on some backends
            mem, out["memory_note"] = float("nan"), f"memory analysis failed: {e}"
            break
        if mem <= budget or chunk == 1:
            break
        chunk = max(1, min(chunk // 2, int(chunk * budget / mem)))  # too big: smaller chunk, recompile
        out.update(chunk=chunk, n_chunks=math.ceil(K / chunk))
        st = tmap(lambda a, n=chunk: a[:n], st)
        sc = tuple(a[:chunk] for a in sc)
        idx, active, fold_ids, epochs = idx[:, :chunk], active[:, :chunk], fold_ids[:chunk], epochs[:chunk]
    out["compile_s"] = engine.compile_seconds
    out["xla_epoch_bytes"] = mem  # temp bytes + 3 x the train state (Engine.epoch_memory_bytes)
    if mem > budget and not case.compile_only:
        out["error"] = f"skipped: XLA plans {mem / 2**30:.1f} GiB for one fold, {budget / 2**30:.1f} GiB allowed"
        return out, None
    flops = flops_per_step(epoch_compiled(engine))
    if xla_miscounts(engine.exe.conv_impl, one.params):
        # count the same arithmetic on the plain lax.conv program (compiled, not run)
        with warnings.catch_warnings():  # compiled only: the scan-speed warning does not apply
            warnings.simplefilter("ignore", RuntimeWarning)
            ref = make_engine(case, data, conv_impl="lax")
        ref.epoch_memory_bytes(chunk, S)
        flops = flops_per_step(epoch_compiled(ref))
        out["flops_note"] = "flops counted on the conv_impl='lax' program (same arithmetic)"
    out["xla_gflop_per_step"] = flops / 1e9
    if case.compile_only:
        out["peak_rss_bytes"] = peak_rss_bytes()
        if mem > budget:
            out["memory_note"] = (
                f"XLA plans {mem / 2**30:.1f} GiB for one fold: more than the "
                f"{budget / 2**30:.1f} GiB a run may use here"
            )
        return out, None

    def call():
        nonlocal st  # run_epoch donates the state: each call runs on the last one's
        t = time.perf_counter()
        st, loss = engine.run_epoch(st, sc, idx, active, fold_ids, epochs)
        loss = jax.block_until_ready(loss)
        return time.perf_counter() - t, loss

    t_warm, loss = call()
    times, paired = [], []
    t_partner = partner()[0] if partner is not None else 0.0  # its warm call: the twin ran long ago
    for _ in range(reps_within(case.reps, t_warm + t_partner, deadline)):
        times.append(call()[0])
        if partner is not None:
            paired.append(partner()[0])
    if paired:
        out["paired_seq_call_s"] = paired
    out["warmup_only"] = not times
    t_call = float(np.median(times or [t_warm]))
    t_epoch = t_call * out["n_chunks"]  # K folds = ceil(K / chunk) calls of the chunk
    out.update(
        warmup_s=t_warm,
        call_s=times,
        call_median_s=t_call,
        epoch_s=t_epoch,
        fold_windows_per_s=K * S * B / t_epoch,
        loss_finite=bool(np.all(np.isfinite(np.asarray(loss)))),
        peak_rss_bytes=peak_rss_bytes(),
        rss_before_bytes=rss0,
    )
    return out, call
