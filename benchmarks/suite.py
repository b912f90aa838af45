"""The benchmark suite: how fast a LOSO sweep trains, against the sequential strategy, Keras and the roofline.

    python -m benchmarks run --size ci      # a few minutes on 2 cores (CI)
    python -m benchmarks run --size full    # the complete set (a bigger box, or patience)

Writes ``benchmarks/report.md`` and ``benchmarks/report.json`` (the same figures). Every figure
is measured in this process, in this run; none is pasted from elsewhere. Each timing is the
median of repeated calls after a warm-up call.

Sections
- ``roofline``: fp32 2048 x 2048 matmul GFLOP/s of this machine (benchmarks/bench_models.py).
- ``loso``: one LOSO epoch call (``Engine.run_epoch``: S steps for K fold slots, with the trainer's
  epoch driver, ``TrainConfig.epoch_driver``; some cases force the other driver side by side) on
  synthetic random windows of the right shape, per neural model, for the vmapped strategy at
  several K and for the sequential strategy (one fold's epoch; K folds take K such calls, so its
  fold-windows/s does not depend on K). Records compile seconds, XLA's planned temp bytes of the
  program, the process peak RSS during the case, and GFLOP/s from XLA's cost analysis (see
  ``_flops_per_step``).
- ``keras``: the same architecture in Keras 3 on TensorFlow (benchmarks/keras_ref.py), one
  fold's epoch with ``model.fit`` as the reference trained (folds one after another). Optional:
  skipped, and said so in the report, when Keras/TensorFlow/keras-tcn are not installed.
- ``demo``: end-to-end wall time of the demo (``sonnet_jax.demo.run_demo``): the tiny preset at
  ``--size ci`` (labelled as such), the quick preset at ``--size full``.
- ``latency``: the robot-side decision latency, one window on one thread, each model at paper size,
  numpy and ONNX Runtime side by side (benchmarks/bench_latency.py; not at ``--size smoke``).

A time budget (``--budget-s``) guards CI: once it is spent the remaining cases are skipped and
listed as skipped (slowness never fails the run; only a crash does).
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import platform
import resource
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

NEURAL = ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn")
DEMO_MODELS = ("always-feed", "svm", "triplet-tcn", "couplet-tcn", "triplet-sonnet", "couplet-sonnet")  # the CLI's

# shapes = a project preset (model preset, window fps and dropped groups, batch size: sonnet_jax.train.config)
# plus how many synthetic windows to hold
SHAPES = {
    "tiny": {"preset": "tiny", "windows": 96},
    "quick": {"preset": "quick", "windows": 1024},
    "paper": {"preset": "paper", "windows": 768},
    # the paper-size SoNNET step inside the trainer's epoch, at a batch this box runs in seconds
    "paper-b8": {"preset": "paper", "windows": 256, "batch": 8},
}


def shape_spec(shapes: str):
    """(FeatureSpec, batch size) of a shapes key, from the project's own presets."""
    from sonnet_jax.spec import FeatureSpec
    from sonnet_jax.train.config import DATA_PRESETS, TRAIN_PRESETS

    preset = SHAPES[shapes]["preset"]
    dp = DATA_PRESETS[preset]
    return (FeatureSpec.from_drop(tuple(dp.get("drop", ())), fps=dp["fps"]),
            SHAPES[shapes].get("batch", TRAIN_PRESETS[preset].batch_size))


def shapes_text() -> str:
    from sonnet_jax.models.registry import model_preset
    parts = []
    for k, v in SHAPES.items():
        spec, B = shape_spec(k)
        sm, tm = model_preset("triplet-sonnet", v["preset"]), model_preset("triplet-tcn", v["preset"])
        parts.append(f"{k} = T={spec.frames} frames ({spec.fps:g} fps), F={spec.width} features per diner, B={B}, "
                     f"SoNNET w={sm.w:g}, TCN {tm.tcn_filters} filters")
    return "; ".join(parts)


@dataclass(frozen=True)
class Case:
    model: str
    shapes: str      # key of SHAPES
    strategy: str    # "vmap" | "sequential"
    folds: int       # K fold slots in one call (sequential: 1)
    steps: int       # S optimizer steps per epoch call
    reps: int        # timed calls after the warm-up call
    compile_only: bool = False  # compile, memory and flops only (too slow to run at this size)
    driver: str = "auto"         # the trainer's TrainConfig.epoch_driver: "auto" (its default) | "scan" | "loop"

    @property
    def label(self) -> str:
        k = f"K={self.folds}" if self.strategy == "vmap" else "1 fold"
        d = f", {self.driver} driver" if self.driver != "auto" else ""
        return f"{self.model} {self.shapes} {self.strategy} {k}{d}" + (" (compile only)" if self.compile_only else "")


@dataclass(frozen=True)
class KerasCase:
    model: str
    shapes: str
    steps: int
    reps: int


def _loso_cases(models, shapes, ks, steps, reps):
    out = []
    for m in models:
        out.append(Case(m, shapes, "sequential", 1, steps, reps))
        out += [Case(m, shapes, "vmap", k, steps, reps) for k in ks]
    return out


def auto_driver() -> str:
    """The epoch driver the trainer picks by default on this backend (Engine.epoch_driver for "auto")."""
    from types import SimpleNamespace

    from sonnet_jax.train.config import TrainConfig
    from sonnet_jax.train.engine import Engine
    return Engine.epoch_driver.fget(SimpleNamespace(tcfg=TrainConfig()))


def other_driver() -> str:
    return "scan" if auto_driver() == "loop" else "loop"


SIZES = ("smoke", "ci", "full")


def size_plan(size: str) -> dict:
    """The cases of a suite size, in the order they run (most important first)."""
    if size == "ci":
        # 2-core box: compile dominates and paper-size steps take seconds to minutes, so: few
        # steps, the K curve for the cheap model only, each expensive case after the cheap ones (the
        # time budget skips from the end), paper shapes for the TCN (one step), and a compile-only look
        # (memory, flops) at the paper-size SoNNET, one step of which takes minutes here
        # steps: a whole quick epoch (~29 steps per fold) for the cheap TCNs, 4 for the SoNNETs
        alt = other_driver()

        def q(m, st, k, d="auto", reps=3):
            return Case(m, "quick", st, k, 29 if "tcn" in m else 4, reps, driver=d)
        order = [q("triplet-tcn", "sequential", 1), q("triplet-tcn", "sequential", 1, alt),
                 q("triplet-tcn", "vmap", 1), q("triplet-tcn", "vmap", 4), q("triplet-tcn", "vmap", 8),
                 q("triplet-tcn", "vmap", 8, alt),
                 KerasCase("triplet-tcn", "quick", 29, 3),
                 q("triplet-sonnet", "sequential", 1), q("triplet-sonnet", "sequential", 1, alt),
                 KerasCase("triplet-sonnet", "quick", 4, 3),
                 ("demo", "tiny", ("always-feed", "svm", "triplet-tcn", "triplet-sonnet")),
                 Case("triplet-tcn", "paper", "sequential", 1, 1, 2),
                 Case("triplet-tcn", "paper", "sequential", 1, 1, 2, driver=alt),
                 KerasCase("triplet-tcn", "paper", 2, 2),
                 q("couplet-tcn", "sequential", 1), q("couplet-tcn", "vmap", 8),
                 q("triplet-sonnet", "vmap", 8, reps=2), q("triplet-sonnet", "vmap", 4, reps=2),
                 q("couplet-sonnet", "sequential", 1),
                 Case("triplet-tcn", "paper", "vmap", 4, 1, 1),
                 Case("triplet-sonnet", "paper", "sequential", 1, 1, 0, compile_only=True),
                 Case("triplet-sonnet", "paper-b8", "sequential", 1, 2, 1),
                 Case("triplet-sonnet", "paper-b8", "vmap", 2, 2, 1)]
        return {"order": order, "budget_s": 420.0}
    if size == "smoke":
        # seconds, for the test suite: every code path of the suite at the tiny preset
        order = [Case("triplet-tcn", "tiny", "sequential", 1, 2, 1), Case("triplet-tcn", "tiny", "vmap", 2, 2, 1),
                 Case("couplet-sonnet", "tiny", "sequential", 1, 1, 1), Case("couplet-sonnet", "tiny", "vmap", 2, 1, 1),
                 Case("couplet-sonnet", "tiny", "sequential", 1, 1, 0, compile_only=True)]
        return {"order": order, "budget_s": 300.0}
    if size == "full":
        alt = other_driver()
        order = []
        for m in NEURAL:
            order += _loso_cases((m,), "quick", (1, 4, 8, 30), 8, 3)
            order += [Case(m, "quick", st, k, 8, 3, driver=alt) for st, k in (("sequential", 1), ("vmap", 8))]
            order.append(KerasCase(m, "quick", 16, 3))
        order.append(("demo", "quick", DEMO_MODELS))
        for m in ("triplet-tcn", "couplet-tcn"):
            order += _loso_cases((m,), "paper", (1, 4, 8, 30), 2, 2)
            order += [Case(m, "paper", "sequential", 1, 2, 2, driver=alt), KerasCase(m, "paper", 4, 2)]
        for m in ("triplet-sonnet", "couplet-sonnet"):
            order += _loso_cases((m,), "paper", (1, 4, 8, 30), 1, 1)
            order += [Case(m, "paper", "sequential", 1, 1, 1, driver=alt), KerasCase(m, "paper", 1, 1)]
        return {"order": order, "budget_s": 6 * 3600.0}
    raise ValueError(f"unknown size {size!r}; choose from {SIZES}")


# ------------------------------------------------------------------------------ machine helpers

def available_bytes() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float("inf")


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux: clear_refs 5); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_bytes() -> float:
    """VmHWM (peak resident set since the last reset) or, without /proc, ru_maxrss (since start)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024.0
    except OSError:
        pass
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(r if sys.platform == "darwin" else r * 1024)


def machine_info() -> dict:
    import jax
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        n_aff = len(os.sched_getaffinity(0))
    except AttributeError:
        n_aff = os.cpu_count()
    return {"platform": platform.platform(), "cpu": cpu, "cpus": os.cpu_count(), "cpus_usable": n_aff,
            "python": sys.version.split()[0], "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "mem_total_gib": _mem_total_gib(),
            "conv_impl_auto": _conv_auto(), "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
            "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def _conv_auto() -> str:
    try:
        import jax

        from sonnet_jax.ops import onednn
        from sonnet_jax.ops.conv import WIDE_CHANNELS, resolve_impl
        if resolve_impl("auto") == "onednn":
            return f"onednn (oneDNN {onednn.version()}) for every conv"
        why = f" (oneDNN unavailable: {onednn.unavailable_reason()})" if jax.default_backend() == "cpu" else ""
        return (f"{resolve_impl('auto')}; {resolve_impl('auto', (3, 3, WIDE_CHANNELS, WIDE_CHANNELS))} for 2-D "
                f"kernels with >= {WIDE_CHANNELS} channels in and out{why}")
    except Exception:  # noqa: BLE001
        return "?"


def _mem_total_gib() -> float:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return float("nan")


# ------------------------------------------------------------------------------ JAX LOSO epochs

class _Data:
    """Synthetic random windows of one shape, shared by every case of that shape."""

    def __init__(self, shapes: str, seed: int = 0):
        self.spec, self.batch = shape_spec(shapes)
        n = SHAPES[shapes]["windows"]
        rng = np.random.default_rng(seed)
        self.x = rng.normal(size=(n, 3, self.spec.frames, self.spec.width)).astype(np.float32)
        self.bite = rng.uniform(0, 3, size=(n, 2)).astype(np.float32)
        self.y = (rng.uniform(size=n) < 0.4).astype(np.int32)
        self.rng = rng


def _epoch_compiled(engine):
    """The compiled program of one epoch call: the whole-epoch scan, or the per-step program of the loop driver."""
    name = "epoch" if engine.epoch_driver == "scan" else "step"
    return next(v for k, v in engine._cache.items() if k[0] == name)  # noqa: SLF001 (benchmark introspection)


def _flops_per_step(compiled) -> float:
    """XLA cost-analysis flops of one step of all K slots: the loop driver's step program, or the scan
    driver's epoch program, whose while-loop body XLA's HLO cost analysis counts once (it does not
    multiply by the trip count; checked: S = 4 and S = 8 report the same count)."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _xla_miscounts(mcfg, params) -> bool:
    """True when some conv of the model may resolve to an impl whose flops XLA's cost analysis does
    not see: "onednn" (custom calls count as 0) or "lax_dw" (its blocked kernel gradient is a
    lax.scan, counted once). The kernel shape does not carry the stride, so a strided wide conv
    counts too: at worst one extra compile of the lax program for the recount."""
    import jax

    from sonnet_jax.ops.conv import resolve_impl
    kernels = [leaf for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
               if getattr(path[-1], "key", None) == "kernel" and getattr(leaf, "ndim", 0) == 4]
    return any(resolve_impl(mcfg.conv_impl, k.shape) in ("lax_dw", "onednn") for k in kernels)


def make_engine(case: Case, data: _Data, conv_impl: str | None = None):
    from sonnet_jax.models.registry import get_model, model_preset
    from sonnet_jax.train.config import train_preset
    from sonnet_jax.train.engine import Engine, uses_scaling

    preset = SHAPES[case.shapes]["preset"]
    mcfg = model_preset(case.model, preset, **({"conv_impl": conv_impl} if conv_impl else {}))
    tcfg = train_preset(preset, strategy=case.strategy, batch_size=data.batch, epoch_driver=case.driver)
    return Engine(get_model(case.model), mcfg, data.spec, tcfg, data.x, data.bite, data.y,
                  scale=uses_scaling(case.model, tcfg)), mcfg


def _reps(case_reps: int, t_warm: float, deadline: float | None) -> int:
    """Timed calls after the warm-up: as planned, but no more than the time budget leaves room for
    (0: the warm-up call is the only timing; the result says so)."""
    if deadline is None:
        return max(1, case_reps)
    return max(0, min(case_reps, int((deadline - time.perf_counter()) / max(t_warm, 1e-9))))


def _load() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def run_epoch_case(case: Case, data: _Data, *, per_fold_bytes: float | None = None, mem_budget: float | None = None,
                deadline: float | None = None, partner=None):
    """Compile and time one epoch call of `case` (K folds in chunks that fit memory) -> (result, call):
    call() times one more epoch call (None when nothing ran).

    partner: the call of this case's sequential twin (same model, shapes, driver); each timed call
    is then followed by one partner call, and the result gets ``paired_seq_call_s``: the twin timed
    right next to this case, round by round, so that the vmap/sequential ratio sees the same load."""
    import jax
    import jax.numpy as jnp


    tmap = jax.tree_util.tree_map
    K = case.folds if case.strategy == "vmap" else 1
    S, B, N = case.steps, data.batch, data.x.shape[0]
    budget = mem_budget if mem_budget is not None else 0.6 * available_bytes()
    chunk = K
    if per_fold_bytes and per_fold_bytes * K > budget:
        chunk = max(1, int(budget // per_fold_bytes))
    out = {"case": asdict(case), "label": case.label, "chunk": chunk, "n_chunks": math.ceil(K / chunk),
           "batch": B, "frames": data.spec.frames, "features": data.spec.width}
    reset_peak_rss()
    rss0 = peak_rss_bytes()
    engine, mcfg = make_engine(case, data)
    out["driver"] = engine.epoch_driver
    from sonnet_jax.models.registry import param_count
    one = engine.init_fold(0)
    out["params"] = param_count(one)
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
        st = tmap(lambda a: a[:chunk], st)
        sc = tuple(a[:chunk] for a in sc)
        idx, active, fold_ids, epochs = idx[:, :chunk], active[:, :chunk], fold_ids[:chunk], epochs[:chunk]
    out["compile_s"] = engine.compile_seconds
    out["xla_epoch_bytes"] = mem  # temp bytes + 3 x the train state (Engine.epoch_memory_bytes)
    if mem > budget and not case.compile_only:
        out["error"] = f"skipped: XLA plans {mem / 2**30:.1f} GiB for one fold, {budget / 2**30:.1f} GiB allowed"
        return out, None
    flops = _flops_per_step(_epoch_compiled(engine))
    if _xla_miscounts(mcfg, one["params"]):
        # count the same arithmetic on the plain lax.conv program (compiled, not run)
        with warnings.catch_warnings():  # compiled only: the scan-speed warning does not apply
            warnings.simplefilter("ignore", RuntimeWarning)
            ref, _ = make_engine(case, data, conv_impl="lax")
        ref.epoch_memory_bytes(chunk, S)
        flops = _flops_per_step(_epoch_compiled(ref))
        out["flops_note"] = "flops counted on the conv_impl='lax' program (same arithmetic)"
    out["xla_gflop_per_step"] = flops / 1e9
    if case.compile_only:
        out["peak_rss_bytes"] = peak_rss_bytes()
        if mem > budget:
            out["memory_note"] = (f"XLA plans {mem / 2**30:.1f} GiB for one fold: more than the "
                                  f"{budget / 2**30:.1f} GiB a run may use here")
        return out, None

    def call():
        t = time.perf_counter()
        _, loss = engine.run_epoch(st, sc, idx, active, fold_ids, epochs)
        loss = jax.block_until_ready(loss)
        return time.perf_counter() - t, loss

    t_warm, loss = call()
    times, paired = [], []
    t_partner = partner()[0] if partner is not None else 0.0  # its warm call: the twin ran long ago
    for _ in range(_reps(case.reps, t_warm + t_partner, deadline)):
        times.append(call()[0])
        if partner is not None:
            paired.append(partner()[0])
    if paired:
        out["paired_seq_call_s"] = paired
    out["warmup_only"] = not times
    t_call = float(np.median(times or [t_warm]))
    t_epoch = t_call * out["n_chunks"]  # K folds = ceil(K / chunk) calls of the chunk
    out.update(warmup_s=t_warm, call_s=times, call_median_s=t_call, epoch_s=t_epoch,
               fold_windows_per_s=K * S * B / t_epoch, loss_finite=bool(np.all(np.isfinite(np.asarray(loss)))),
               peak_rss_bytes=peak_rss_bytes(), rss_before_bytes=rss0)
    return out, call


# ------------------------------------------------------------------------------ Keras reference

def keras_status() -> dict:
    """Which optional Keras parts are importable (without importing TensorFlow twice)."""
    st = {}
    for mod in ("tensorflow", "keras", "tcn"):
        try:
            m = __import__(mod)
            st[mod] = getattr(m, "__version__", "installed")
        except Exception as e:  # noqa: BLE001 - any import failure means "missing"
            st[mod] = None
            st[f"{mod}_error"] = f"{type(e).__name__}: {e}"[:200]
    return st


def run_keras_case(kc: KerasCase, data: _Data, deadline: float | None = None) -> dict:
    """One fold's epoch of S steps with keras `fit` (the reference's way), median of reps after a warm-up fit."""
    os.environ.setdefault("KERAS_BACKEND", "tensorflow")
    from benchmarks import keras_ref
    import keras
    from sonnet_jax.models.registry import model_preset

    preset = SHAPES[kc.shapes]["preset"]
    cfg = model_preset(kc.model, preset)
    triplet = kc.model.startswith("triplet")
    B, S = data.batch, kc.steps
    rng = np.random.default_rng(1)
    idx = rng.integers(0, data.x.shape[0], size=S * B)
    xb = data.x[idx]
    batch = {"target": xb[:, 0], "left": xb[:, 1], "right": xb[:, 2], "bite": data.bite[idx]}
    y = data.y[idx].astype(np.float32)[:, None]
    reset_peak_rss()
    t0 = time.perf_counter()
    if "sonnet" in kc.model:
        model = keras_ref.build_keras_sonnet(cfg, data.spec, triplet=triplet)
        xs = keras_ref.sonnet_inputs(batch, triplet=triplet, use_bite=data.spec.use_bite)
    else:
        model = keras_ref.build_keras_tcn(cfg, data.spec, triplet=triplet)
        xs = keras_ref.tcn_inputs(batch, triplet=triplet, use_bite=data.spec.use_bite)
    # the reference's Keras (2.x era) ran without XLA: jit_compile=False
    model.compile(optimizer=keras.optimizers.Adam(1e-4), loss=keras.losses.BinaryCrossentropy(from_logits=True),
                  jit_compile=False)

    def fit():
        t = time.perf_counter()
        model.fit(xs, y, batch_size=B, epochs=1, shuffle=False, verbose=0)
        return time.perf_counter() - t

    t_first = fit()
    build_s = time.perf_counter() - t0
    times = [fit() for _ in range(max(1, _reps(kc.reps, t_first, deadline)))]  # the first fit traces: never a timing
    t = float(np.median(times))
    out = {"case": asdict(kc), "label": f"{kc.model} {kc.shapes} keras3-tf sequential", "batch": B,
           "first_fit_s": t_first, "build_and_trace_s": build_s, "call_s": times, "epoch_s": t,
           "windows_per_s": S * B / t, "params": int(model.count_params()), "peak_rss_bytes": peak_rss_bytes(),
           "keras": keras.__version__}
    keras.backend.clear_session()
    return out


# ------------------------------------------------------------------------------ demo

def run_demo_case(preset: str, models=DEMO_MODELS) -> dict:
    from sonnet_jax.demo import run_demo
    with tempfile.TemporaryDirectory(prefix="sonnet-bench-demo-") as tmp:
        buf = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(buf):
            run_demo(Path(tmp), preset=preset, models=models, quiet=True)
        wall = time.perf_counter() - t0
        per_model = {}
        for m in models:
            p = Path(tmp) / m / "timings.json"
            if p.exists():
                per_model[m] = json.loads(p.read_text())
    return {"preset": preset, "models": list(models), "wall_s": wall, "per_model": per_model,
            "note": (f"tiny preset (4 sessions, at most 3 epochs), {len(models)} of the demo's {len(DEMO_MODELS)} models: "
                     "a reduced stand-in for the quick demo sweep (`--size full` runs that)"
                     if preset == "tiny" or tuple(models) != DEMO_MODELS else "the quick demo sweep (`sonnet-jax demo`)")}


# ------------------------------------------------------------------------------ the run

def run_suite(size: str = "ci", out_dir: str | os.PathLike = "benchmarks", *, budget_s: float | None = None,
              keras: bool = True, demo: bool = True, log=print) -> dict:
    plan = size_plan(size)
    budget = plan["budget_s"] if budget_s is None else float(budget_s)
    t_start = time.perf_counter()
    elapsed = lambda: time.perf_counter() - t_start  # noqa: E731

    from benchmarks.bench_models import matmul_roofline

    res = {"size": size, "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "machine": machine_info(),
           "budget_s": budget, "roofline_gflops": None, "loso": [], "keras": [], "demo": None, "skipped": [],
           "errors": [], "keras_status": None}
    log(f"[bench] size {size}, budget {budget:.0f} s, {res['machine']['cpus']} CPUs, backend {res['machine']['backend']}")
    res["roofline_gflops"] = float(np.median([matmul_roofline() for _ in range(3)]))
    log(f"[bench] matmul roofline {res['roofline_gflops']:.1f} GFLOP/s")

    datas: dict[str, _Data] = {}
    per_fold_bytes: dict[tuple, float] = {}

    seq_calls: dict[tuple, object] = {}  # (model, shapes, driver) -> one more epoch call of the sequential case
    per_step: dict[tuple, float] = {}   # (model, shapes, driver) -> seconds per fold-step measured so far
    compile_max: dict[tuple, float] = {}  # (model, shapes) -> longest compile measured so far

    def estimate(c: Case) -> float | None:
        """Seconds `c` should take (compile + warm-up + one timed call), from cases already measured."""
        t = per_step.get((c.model, c.shapes, c.driver))
        if t is None:
            return None
        K = c.folds if c.strategy == "vmap" else 1
        return compile_max.get((c.model, c.shapes), 0.0) + (0 if c.compile_only else 2 * t * K * c.steps)

    def loso(cases):
        for c in cases:
            if elapsed() > budget:
                res["skipped"].append({"label": c.label, "why": "time budget spent"})
                continue
            est = estimate(c)
            if est is not None and elapsed() + est > budget:
                res["skipped"].append({"label": c.label, "why": f"would overrun the time budget "
                                       f"(estimated {est:.0f} s from the cases measured, {budget - elapsed():.0f} s left)"})
                log(f"[bench] {c.label}: skipped (estimated {est:.0f} s, {budget - elapsed():.0f} s left)")
                continue
            data = datas.setdefault(c.shapes, _Data(c.shapes))
            try:
                load = _load()
                twin = (c.model, c.shapes, c.driver)
                r, call = run_epoch_case(c, data, per_fold_bytes=per_fold_bytes.get((c.model, c.shapes)),
                                         deadline=t_start + budget,
                                         partner=seq_calls.get(twin) if c.strategy == "vmap" else None)
                if c.strategy == "sequential" and call is not None:
                    seq_calls[twin] = call  # timed again next to each vmap case of the same model
                r["loadavg"] = load
            except Exception as e:  # noqa: BLE001 - one failing case is reported, the rest still run
                res["errors"].append({"label": c.label, "error": f"{type(e).__name__}: {e}",
                                      "traceback": traceback.format_exc()[-2000:]})
                log(f"[bench] {c.label}: ERROR {e}")
                continue
            if (c.strategy == "vmap" and c.folds == 1 and "fold_windows_per_s" in r
                    and math.isfinite(r.get("xla_epoch_bytes", float("nan")))):
                per_fold_bytes[(c.model, c.shapes)] = r["xla_epoch_bytes"]
            res["loso"].append(r)
            if "compile_s" in r:
                compile_max[(c.model, c.shapes)] = max(compile_max.get((c.model, c.shapes), 0.0), r["compile_s"])
            if "fold_windows_per_s" in r:
                K = c.folds if c.strategy == "vmap" else 1
                key = (c.model, c.shapes, c.driver)
                per_step[key] = max(per_step.get(key, 0.0), r["epoch_s"] / (K * c.steps))
                msg = (f"{r['fold_windows_per_s']:.1f} fold-windows/s, compile {r['compile_s']:.1f} s, "
                       f"call {r['call_median_s']:.2f} s (chunk {r['chunk']})")
            else:
                msg = r.get("error") or (f"compile {r['compile_s']:.1f} s, XLA {r['xla_epoch_bytes'] / 2**30:.2f} GiB, "
                                         f"{r['xla_gflop_per_step']:.1f} GFLOP/step")
            log(f"[bench] {c.label}: {msg} [{elapsed():.0f} s]")

    def keras_cases(cases):
        if not cases:
            return
        if not keras:
            res["skipped"] += [{"label": f"{k.model} {k.shapes} keras", "why": "--no-keras"} for k in cases]
            return
        if res["keras_status"] is None:
            res["keras_status"] = keras_status()
        ks = res["keras_status"]
        for k in cases:
            need = ("tensorflow", "keras") + (("tcn",) if "tcn" in k.model else ())
            missing = [m for m in need if not ks.get(m)]
            if missing:
                res["skipped"].append({"label": f"{k.model} {k.shapes} keras",
                                       "why": f"not installed: {', '.join(missing)} (pip install -e .[keras])"})
                continue
            if elapsed() > budget:
                res["skipped"].append({"label": f"{k.model} {k.shapes} keras", "why": "time budget spent"})
                continue
            data = datas.setdefault(k.shapes, _Data(k.shapes))
            try:
                load = _load()
                r = run_keras_case(k, data, deadline=t_start + budget)
                r["loadavg"] = load
            except Exception as e:  # noqa: BLE001
                res["errors"].append({"label": f"{k.model} {k.shapes} keras", "error": f"{type(e).__name__}: {e}",
                                      "traceback": traceback.format_exc()[-2000:]})
                log(f"[bench] keras {k.model} {k.shapes}: ERROR {e}")
                continue
            res["keras"].append(r)
            log(f"[bench] keras {k.model} {k.shapes}: {r['windows_per_s']:.1f} windows/s [{elapsed():.0f} s]")

    def run_demo_item(preset, models):
        if not demo:
            res["skipped"].append({"label": f"demo ({preset} preset)", "why": "--no-demo"})
        elif elapsed() > budget:
            res["skipped"].append({"label": f"demo ({preset} preset)", "why": "time budget spent"})
        else:
            try:
                res["demo"] = run_demo_case(preset, models)
                log(f"[bench] demo ({preset}): {res['demo']['wall_s']:.1f} s [{elapsed():.0f} s]")
            except Exception as e:  # noqa: BLE001
                res["errors"].append({"label": "demo", "error": f"{type(e).__name__}: {e}",
                                      "traceback": traceback.format_exc()[-2000:]})

    for item in plan["order"]:
        if isinstance(item, Case):
            loso([item])
        elif isinstance(item, KerasCase):
            keras_cases([item])
        else:
            run_demo_item(*item[1:])
    # ---- latency (benchmarks/bench_latency.py): numpy and ONNX Runtime side by side ---------------------
    res["latency"] = None
    if size == "smoke":
        res["skipped"].append({"label": "latency", "why": "not at --size smoke (paper-size models)"})
    elif elapsed() > budget:
        res["skipped"].append({"label": "latency", "why": "time budget spent"})
    else:
        try:
            from benchmarks.bench_latency import run_latency
            res["latency"] = run_latency(ticks=20 if size == "full" else 7, log=log)
        except Exception as e:  # noqa: BLE001
            res["errors"].append({"label": "latency", "error": f"{type(e).__name__}: {e}",
                                  "traceback": traceback.format_exc()[-2000:]})
    # ---- end latency -----------------------------------------------------------------------------------
    res["wall_s"] = elapsed()
    res["machine"]["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    add_derived(res)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gpu = out / "gpu_report.json"
    if gpu.exists():  # written by benchmarks/gpu.sh in its own run: shown with its own date and device
        try:
            res["gpu_report"] = json.loads(gpu.read_text())
        except ValueError:
            res["gpu_report"] = None
    (out / "report.json").write_text(json.dumps(_jsonable(res), indent=2))
    (out / "report.md").write_text(render_report(res))
    log(f"[bench] wrote {out / 'report.md'} and {out / 'report.json'} ({res['wall_s']:.0f} s)")
    return res


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


# ------------------------------------------------------------------------------ derived figures

def add_derived(res: dict) -> None:
    """Ratios (vs sequential, vs Keras), useful GFLOP/s and roofline fractions, compile growth, headline."""
    roof = res["roofline_gflops"] or float("nan")
    ok = [r for r in res["loso"] if "fold_windows_per_s" in r]
    scan = [r for r in ok if r["case"].get("driver", "auto") == "auto"]  # the trainer as it runs by default
    seq = {(r["case"]["model"], r["case"]["shapes"]): r for r in scan if r["case"]["strategy"] == "sequential"}
    ker = {(r["case"]["model"], r["case"]["shapes"]): r for r in res["keras"]}
    one = {}
    for r in ok:  # single-fold step flops: the useful work per fold and step (same for both strategies)
        key = (r["case"]["model"], r["case"]["shapes"])
        if r["case"]["strategy"] == "sequential" or (r["case"]["folds"] == 1 and key not in one):
            one[key] = r["xla_gflop_per_step"]
    for r in ok:
        c = r["case"]
        key = (c["model"], c["shapes"])
        K = c["folds"] if c["strategy"] == "vmap" else 1
        g1 = one.get(key, float("nan"))
        r["useful_gflop_per_s"] = g1 * K * c["steps"] / r["epoch_s"]
        r["roofline_fraction"] = r["useful_gflop_per_s"] / roof
        s = seq.get(key)
        paired = r.get("paired_seq_call_s")
        if paired and c["strategy"] == "vmap" and len(paired) == len(r["call_s"]):
            # the sequential twin timed right after each call: per-fold time ratio, median over rounds
            per_fold = [t * r["n_chunks"] / K for t in r["call_s"]]
            r["vs_sequential"] = float(np.median([p / v for p, v in zip(paired, per_fold)]))
            r["vs_sequential_method"] = "paired"
        else:
            r["vs_sequential"] = r["fold_windows_per_s"] / s["fold_windows_per_s"] if s else None
            r["vs_sequential_method"] = "separate runs" if s else None
        k = ker.get(key)
        r["vs_keras"] = r["fold_windows_per_s"] / k["windows_per_s"] if k else None
    for k in res["keras"]:
        g1 = one.get((k["case"]["model"], k["case"]["shapes"]), float("nan"))
        k["useful_gflop_per_s"] = g1 * k["windows_per_s"] / k["batch"]
        k["roofline_fraction"] = k["useful_gflop_per_s"] / roof

    # compile seconds against K, per (model, shapes, strategy)
    comp = []
    for key in dict.fromkeys((r["case"]["model"], r["case"]["shapes"]) for r in scan):
        rows = sorted((r for r in scan if (r["case"]["model"], r["case"]["shapes"]) == key
                       and r["case"]["strategy"] == "vmap"), key=lambda r: r["case"]["folds"])
        s = seq.get(key)
        if len(rows) >= 2:
            comp.append({"model": key[0], "shapes": key[1], "sequential_s": s["compile_s"] if s else None,
                         "by_k": {r["case"]["folds"]: r["compile_s"] for r in rows},
                         "growth": rows[-1]["compile_s"] / rows[0]["compile_s"],
                         "k_range": [rows[0]["case"]["folds"], rows[-1]["case"]["folds"]]})
    res["compile_growth"] = comp

    head = {"vs_keras": [], "vmap_vs_sequential": [], "roofline": [], "loop_vs_scan": []}
    for r in ok:
        c = r["case"]
        if c.get("driver", "auto") != "auto":
            twin = next((q for q in scan if q["case"]["model"] == c["model"] and q["case"]["shapes"] == c["shapes"]
                         and q["case"]["strategy"] == c["strategy"] and q["case"]["folds"] == c["folds"]), None)
            if twin and twin.get("driver") != r.get("driver"):
                r["vs_default_driver"] = r["fold_windows_per_s"] / twin["fold_windows_per_s"]
                head["loop_vs_scan"].append({"label": r["label"], "driver": r.get("driver"),
                                             "default": twin.get("driver"), "ratio": r["vs_default_driver"]})
    for key, s in seq.items():
        vm = [r for r in scan if (r["case"]["model"], r["case"]["shapes"]) == key and r["case"]["strategy"] == "vmap"]
        loops = [r for r in ok if (r["case"]["model"], r["case"]["shapes"]) == key
                 and r["case"].get("driver", "auto") != "auto"]
        best_trainer = max([s] + vm, key=lambda r: r["fold_windows_per_s"])
        best = max([s] + vm + loops, key=lambda r: r["fold_windows_per_s"])
        if vm:
            top = max(vm, key=lambda r: r["case"]["folds"])
            head["vmap_vs_sequential"].append({"model": key[0], "shapes": key[1], "K": top["case"]["folds"],
                                               "ratio": top["vs_sequential"],
                                               "method": top.get("vs_sequential_method")})
        k = ker.get(key)
        if k:
            head["vs_keras"].append({"model": key[0], "shapes": key[1], "best": best_trainer["label"],
                                     "ratio": best_trainer["fold_windows_per_s"] / k["windows_per_s"],
                                     "sequential_ratio": s["fold_windows_per_s"] / k["windows_per_s"],
                                     "best_any": best["label"],
                                     "best_any_ratio": best["fold_windows_per_s"] / k["windows_per_s"]})
        head["roofline"].append({"model": key[0], "shapes": key[1], "best": best["label"],
                                 "gflops": best["useful_gflop_per_s"], "fraction": best["roofline_fraction"]})
    res["headline"] = head


# ------------------------------------------------------------------------------ Markdown

def _f(v, fmt="{:.2f}", dash="-"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return dash
    return fmt.format(v)


def _mib(b):
    return _f(None if b is None else b / 2**20, "{:,.0f}")


def render_report(res: dict) -> str:
    m = res["machine"]
    roof = res["roofline_gflops"]
    L = [f"# sonnet-jax benchmark report (`--size {res['size']}`)", "",
         f"Measured {res['started']} in {_f(res.get('wall_s'), '{:.0f}')} s on {m['cpus_usable']} of "
         f"{m['cpus']} CPUs ({m['cpu']}, {_f(m['mem_total_gib'], '{:.0f}')} GiB), jax {m['jax']} "
         f"({m['backend']}), Python {m['python']}; load average at start "
         f"{_f((m.get('loadavg_start') or [None])[0], '{:.1f}')}, at end {_f((m.get('loadavg_end') or [None])[0], '{:.1f}')}; "
         f"GLIBC_TUNABLES={m.get('glibc_tunables', '')!r} (sonnet_jax/hostenv.py).",
         "Every figure below was measured in this run (medians of repeated calls after a warm-up); on a shared "
         "machine absolute times drift, so compare the ratios, which were measured side by side.", ""]
    h = res.get("headline", {})
    L += ["## Headline", ""]
    if h.get("vs_keras"):
        for x in h["vs_keras"]:
            L.append(f"- **vs Keras 3/TF, one fold after another** ({x['model']}, {x['shapes']} shapes): "
                     f"**{x['ratio']:.2f}x** the reference's fold-windows/s with the trainer (best: {x['best']}); "
                     f"sequential trainer alone {x['sequential_ratio']:.2f}x"
                     + (f"; with the other epoch driver ({x['best_any']}) {x['best_any_ratio']:.2f}x"
                        if x["best_any"] != x["best"] else "") + ".")
    else:
        L.append("- vs Keras 3/TF: **not measured** (see Missing parts).")
    for x in h.get("vmap_vs_sequential", []):
        L.append(f"- **vmap over K={x['K']} folds vs sequential** ({x['model']}, {x['shapes']}): "
                 f"**{_f(x['ratio'])}x** fold-windows/s"
                 + (" (paired: the sequential case timed right after each call, median of the per-call ratios)."
                    if x.get("method") == "paired" else "."))
    for x in h.get("loop_vs_scan", []):
        L.append(f"- **epoch driver {x['driver']} vs the default {x['default']}** ({x['label']}): "
                 f"**{_f(x['ratio'])}x** fold-windows/s (same step, same shapes).")
    for x in h.get("roofline", []):
        L.append(f"- **roofline** ({x['model']}, {x['shapes']}): {_f(x['gflops'], '{:.1f}')} GFLOP/s useful "
                 f"= **{_f(100 * x['fraction'] if x['fraction'] is not None else None, '{:.1f}')} %** of the "
                 f"{roof:.1f} GFLOP/s matmul roofline (best: {x['best']}).")
    L.append("")

    L += ["## Training throughput: one LOSO epoch call", "",
          "Synthetic random windows; one `Engine.run_epoch` call (S steps for K fold slots). "
          "Sequential = one fold's epoch call; K folds take K calls, so its fold-windows/s holds for any K. "
          "Driver = the trainer's epoch driver (`TrainConfig.epoch_driver`): scan = the whole epoch in one "
          "program, loop = the jitted step called once per batch; rows marked forced override the default "
          f"of this backend ({auto_driver()}) as a side-by-side check. vs sequential (vmap rows) = per-fold time "
          "of the sequential case with the same model, shapes and driver, which is timed again right after "
          "each of this row's calls (paired, so both see the same machine load), over this row's per-fold "
          "time, median over the calls; > 1: batching the folds is faster. "
          f"Shapes: {shapes_text()}. A quick epoch has about 29 steps per fold, a paper one about 55: S here is "
          "a few steps of it. GFLOP/s: XLA cost-analysis flops of one single-fold step x K x S / time (useful work, the "
          "same for both strategies). Memory: XLA's planned temp bytes of the epoch program plus 3x the train "
          "state (per fold chunk), and the process peak RSS during the case.", "",
          "| model | shapes | strategy | driver | K | chunk | S | s / call | fold-windows/s | vs sequential | vs Keras | "
          "compile s | XLA MiB / chunk | peak RSS MiB | GFLOP/s | % roofline |",
          "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["loso"]:
        c = r["case"]
        K = c["folds"] if c["strategy"] == "vmap" else 1
        if "fold_windows_per_s" not in r:
            note = r.get("error") or (f"compile only ({_f(r.get('xla_gflop_per_step'), '{:.0f}')} GFLOP per step"
                                      + (f"; {r['memory_note']}" if r.get("memory_note") else "") + ")"
                                      if c.get("compile_only") else "")
            L.append(f"| {c['model']} | {c['shapes']} | {c['strategy']} | {r.get('driver', c.get('driver'))}{'' if c.get('driver', 'auto') == 'auto' else ' (forced)'} | {K} | "
                     f"{r.get('chunk', '')} | {c['steps']} | {note} | | | | {_f(r.get('compile_s'), '{:.1f}')} | {_mib(r.get('xla_epoch_bytes'))} | "
                     f"{_mib(r.get('peak_rss_bytes'))} | | |")
            continue
        L.append(f"| {c['model']} | {c['shapes']} | {c['strategy']} | {r.get('driver', c.get('driver'))}{'' if c.get('driver', 'auto') == 'auto' else ' (forced)'} | {K} | "
                 f"{r['chunk']} | {c['steps']} | {r['call_median_s']:.2f} | {r['fold_windows_per_s']:.1f} | {_f(r.get('vs_sequential'), '{:.2f}x')} | "
                 f"{_f(r.get('vs_keras'), '{:.2f}x')} | {r['compile_s']:.1f} | {_mib(r['xla_epoch_bytes'])} | "
                 f"{_mib(r['peak_rss_bytes'])} | {_f(r.get('useful_gflop_per_s'), '{:.2f}')} | "
                 f"{_f(100 * r['roofline_fraction'] if r.get('roofline_fraction') is not None else None, '{:.1f}')} |")
    L.append("")

    L += ["## Compile time against the number of folds", ""]
    if res.get("compile_growth"):
        L += ["| model | shapes | sequential | vmap compile s by K | K_max / K_min |", "|---|---|---:|---|---:|"]
        for x in res["compile_growth"]:
            by = ", ".join(f"K={k}: {v:.1f}" for k, v in x["by_k"].items())
            L.append(f"| {x['model']} | {x['shapes']} | {_f(x['sequential_s'], '{:.1f}')} | {by} | {x['growth']:.2f}x |")
        L += ["", "One compile per (model, shapes, K); the sequential strategy compiles once for any number of "
              f"folds. A K_max / K_min near 1 means compile time does not grow with the folds. Conv formulation "
              f"(`conv_impl=\"auto\"` on this backend): `{m.get('conv_impl_auto', '?')}`.", ""]
    else:
        L += ["(fewer than two K measured for any model)", ""]

    L += ["## Keras 3 / TensorFlow reference (one fold after another)", ""]
    if res["keras"]:
        L += ["| model | shapes | S | B | s / epoch (fit) | windows/s | first fit s (trace) | GFLOP/s | % roofline | params |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for k in res["keras"]:
            c = k["case"]
            L.append(f"| {c['model']} | {c['shapes']} | {c['steps']} | {k['batch']} | {k['epoch_s']:.2f} | "
                     f"{k['windows_per_s']:.1f} | {k['first_fit_s']:.1f} | {_f(k.get('useful_gflop_per_s'))} | "
                     f"{_f(100 * k['roofline_fraction'] if k.get('roofline_fraction') is not None else None, '{:.1f}')} | "
                     f"{k['params']:,} |")
        L += ["", f"Keras {res['keras'][0]['keras']}, `model.fit(epochs=1)` on S x B windows, `jit_compile=False` "
              "(the reference trained without XLA); same layer sizes (benchmarks/keras_ref.py).", ""]
    else:
        L += ["Not measured (see Missing parts).", ""]

    L += ["## End-to-end demo", ""]
    d = res.get("demo")
    if d:
        L += [f"`run_demo(preset={d['preset']!r})`, models {', '.join(d['models'])}: **{d['wall_s']:.1f} s** wall "
              f"(synthetic data generation, window cache, LOSO of each model, report). {d['note']}.", "",
              "| model | compile s | train s | evaluate s | total s | fold-windows trained |", "|---|---:|---:|---:|---:|---:|"]
        for mname, t in d["per_model"].items():
            L.append(f"| {mname} | {_f(t.get('compile_seconds'), '{:.1f}')} | {_f(t.get('train_seconds'), '{:.1f}')} | "
                     f"{_f(t.get('evaluate_seconds'), '{:.1f}')} | {_f(t.get('total_seconds'), '{:.1f}')} | "
                     f"{t.get('fold_windows_trained', '-')} |")
        L.append("")
    else:
        L += ["Not run in this report.", ""]

    # ---- latency section (benchmarks/bench_latency.py) ----
    L += ["## Robot-side latency: one window, one thread (benchmarks/bench_latency.py)", ""]
    if res.get("latency"):
        from benchmarks.bench_latency import render as render_latency
        L += [render_latency(res["latency"]), ""]
    else:
        L += ["Not measured in this report (see Missing parts).", ""]
    # ---- end latency section ----

    L += ["## Machine roofline", "",
          f"fp32 2048 x 2048 matmul under jax.jit: **{_f(roof, '{:.1f}')} GFLOP/s** (median of 3 best-of-5 "
          "measurements, benchmarks/bench_models.py `matmul_roofline`).", ""]

    L += ["## Missing parts", ""]
    miss = list(res["skipped"])
    ks = res.get("keras_status")
    if ks:
        for mod in ("tensorflow", "keras", "tcn"):
            if not ks.get(mod):
                miss.insert(0, {"label": f"{mod} (optional, [keras] extra)", "why": ks.get(f"{mod}_error", "missing")})
    if not miss and not res["errors"]:
        L.append("None: every planned case ran.")
    for s in miss:
        L.append(f"- {s['label']}: {s['why']}")
    for e in res["errors"]:
        L.append(f"- ERROR {e['label']}: {e['error']}")
    L += ["", "## GPU (benchmarks/gpu.sh)", ""]
    g = res.get("gpu_report")
    if g:
        L += [f"From `benchmarks/gpu_report.json`, written by `benchmarks/gpu.sh` on {g.get('started')} on "
              f"{g.get('device')} (jax {g.get('jax')}), **not in this run**: Triplet-SoNNET w={g['model']['w']:g}, "
              f"T={g['frames']}, F={g['features']}, B={g['batch']}, {g['folds']} folds x {g['steps']} steps.", "",
              "| precision | chunk | epoch s | fold-windows/s | TFLOP/s | peak TFLOP/s | % of peak | compile s |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for r in g.get("runs", []):
            L.append(f"| {r['precision']} | {r['chunk']} | {r['epoch_s']:.1f}{' (extrapolated)' if r.get('extrapolated') else ''} | "
                     f"{r['fold_windows_per_s']:,.0f} | {r['tflops']:.1f} | {_f(r.get('peak_tflops'), '{:g}')} | "
                     f"{_f(100 * r['peak_fraction'] if r.get('peak_fraction') is not None else None, '{:.1f}')} | "
                     f"{r['compile_s']:.1f} |")
        if g.get("agreement"):
            a = g["agreement"]
            L.append(f"\n{a['other']} vs {a['reference']}: per-fold epoch loss within {100 * a['max_rel_loss_diff']:.2f} %, "
                     f"decisions agree on {100 * a['decision_agreement']:.2f} % of held-out windows.")
    else:
        L.append("Not measured: no GPU on this machine; run `bash benchmarks/gpu.sh` on one (it writes "
                 "benchmarks/gpu_report.json, which this report then shows with its own date and device).")
    L.append("")
    return "\n".join(L)
