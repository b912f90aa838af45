"""Robot-side latency: one window, one thread, each model at paper size, numpy and ONNX Runtime side by side.

    python -m benchmarks latency [--ticks 20] [--models couplet-sonnet,...] [--json latency.json]

For each of the four models at the paper's size (w = 2, gamma = 100, TCN 50 filters; 15 fps,
T = 90 frames x F = 173 features per diner), with random weights (latency does not depend on
their values), one bundle is written with its ONNX graph (``write_bundle(..., onnx=True)``), then
one window (B = 1) is predicted, in one run and one thread:

- ``numpy, per tap``: the numpy runtime as it was before im2col (one strided matmul per kernel
  tap, BN and ReLU on fresh arrays), kept here as the baseline (``conv2d_per_tap``);
- ``numpy``: the runtime's numpy backend (``Predictor(backend="numpy")``: im2col by row chunks);
- ``onnxruntime``: ``Predictor(backend="onnx", threads=1)`` (intra-op threads 1, sequential);
- ``tick (onnxruntime)``: a whole streaming decision (``StreamingPredictor``: window from the
  pushed frames, cleaning, bite features, prediction) with the onnxruntime backend.

numpy's BLAS is held to one thread with threadpoolctl (``threadpool_limits(1)``) and ONNX Runtime
runs its one intra-op thread on the calling thread, so all the work of a call is on the calling
thread: each call is timed by that thread's CPU time (``time.thread_time``), which is what the
call costs on a core of its own even when other processes share the machine, and by wall time
(``wall_ms``, which on a loaded machine includes the time spent waiting for a core). Each figure
is the median of ``--ticks`` calls after two warm-up calls, the variants timed round-robin.
GFLOP per window: the convolutions' and dense layers' multiply-adds x 2, counted from the shapes
while the numpy forward runs. Share of peak: GFLOP/s over the single-thread fp32 matmul peak
measured in the same run the same way (numpy 2048 x 2048, best of 5, one thread, CPU time).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from sonnet_jax.arch import BN_EPS

MODELS = ("couplet-sonnet", "triplet-sonnet", "couplet-tcn", "triplet-tcn")
VARIANTS = ("numpy, per tap", "numpy", "onnxruntime", "tick (onnxruntime)")
GOAL_MS = 100.0


@contextmanager
def one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        yield "OPENBLAS_NUM_THREADS=" + os.environ.get("OPENBLAS_NUM_THREADS", "unset")
        return
    with threadpool_limits(1):
        yield "threadpoolctl threadpool_limits(1)"


def single_thread_peak(n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of one fp32 n x n matmul in numpy on one BLAS thread (best of reps)."""
    a = np.random.default_rng(0).standard_normal((n, n)).astype(np.float32)
    with one_blas_thread():
        a @ a
        best = min(_time(lambda: a @ a)[1] for _ in range(reps))
    return 2 * n**3 / best / 1e9


def _time(fn) -> tuple[float, float]:
    """(wall seconds, this thread's CPU seconds) of one call."""
    t, c = time.perf_counter(), time.thread_time()
    fn()
    return time.perf_counter() - t, time.thread_time() - c


# ------------------------------------------------------------------------------ the per-tap baseline


def conv2d_per_tap(x, kernel, bias=None, *, stride=(1, 1), padding="same", dilation=(1, 1), relu=False, affine=None):
    """The numpy runtime's convolution before im2col: one strided matmul per kernel tap; ReLU and BN
    (``affine``) as separate passes on fresh arrays, as the runtime ran them then."""
    from sonnet_jax.arch import conv_axis

    stride = (stride, stride) if isinstance(stride, int) else stride
    dilation = (dilation, dilation) if isinstance(dilation, int) else dilation
    _, H, W, _ = x.shape
    kh, kw, _, _ = kernel.shape
    (sh, sw), (dh, dw) = stride, dilation
    (ho, ph), (wo, pw) = conv_axis(H, kh, sh, padding, dh), conv_axis(W, kw, sw, padding, dw)
    if ph != (0, 0) or pw != (0, 0):
        x = np.pad(x, ((0, 0), ph, pw, (0, 0)))
    y = None
    for i in range(kh):
        for j in range(kw):
            tap = x[:, i * dh : i * dh + sh * (ho - 1) + 1 : sh, j * dw : j * dw + sw * (wo - 1) + 1 : sw, :]
            t = tap @ kernel[i, j]
            y = t if y is None else y + t
    y = y if bias is None else y + bias
    if relu:
        y = np.maximum(y, 0)
    if affine is not None:
        y = y * affine[0] + affine[1]
    return y


def _bn_fresh(x, p, s, eps=BN_EPS, inplace=False):
    inv = (1.0 / np.sqrt(s["var"] + eps)) * p["scale"]
    return x * inv + (p["bias"] - s["mean"] * inv)


def _relu_fresh(x, inplace=False):
    return np.maximum(x, 0)


@contextmanager
def per_tap_runtime():
    """The runtime's numpy forward with the old layers (per-tap conv, fresh BN/ReLU arrays)."""
    from sonnet_jax.runtime import models

    saved = models.conv2d, models.batchnorm, models.relu
    models.conv2d, models.batchnorm, models.relu = conv2d_per_tap, _bn_fresh, _relu_fresh
    try:
        yield
    finally:
        models.conv2d, models.batchnorm, models.relu = saved


@contextmanager
def count_flops(counter: list):
    """Adds 2 x multiply-adds of every conv, causal conv and dense layer of the numpy forward to counter[0]."""
    from sonnet_jax.runtime import models

    saved = models.conv2d, models.dense, models._causal_conv1d

    def conv(x, k, b=None, **kw):
        y = saved[0](x, k, b, **kw)  # (the epilogue's elementwise work is not counted)
        counter[0] += 2.0 * np.prod(y.shape[:3]) * np.prod(k.shape[:3]) * k.shape[3]
        return y

    def dense(x, p):
        counter[0] += 2.0 * x.shape[0] * p["kernel"].shape[0] * p["kernel"].shape[1]
        return saved[1](x, p)

    def causal(x, q, d):
        k = q["kernel"]
        counter[0] += 2.0 * x.shape[0] * x.shape[1] * np.prod(k.shape)
        if k.shape[2] != k.shape[3]:  # a block's first conv with Cin != filters: its 1x1 residual match conv too
            counter[0] += 2.0 * x.shape[0] * x.shape[1] * k.shape[2] * k.shape[3]
        return saved[2](x, q, d)

    models.conv2d, models.dense, models._causal_conv1d = conv, dense, causal
    try:
        yield
    finally:
        models.conv2d, models.dense, models._causal_conv1d = saved


# ------------------------------------------------------------------------------ bundles


def paper_bundle(name: str, folder: Path, onnx: bool):
    """A paper-size bundle of `name` with random weights (and its ONNX graph when asked)."""
    import jax

    from sonnet_jax.deploy.export import ModelParts, write_bundle
    from sonnet_jax.models.registry import get_model, model_config
    from sonnet_jax.ops.conv import ConvSpec
    from sonnet_jax.runtime import load_bundle
    from sonnet_jax.spec import FeatureSpec

    spec = FeatureSpec()  # 15 fps, 90 frames, all 173 features
    cfg = model_config(name, "paper")
    v = jax.tree_util.tree_map(np.asarray, get_model(name).init(jax.random.PRNGKey(0), cfg, spec, conv=ConvSpec("lax")))
    rng = np.random.default_rng(0)
    stats = {
        k: {
            "mean": rng.normal(0, 0.1, s["mean"].shape).astype(np.float32),
            "var": rng.uniform(0.5, 2.0, s["var"].shape).astype(np.float32),
        }
        for k, s in v["batch_stats"].items()
    }
    scaled = "tcn" in name
    shape = (3, spec.width)
    lo = rng.uniform(-10, 0, shape).astype(np.float32) if scaled else np.zeros(shape, np.float32)
    hi = rng.uniform(100, 500, shape).astype(np.float32) if scaled else np.ones(shape, np.float32)
    parts = ModelParts(
        name,
        cfg,
        spec,
        {"params": v["params"], "batch_stats": stats},
        lo,
        hi,
        scaled,
        {"note": "random weights for the latency benchmark"},
    )
    folder.mkdir(parents=True, exist_ok=True)
    write_bundle(folder, parts, onnx=onnx)
    return load_bundle(folder)


def _window(b, seed=0):
    rng = np.random.default_rng(seed)
    x = [np.abs(rng.normal(150, 60, (1, b.inputs.frames, b.inputs.width))).astype(np.float32) for _ in range(3)]
    return x + [np.array([[12.0, 4.0]], np.float32)]


def _stream(b, backend):
    from sonnet_jax.runtime import StreamingPredictor

    sp = StreamingPredictor(b, start_time=0.0, backend=backend, threads=1)
    rng = np.random.default_rng(1)
    fr = np.abs(rng.normal(150, 60, (3, 15 * 13, 173))).astype(np.float32)
    for k in range(fr.shape[1] - 1):  # 13 s of 15 fps frames: the tick at 12 s decides on them
        sp.push_frames(k / 15.0, fr[0, k], fr[1, k], fr[2, k])
    return lambda: sp._decide(12.0, False)


def run_latency(models=MODELS, ticks: int = 20, log=print) -> dict:
    """The latency table (module doc) as a dict: {"rows": [...], "peak_gflops", "threads", ...}."""
    import importlib.util

    from sonnet_jax.runtime import Predictor, onnxruntime_available

    have_onnx = onnxruntime_available() and all(importlib.util.find_spec(m) for m in ("jax2onnx", "onnx"))
    res = {
        "ticks": int(ticks),
        "machine": {"cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count()},
        "onnx": have_onnx,
        "rows": [],
        "goal_ms": GOAL_MS,
    }
    if have_onnx:
        import onnxruntime

        res["onnxruntime"] = onnxruntime.__version__
    res["peak_gflops"] = single_thread_peak()
    res["loadavg_start"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    log(f"[latency] single-thread fp32 matmul peak {res['peak_gflops']:.1f} GFLOP/s")
    with tempfile.TemporaryDirectory() as tmp, one_blas_thread() as how:
        res["threads"] = f"numpy: {how}; onnxruntime: intra_op_num_threads=1, inter_op 1, sequential"
        for name in models:
            b = paper_bundle(name, Path(tmp) / name, onnx=have_onnx)
            x = _window(b)
            pn = Predictor(b, backend="numpy")
            calls = {"numpy": lambda pn=pn, x=x: pn.predict_proba(*x)}

            def per_tap(pn=pn, x=x):
                with per_tap_runtime():
                    return pn.predict_proba(*x)

            calls["numpy, per tap"] = per_tap
            if have_onnx:
                po = Predictor(b, backend="onnx", threads=1)
                calls["onnxruntime"] = lambda po=po, x=x: po.predict_proba(*x)
                calls["tick (onnxruntime)"] = _stream(b, "onnx")
            counter = [0.0]
            with count_flops(counter):
                z_now = pn.logits(*x)
            with per_tap_runtime():
                z_tap = pn.logits(*x)

            def rel(z, ref=z_now):
                return float((abs(z - ref) / (1.0 + abs(ref))).max())

            agree = {"per tap vs numpy (relative logit)": rel(z_tap)}
            if have_onnx:
                agree["onnxruntime vs numpy (relative logit)"] = rel(po.logits(*x))
            for f in calls.values():  # warm-up
                f()
                f()
            times = {k: [] for k in calls}
            for _ in range(ticks):
                for k, f in calls.items():
                    times[k].append(_time(f))
            row = {"model": name, "gflop": counter[0] / 1e9, "agree": agree}
            for k in VARIANTS:
                if k in times:
                    ms = 1000.0 * float(np.median([c for _, c in times[k]]))
                    row[k] = {
                        "ms": ms,
                        "wall_ms": 1000.0 * float(np.median([w for w, _ in times[k]])),
                        "gflops": counter[0] / 1e9 / (ms / 1000.0),
                        "peak_share": counter[0] / 1e9 / (ms / 1000.0) / res["peak_gflops"],
                    }
            row["numpy_speedup"] = row["numpy, per tap"]["ms"] / row["numpy"]["ms"]
            if have_onnx:
                row["onnx_vs_per_tap"] = row["numpy, per tap"]["ms"] / row["onnxruntime"]["ms"]
            res["rows"].append(row)
            log(f"[latency] {name}: " + ", ".join(f"{k} {row[k]['ms']:.1f} ms" for k in VARIANTS if k in row))
    res["loadavg_end"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return res


def render(res: dict) -> str:
    """Markdown: one row per model, the backends side by side."""

    def cell(row, k):
        if k not in row:
            return "not measured" + ("" if res["onnx"] else " (onnx extra not installed)")
        v = row[k]
        return f"{v['ms']:.1f} ms ({100 * v['peak_share']:.0f} %)"

    L = [
        "| model | GFLOP / window | " + " | ".join(VARIANTS) + " | numpy im2col vs per tap |",
        "|---|---:|" + "---:|" * len(VARIANTS) + "---:|",
    ]
    for r in res["rows"]:
        L.append(
            f"| {r['model']} | {r['gflop']:.2f} | "
            + " | ".join(cell(r, k) for k in VARIANTS)
            + f" | {r['numpy_speedup']:.2f}x |"
        )
    load = (
        ""
        if res.get("loadavg_start") is None
        else f" Load average {res['loadavg_start']:.1f} at the start, {res.get('loadavg_end') or 0:.1f} at the end."
    )
    L += [
        "",
        f"One window (B = 1), paper size (w = 2, 15 fps, 90 x 173), one thread ({res['threads']}); the "
        f"calling thread's CPU time per call, median of {res['ticks']} calls, variants timed round-robin "
        f"(wall-clock medians in the JSON). In brackets: share of the single-thread fp32 matmul peak measured "
        f"in the same run ({res['peak_gflops']:.1f} GFLOP/s). Goal: Couplet-SoNNET under "
        f"{res['goal_ms']:.0f} ms with ONNX Runtime.{load}",
    ]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks latency", description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=20, help="timed calls per variant (median reported)")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args(argv)
    res = run_latency([m for m in a.models.split(",") if m], ticks=a.ticks)
    print(render(res))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0
