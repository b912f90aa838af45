"""Paper-size Triplet-SoNNET LOSO epoch, all 30 folds batched, on one GPU (run by benchmarks/gpu.sh).

    bash benchmarks/gpu.sh                        # tf32 epoch, then bf16 epoch + agreement check
    bash benchmarks/gpu.sh --precision bf16       # one precision only
    python -m benchmarks gpu --help

What it does: synthetic random windows at the paper's shapes (T = 90 frames at 15 fps, F = 173
features per diner, B = 128, Triplet-SoNNET w = 2); the folds are trained by the project's own
``Engine.run_epoch`` (one jitted lax.scan over the epoch's steps, folds vmapped), in chunks of
folds sized by XLA's memory analysis against the GPU's memory (a divisor of the fold count, so
one compile serves every chunk). One warm-up call of the first chunk, then every chunk is
timed: fold-windows/s = folds x steps x B / time. The fraction of peak is the useful work
(XLA cost analysis of one single-fold step x folds x steps, per second) over the GPU's dense
peak at that precision (table below, or ``--peak-tflops``).

Precision (``--precision``) sets ``jax.default_matmul_precision`` for every conv and matmul:
``fp32`` = "highest" (true fp32, CUDA-core peak), ``tf32`` = "tensorfloat32" (tensor cores),
``bf16`` = "bfloat16" (bf16 operands, fp32 accumulation; parameters, optimizer state and BN
stay fp32). ``both`` runs tf32 and bf16 from the same initial weights and batches and reports
how far their per-fold training losses and decisions on held-out windows differ. Whether
metrics stay equal within noise needs a real LOSO run: the env var
``JAX_DEFAULT_MATMUL_PRECISION=bfloat16`` applies the same setting to ``sonnet-jax loso``.

Without a GPU it stops with a clear message (``--allow-cpu --smoke`` runs a tiny CPU version,
for checking the script itself).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

# dense (no sparsity) peak TFLOP/s: (fp32 on CUDA cores, tf32 tensor cores, bf16 tensor cores)
PEAK_TFLOPS = [  # first match in the device name wins (order matters)
    ("GH200", (67.0, 494.7, 989.4)),
    ("H200", (67.0, 494.7, 989.4)),
    ("H100 NVL", (60.0, 417.5, 835.0)),
    ("H100 PCIE", (51.2, 378.0, 756.0)),
    ("H100", (67.0, 494.7, 989.4)),  # SXM5 (e.g. "NVIDIA H100 80GB HBM3")
    ("H800", (67.0, 494.7, 989.4)),
    ("A100", (19.5, 156.0, 312.0)),
    ("L40S", (91.6, 183.0, 362.0)),
    ("L4", (30.3, 60.0, 121.0)),
    ("A10", (31.2, 62.5, 125.0)),
]
PRECISIONS = {"fp32": ("highest", 0), "tf32": ("tensorfloat32", 1), "bf16": ("bfloat16", 2)}


def _plain(d: dict) -> dict:
    """A config section as JSON-ready values (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def peak_tflops(device_name: str, precision: str) -> float | None:
    name = device_name.upper()
    for key, peaks in PEAK_TFLOPS:
        if key in name:
            return peaks[PRECISIONS[precision][1]]
    return None


def divisor_chunk(n_folds: int, per_fold_bytes: float, budget: float) -> int:
    """Largest divisor of n_folds whose chunk fits the budget (linear estimate from one fold)."""
    for c in range(n_folds, 0, -1):
        if n_folds % c == 0 and c * per_fold_bytes <= budget:
            return c
    return 1


def _device_memory(dev) -> float:
    try:
        st = dev.memory_stats() or {}
        return float(st.get("bytes_limit") or st.get("bytes_reservable_limit") or 0) or float("nan")
    except Exception:  # noqa: BLE001 - not every backend reports it
        return float("nan")


def gpu_configs(mcfg, batch: int):
    """(RunConfig, ExecConfig) of the GPU epoch: the paper preset's training recipe at batch `batch`
    with model config `mcfg`, folds vmapped, the backend's default conv formulation ("auto": lax)."""
    from dataclasses import replace

    from sonnet_jax.presets import resolve

    run, exe = resolve("paper", mcfg.name, {"train.batch_size": batch, "exec.strategy": "vmap"})
    return replace(run, model=mcfg), exe


def run_precision(
    precision, *, folds, steps, batch, n_windows, spec, mcfg, deadline, mem_budget, log, seed=0, chunk=None
):
    import jax
    import jax.numpy as jnp

    from benchmarks.loso_case import epoch_compiled, flops_per_step
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train.engine import Engine

    tmap = jax.tree_util.tree_map
    prec = PRECISIONS[precision][0]
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n_windows, 3, spec.frames, spec.width), dtype=np.float32)
    bite = rng.uniform(0, 3, (n_windows, 2)).astype(np.float32)
    y = (rng.uniform(size=n_windows) < 0.33).astype(np.int32)
    run, exe = gpu_configs(mcfg, batch)
    out = {"precision": precision, "matmul_precision": prec}
    with jax.default_matmul_precision(prec):
        eng = Engine(get_model(mcfg.name), run, spec, x, bite, y, exe=exe, scale=False)
        # one fold: its memory (for the chunk size) and the useful flops of one step
        one_bytes = eng.epoch_memory_bytes(1, steps)
        one_flops = flops_per_step(epoch_compiled(eng))
        c = chunk or divisor_chunk(folds, one_bytes * 1.1, mem_budget)
        need = one_bytes if c == 1 else eng.epoch_memory_bytes(c, steps)
        while need > mem_budget and c > 1 and not chunk:  # the linear estimate was optimistic: shrink
            smaller = divisor_chunk(folds, need / c * 1.1, mem_budget)
            c = smaller if smaller < c else max(d for d in range(1, c) if folds % d == 0)
            need = one_bytes if c == 1 else eng.epoch_memory_bytes(c, steps)
        out.update(
            chunk=c,
            n_chunks=math.ceil(folds / c),
            one_fold_bytes=one_bytes,
            chunk_bytes=float(need),
            gflop_per_fold_step=one_flops / 1e9,
            compile_s=eng.compile_seconds,
        )
        log(
            f"[gpu] {precision}: chunk {c} folds ({out['n_chunks']} calls), XLA {need / 2**30:.1f} GiB per chunk, "
            f"{one_flops / 1e9:.0f} GFLOP per fold-step, compile {eng.compile_seconds:.1f} s"
        )
        init = [tmap(np.asarray, eng.init_fold(f)) for f in range(folds)]
        F = spec.width
        sc = (jnp.zeros((c, 3, F), jnp.float32), jnp.ones((c, 3, F), jnp.float32))
        idx_all = rng.integers(0, n_windows, size=(steps, folds, batch)).astype(np.int32)

        def chunk_args(i):
            sl = slice(i * c, min((i + 1) * c, folds))
            st = tmap(lambda *a: jnp.asarray(np.stack(a)), *init[sl])
            k = sl.stop - sl.start
            idx = idx_all[:, sl]
            if k < c:  # pad the last chunk with inactive slots (no recompile)
                st = tmap(lambda a: jnp.concatenate([a, jnp.repeat(a[:1], c - k, 0)]), st)
                idx = np.concatenate([idx, np.repeat(idx[:, :1], c - k, 1)], 1)
            act = np.zeros((steps, c), bool)
            act[:, :k] = True
            return st, idx, act, np.arange(sl.start, sl.start + c, dtype=np.int32) % folds, np.zeros(c, np.int32), k

        st, idx, act, fid, ep, _ = chunk_args(0)
        t = time.perf_counter()
        jax.block_until_ready(eng.run_epoch(st, sc, idx, act, fid, ep))
        out["warmup_s"] = time.perf_counter() - t
        out["compile_s"] = eng.compile_seconds
        times, losses, done, finals = [], [], 0, []
        for i in range(out["n_chunks"]):
            if time.perf_counter() > deadline:
                log(f"[gpu] {precision}: deadline reached after {i} of {out['n_chunks']} chunks; extrapolating")
                break
            st, idx, act, fid, ep, k = chunk_args(i)
            t = time.perf_counter()
            new, loss = eng.run_epoch(st, sc, idx, act, fid, ep)
            loss = np.asarray(jax.block_until_ready(loss))
            times.append(time.perf_counter() - t)
            losses += loss[:k].tolist()
            done += k
            if i == 0:
                finals = new
        t_done = float(sum(times))
        t_epoch = t_done * folds / max(done, 1)
        fw = folds * steps * batch / t_epoch
        out.update(
            chunk_s=times,
            folds_timed=done,
            epoch_s=t_epoch,
            extrapolated=done < folds,
            fold_windows_per_s=fw,
            tflops=one_flops * folds * steps / t_epoch / 1e12,
            fold_losses=losses,
            loss_finite=bool(np.all(np.isfinite(losses))),
        )
        # decisions of chunk 0's trained folds on held-out random windows (for the precision check)
        ev = rng.integers(0, n_windows, size=(c, min(1024, n_windows))).astype(np.int32)
        logits = eng.logits(finals.variables, sc, ev)
        out["_logits"] = logits
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks gpu", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--precision", default="both", choices=("both", "fp32", "tf32", "bf16"))
    ap.add_argument("--folds", type=int, default=30)
    ap.add_argument(
        "--steps",
        type=int,
        default=55,
        help="steps per fold epoch (default 55: HHCD's ~7,000 training windows per fold / B=128)",
    )
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--windows", type=int, default=8192, help="synthetic windows held on the device")
    ap.add_argument("--w", type=float, default=2.0, help="SoNNET filter scale (paper: 2)")
    ap.add_argument("--chunk", type=int, default=0, help="folds per call (0: the largest divisor that fits memory)")
    ap.add_argument("--mem-fraction", type=float, default=0.85, help="share of the device memory a chunk may plan")
    ap.add_argument("--peak-tflops", type=float, default=None, help="dense peak for the fraction (overrides the table)")
    ap.add_argument("--deadline-s", type=float, default=400.0, help="stop timing chunks after this (extrapolate)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "gpu_report.json"))
    ap.add_argument("--allow-cpu", action="store_true", help="run without a GPU (only to check the script)")
    ap.add_argument("--smoke", action="store_true", help="tiny shapes (quick preset, 4 folds, 2 steps)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731

    import jax

    backend = jax.default_backend()
    if backend != "gpu" and not a.allow_cpu:
        print(
            f"benchmarks gpu: no GPU visible to JAX (backend {backend!r}, devices {jax.devices()}). "
            "Run it through benchmarks/gpu.sh on a machine with an NVIDIA GPU (it installs jax[cuda12]); "
            "nothing else in sonnet-jax needs a GPU.",
            file=sys.stderr,
        )
        return 2
    from sonnet_jax.models.registry import model_config
    from sonnet_jax.spec import FeatureSpec

    dev = jax.devices()[0]
    name = getattr(dev, "device_kind", str(dev))
    if a.smoke:
        from benchmarks.cases import shape_spec

        spec, mcfg = shape_spec("quick")[0], model_config("triplet-sonnet", "quick")
        a.folds, a.steps, a.batch, a.windows = min(a.folds, 4), min(a.steps, 2), min(a.batch, 32), min(a.windows, 512)
    else:
        spec, mcfg = FeatureSpec(fps=15.0), model_config("triplet-sonnet", "paper", w=a.w)
    mem = _device_memory(dev)
    if not math.isfinite(mem):
        from benchmarks.machine import available_bytes

        mem = available_bytes()
    budget = a.mem_fraction * mem
    log(
        f"[gpu] device {name} ({backend}), memory {mem / 2**30:.1f} GiB; Triplet-SoNNET w={mcfg.w:g}, "
        f"T={spec.frames}, F={spec.width}, B={a.batch}, {a.folds} folds x {a.steps} steps"
    )
    precs = ["tf32", "bf16"] if a.precision == "both" else [a.precision]
    res = {
        "device": name,
        "backend": backend,
        "jax": jax.__version__,
        "memory_bytes": mem,
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "model": _plain(asdict(mcfg)),
        "exec": _plain(asdict(gpu_configs(mcfg, a.batch)[1])),
        "frames": spec.frames,
        "features": spec.width,
        "batch": a.batch,
        "folds": a.folds,
        "steps": a.steps,
        "runs": [],
    }
    n_left = len(precs)
    for p in precs:
        deadline = t0 + a.deadline_s * (1 - (n_left - 1) / (len(precs) + 0.5))
        r = run_precision(
            p,
            folds=a.folds,
            steps=a.steps,
            batch=a.batch,
            n_windows=a.windows,
            spec=spec,
            mcfg=mcfg,
            deadline=deadline,
            mem_budget=budget,
            log=log,
            chunk=a.chunk or None,
        )
        n_left -= 1
        peak = a.peak_tflops or peak_tflops(name, p)
        r["peak_tflops"] = peak
        r["peak_fraction"] = r["tflops"] / peak if peak else None
        res["runs"].append(r)
        log(
            f"[gpu] {p}: {r['fold_windows_per_s']:,.0f} fold-windows/s, epoch of {a.folds} folds "
            f"{r['epoch_s']:.1f} s{' (extrapolated)' if r['extrapolated'] else ''}, {r['tflops']:.1f} TFLOP/s = "
            + (
                f"{100 * r['peak_fraction']:.1f} % of the {peak:g} TFLOP/s {p} dense peak"
                if peak
                else "peak unknown for this device (pass --peak-tflops)"
            )
        )
    if len(res["runs"]) == 2:
        a_, b_ = res["runs"]
        la, lb = np.asarray(a_["fold_losses"]), np.asarray(b_["fold_losses"])
        n = min(len(la), len(lb))
        ga, gb = a_["_logits"], b_["_logits"]
        rel = np.abs(la[:n] - lb[:n]) / np.maximum(np.abs(la[:n]), 1e-8)
        res["agreement"] = {
            "reference": a_["precision"],
            "other": b_["precision"],
            "max_rel_loss_diff": float(np.max(rel)),
            "decision_agreement": float(np.mean((ga >= 0) == (gb >= 0))),
            "max_abs_logit_diff": float(np.max(np.abs(ga - gb))),
        }
        g = res["agreement"]
        log(
            f"[gpu] {b_['precision']} vs {a_['precision']} after one epoch from the same init and batches: "
            f"per-fold epoch loss within {100 * g['max_rel_loss_diff']:.2f} %, decisions agree on "
            f"{100 * g['decision_agreement']:.2f} % of held-out windows (max logit diff {g['max_abs_logit_diff']:.3g})"
        )
        res["speedup"] = b_["fold_windows_per_s"] / a_["fold_windows_per_s"]
        log(f"[gpu] {b_['precision']} / {a_['precision']} throughput: {res['speedup']:.2f}x")
    for r in res["runs"]:
        r.pop("_logits", None)
    res["wall_s"] = time.perf_counter() - t0
    from benchmarks.report import jsonable

    Path(a.out).write_text(json.dumps(jsonable(res), indent=2))
    log(f"[gpu] total {res['wall_s']:.0f} s; wrote {a.out}")
    return 0
