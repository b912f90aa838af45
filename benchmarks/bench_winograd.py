"""Winograd against direct convolution: effective GFLOP/s of the SoNNET's full-resolution conv, and the
Triplet-SoNNET paper step against the reference Keras model, side by side in one process.

    python -m benchmarks.bench_winograd --conv-batch 8 --rounds 3 --w 2,1 --batch 32 --out wino.json

1. conv: one forward + backward (input and kernel gradient) of the SoNNET's full-resolution 3x3
   stride-1 "same" conv at the paper window (90 x 173, C -> C channels, C = 64 at w = 2, 32 at w = 1),
   per conv formulation (``--conv-impls``; ``winograd`` is the pure-XLA Winograd of
   benchmarks/xla_winograd.py, not a formulation of the package; ``onednn-wconv`` is oneDNN with its
   own backward-weights convolution instead of the GEMM kernel gradient,
   SONNET_JAX_ONEDNN_WGRAD=conv), interleaved round
   by round; "effective GFLOP/s" is direct convolution's FLOPs (3 x 2 x B x H x W x 9 x Cin x Cout:
   forward, input and kernel gradient) over the time, beside the fp32 matmul roofline measured in
   the same run (XLA's own matmul, not the CPU's peak: oneDNN's kernels can exceed it). The timings
   are stored as this machine's conv calibration when it has none for that shape (what
   ``sonnet-jax env --calibrate`` measures), so ``exec.conv_impl = "auto"`` uses the winner.
2. step: the Triplet-SoNNET training step (forward, backward, Adam) at T = 90, F = 173, per ``--w`` and
   ``--step-impls`` (``auto`` = what a training run picks here), beside Keras 3 / TF on the same
   architecture (benchmarks/keras_ref.py, ``jit_compile=False`` as the reference), all compiled
   first, then timed in interleaved rounds; "vs Keras" is the median over rounds of Keras' time
   over the row's time in the same round. A timed call runs ``--steps-per-call`` steps (default 4):
   one program that scans them, as the trainer's epoch driver does, and as many Keras
   ``train_on_batch`` calls; figures are per step. ``--steps-per-call 1`` times the bare step, which
   also pays for XLA allocating its temporaries afresh (page faults, kernel zeroing) every step.

A row label ``IMPL-avx512`` / ``IMPL-avx2`` (e.g. ``winograd_native-avx2``, in either part) runs IMPL with
the native Winograd kernels of that ISA (SONNET_JAX_WINOGRAD_ISA, read at each call: the same compiled
function serves both), a suffix ``-tbN`` with N tiles per block (SONNET_JAX_WINOGRAD_TB, also read at each
call; ``--tile-blocks 24,36`` adds a conv row ``winograd_native-tbN`` per N), a suffix ``-fM`` the output
tile F(M x M, 3x3) (SONNET_JAX_WINOGRAD_TILE, read when the conv is traced; ``--tiles 4,6`` adds a conv row
``winograd_native-fM`` per M, e.g. ``--step-impls winograd_native-f4`` a step row); a step row
``IMPL[-ISA]-xlabn`` keeps XLA's batch norm where the native fused batch norm + ReLU would run
(sonnet_jax/ops/bnrelu.py, SONNET_JAX_FUSED_BN=0), ``IMPL[-ISA]-bnpass`` keeps the fused batch norm's own
statistics pass where the Winograd forward would sum them (SONNET_JAX_FUSED_CONV_BN=0), ``IMPL[-ISA]-xlasum``
gives each fused batch norm one output for all its consumers, whose gradients XLA then sums (SONNET_JAX_BN_PER_USE=0),
``IMPL[-ISA]-xlabarrier`` gives the max pools XLA's optimization barrier, not the opaque one (SONNET_JAX_OPAQUE=0),
``IMPL[-ISA]-dnnconv1`` runs each branch's one-channel first conv as the impl picks (SONNET_JAX_NATIVE_CONV1=0),
``IMPL[-ISA]-nopf`` runs the native Winograd transforms without software prefetch (SONNET_JAX_WINOGRAD_PREFETCH=0),
``IMPL[-ISA]-sepbwd`` runs each native Winograd conv's
backward as two calls, one per gradient, instead of one (SONNET_JAX_WINOGRAD_FUSED_BWD=0); the rounds rotate
which row goes first.
``--profile DIR`` then runs each step row once more under ``jax.profiler`` (traces under DIR) and prints
where its time went per part of the step (benchmarks/opprofile.py: the native and oneDNN convs per pass,
batch norm, ReLU and pools, the sums, the dense layers, the optimizer update).

``--strided 2,1`` adds a third part: the input and kernel gradient of the SoNNET's strided 3x3 convs
(``conv_ar`` / ``conv_cr``: 90 x 173 x 32w -> 44 x 86 x 16w, stride 2, VALID) at ``--batch``, each pass
alone, per SONNET_JAX_ONEDNN_DGRAD / _WGRAD value (``conv``: oneDNN's kernel, ``gemm``: the per-tap
GEMMs of sonnet_jax/ops/_conv_gemm.h, ``auto``: what a run gets here), interleaved round by round;
``--first 2,1`` the same for each branch's first conv (``conv_a1``: 90 x 173 x 1 -> 32w, stride 1).

The CI benchmark suite runs a small :class:`WinogradCase` (``--size ci``: the conv part at B = 4 and
the w = 2 step at B = 8, 2 rounds) and reports it in its own section.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

HW = (90, 173)  # the paper window: T = 90 frames x F = 173 features
# Steps per timed call of the step part: the trainer runs an epoch's steps as one scanned program, whose
# temporaries are allocated once per call; a bare step allocates (and the kernel zeroes) them every step.
STEPS_PER_CALL = 4


WCONV = "onednn-wconv"  # oneDNN with its own backward-weights convolution (SONNET_JAX_ONEDNN_WGRAD=conv)


@dataclass(frozen=True)
class WinogradCase:
    """A suite case (benchmarks/suite.py): the conv part at ``conv_batch``, then the step part (per w in
    ``ws``, at ``batch``) while the suite's budget leaves room."""

    conv_batch: int = 4
    rounds: int = 2
    channels: tuple = (64, 32)
    ws: tuple = (2.0,)
    batch: int = 8
    conv_impls: tuple = ("lax", "onednn", WCONV, "winograd", "winograd_native")
    step_impls: tuple = ("onednn", "winograd_native")

    @property
    def label(self) -> str:
        return f"winograd (conv B={self.conv_batch}, step B={self.batch}, w={','.join(f'{w:g}' for w in self.ws)})"


ISA_SUFFIXES = ("avx512", "avx2")  # a label "IMPL-avx2" runs IMPL with the native Winograd kernels of that ISA
XLA_BN = "xlabn"  # a label "IMPL[-ISA]-xlabn": XLA's batch norm instead of the native fused one (SONNET_JAX_FUSED_BN=0)
BN_PASS = "bnpass"  # "IMPL[-ISA]-bnpass": the batch norm's statistics pass kept (SONNET_JAX_FUSED_CONV_BN=0)
SEP_BWD = "sepbwd"  # "IMPL[-ISA]-sepbwd": the Winograd backward as two calls (SONNET_JAX_WINOGRAD_FUSED_BWD=0)
XLA_SUM = "xlasum"  # "IMPL[-ISA]-xlasum": a shared block output's gradients summed by XLA (SONNET_JAX_BN_PER_USE=0)
XLA_BARRIER = "xlabarrier"  # "IMPL[-ISA]-xlabarrier": the pools' XLA optimization barrier (SONNET_JAX_OPAQUE=0)
DNN_CONV1 = "dnnconv1"  # "IMPL[-ISA]-dnnconv1": a branch's first conv by the conv impl (SONNET_JAX_NATIVE_CONV1=0)
DNN_STRIDED = "dnnstrided"  # "IMPL[-ISA]-dnnstrided": the strided convs on oneDNN (SONNET_JAX_NATIVE_STRIDED=0)
NO_PF = "nopf"  # "IMPL[-ISA]-nopf": the Winograd transforms without software prefetch (SONNET_JAX_WINOGRAD_PREFETCH=0)


def _impl_of(label: str) -> tuple[str, dict]:
    """(conv impl, {environment variable: value} the row runs with) of a row label: ``onednn-wconv``
    sets SONNET_JAX_ONEDNN_WGRAD=conv, a suffix ``-avx512`` / ``-avx2`` SONNET_JAX_WINOGRAD_ISA (both
    read by the library at each call, so one compiled step serves both), a last suffix ``-xlabn``
    SONNET_JAX_FUSED_BN=0 (read when the step is traced: the step keeps XLA's batch norm) or ``-bnpass``
    SONNET_JAX_FUSED_CONV_BN=0 (the fused batch norm makes its own statistics pass) or ``-xlasum``
    SONNET_JAX_BN_PER_USE=0 (one output of the fused batch norm for all its consumers) or ``-xlabarrier``
    SONNET_JAX_OPAQUE=0 (the max pools' optimization barrier, which XLA's CPU pipeline drops) or ``-dnnconv1``
    SONNET_JAX_NATIVE_CONV1=0 (a branch's one-channel first conv as the impl runs it) or ``-dnnstrided``
    SONNET_JAX_NATIVE_STRIDED=0 (the strided 3x3 convs on oneDNN's kernels, read at each call) or ``-nopf``
    SONNET_JAX_WINOGRAD_PREFETCH=0 (the Winograd transforms without software prefetch, read at each call), a
    suffix ``-sepbwd`` before it SONNET_JAX_WINOGRAD_FUSED_BWD=0 (the native Winograd backward as two calls, read
    when traced), a suffix ``-fM`` before that SONNET_JAX_WINOGRAD_TILE=M (the output tile, read when traced), a
    suffix ``-tbN`` before that SONNET_JAX_WINOGRAD_TB=N (tiles per block, read at each call)."""
    from sonnet_jax.ops.bnrelu import CONV1_ENV, FUSED_BN_ENV, FUSED_CONV_BN_ENV, PER_USE_ENV
    from sonnet_jax.ops.onednn import (
        NATIVE_STRIDED_ENV,
        WGRAD_ENV,
        WINOGRAD_FUSED_BWD_ENV,
        WINOGRAD_ISA_ENV,
        WINOGRAD_PREFETCH_ENV,
        WINOGRAD_TB_ENV,
        WINOGRAD_TILE_ENV,
    )
    from sonnet_jax.ops.opaque import OPAQUE_ENV

    if label == WCONV:
        return "onednn", {WGRAD_ENV: "conv"}
    env = {}
    switches_off = {
        XLA_BN: FUSED_BN_ENV,
        BN_PASS: FUSED_CONV_BN_ENV,
        XLA_SUM: PER_USE_ENV,
        XLA_BARRIER: OPAQUE_ENV,
        DNN_CONV1: CONV1_ENV,
        DNN_STRIDED: NATIVE_STRIDED_ENV,
        NO_PF: WINOGRAD_PREFETCH_ENV,
    }
    base, _, last = label.rpartition("-")
    if base and last in switches_off:
        env[switches_off[last]], label = "0", base
    base, _, last = label.rpartition("-")
    if base and last == SEP_BWD:
        env[WINOGRAD_FUSED_BWD_ENV], label = "0", base
    base, _, last = label.rpartition("-")
    if base and last[:1] == "f" and last[1:].isdigit():
        env[WINOGRAD_TILE_ENV], label = last[1:], base
    base, _, last = label.rpartition("-")
    if base and last.startswith("tb") and last[2:].isdigit():
        env[WINOGRAD_TB_ENV], label = last[2:], base
    base, _, isa = label.rpartition("-")
    if base and isa in ISA_SUFFIXES:
        return base, {**env, WINOGRAD_ISA_ENV: isa}
    return label, env


def _with_env(fn, env: dict):
    """``fn`` run with the environment variables ``env`` set (restored after each call)."""
    if not env:
        return fn

    def run():
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            return fn()
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v

    return run


def _unavailable(impl: str, env: dict | None = None) -> str | None:
    """Why a conv formulation cannot run on this machine with ``env`` (a row says so instead of timing
    it), or None."""
    from sonnet_jax.ops import native, onednn

    if impl == "onednn" and not native.available():
        return f"unavailable: {native.unavailable_reason()}"
    if impl == "winograd_native" or onednn.WINOGRAD_ISA_ENV in (env or {}):
        ok, why = _with_env(onednn.winograd_native_support, env or {})()
        return None if ok else f"unavailable: {why}"
    return None


def usage() -> tuple[int, float]:
    """This process's (minor page faults, CPU seconds: user + system, all threads) so far (getrusage;
    (0, 0.0) where there is no resource module)."""
    try:
        import resource
    except ImportError:
        return 0, 0.0
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_minflt, r.ru_utime + r.ru_stime


def _interleaved(fns: dict, rounds: int, settle: bool = False, faults: dict | None = None) -> dict:
    """{label: [seconds per round]} after one untimed call each; every round calls each in turn, round r
    starting at the r-th. ``settle``: each timed call right after an untimed call of the same row, so
    that it runs as in training (after a step of its own) and does not pay for what the previous row
    left behind (a step right after a Keras step pays for page faults). ``faults``: filled with
    {label: [(minor page faults, CPU seconds) of each timed call]} (the fresh pages the call touched,
    and its CPU time: on a shared machine steadier than the wall time)."""
    for f in fns.values():
        f()
    times = {k: [] for k in fns}
    keys = list(fns)
    for r in range(max(rounds, 1)):
        i = r % max(len(keys), 1)
        for k in keys[i:] + keys[:i]:
            if settle:
                fns[k]()
            (n, c), t = usage(), time.perf_counter()
            fns[k]()
            times[k].append(time.perf_counter() - t)
            if faults is not None:
                n1, c1 = usage()
                faults.setdefault(k, []).append((n1 - n, c1 - c))
    return times


def conv_part(
    roofline: float,
    batch: int = 8,
    channels=(64, 32),
    impls=("lax", "onednn", "winograd"),
    rounds=3,
    calibrate: bool = True,
    log=print,
) -> list[dict]:
    """Rows {channels, impl, batch, s (best), times, eff_gflops, pct_roofline} of the paper-window conv."""
    import jax
    import jax.numpy as jnp

    from benchmarks import xla_winograd
    from sonnet_jax.arch import conv_flops
    from sonnet_jax.ops import calibration, conv, tuning

    def fwd_bwd(impl):  # "winograd": the pure-XLA Winograd of benchmarks/xla_winograd.py, for comparison
        if impl != "winograd":
            return tuning.fwd_bwd(impl)
        f = lambda x, k, g: jnp.vdot(xla_winograd.conv3x3(x, k, "same", remat=False), g)  # noqa: E731
        return jax.jit(jax.value_and_grad(f, (0, 1)))

    rows = []
    for c in channels:
        rng = np.random.default_rng(c)
        x = jnp.asarray(rng.normal(size=(batch, *HW, c)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, c, c)) / np.sqrt(9 * c), jnp.float32)
        g = jnp.asarray(rng.normal(size=(batch, *HW, c)), jnp.float32)
        flop = 3 * conv_flops(x.shape, k.shape)
        fns, compile_s = {}, {}
        for label in impls:
            impl, env = _impl_of(label)
            why = _unavailable(impl, env)
            if why:
                rows.append({"channels": c, "impl": label, "error": why})
                continue
            f = fwd_bwd(impl)
            t0 = time.perf_counter()
            f = _with_env(lambda f=f: f.lower(x, k, g).compile(), env)()
            compile_s[label] = time.perf_counter() - t0
            fns[label] = _with_env(lambda f=f: jax.block_until_ready(f(x, k, g)), env)
        times = _interleaved(fns, rounds)
        best = {i: min(t) for i, t in times.items()}
        for impl, t in times.items():
            eff = flop / best[impl] / 1e9
            rows.append(
                {
                    "channels": c,
                    "impl": impl,
                    "batch": batch,
                    "s": best[impl],
                    "times": t,
                    "compile_s": compile_s[impl],
                    "direct_gflop": flop / 1e9,
                    "eff_gflops": eff,
                    "pct_roofline": 100 * eff / roofline if roofline else float("nan"),
                }
            )
            log(f"[winograd] conv 90x173 {c}->{c} B={batch} {impl}: {best[impl]:.3f} s, {eff:.1f} effective GFLOP/s")
        base = conv.resolve_impl("auto", (3, 3, c, c), 1)
        fast = {i: best[i] for i in calibration.FAST if i in best}
        known = calibration.load_calibration().get(calibration.shape_key(HW, c, c))
        if calibrate and base in best and fast and known is None:
            rec = calibration.store_calibration(HW, c, c, {base: best[base], **fast}, base, batch)
            log(f"[winograd] stored the calibration of 90x173:{c}->{c}: {rec['choice']}")
    return rows


# the strided part's modes: oneDNN's kernel, the per-tap GEMMs (backward passes), the native strided kernels, and what
# runs here by default, as (SONNET_JAX_ONEDNN_DGRAD / _WGRAD, SONNET_JAX_NATIVE_STRIDED)
STRIDED_MODES = {"conv": ("conv", "0"), "gemm": ("gemm", "0"), "native": ("auto", "1"), "auto": ("auto", "auto")}
STRIDED_OUT = (44, 86)  # the strided 3x3 VALID conv's output at the paper window


def _strided_geometry(w):
    """(cin, cout, stride, pads, output size) of the SoNNET's strided 3x3 conv (conv_ar / conv_cr) at width w."""
    return int(round(32 * w)), int(round(16 * w)), (2, 2), ((0, 0), (0, 0)), STRIDED_OUT


def _first_geometry(w):
    """The same of each branch's first conv (conv_a1: the one-channel input BN'd, 1 -> 32w, "same")."""
    return 1, int(round(32 * w)), (1, 1), ((1, 1), (1, 1)), HW


def strided_part(ws=(2.0, 1.0), batch=32, rounds=5, peak=None, log=print, first=False) -> list[dict]:
    """Rows {w, pass, mode, batch, x, kernel, s (best), median_s, times, gflops, pct_peak, gemm (the
    pass ran by GEMMs), runs_as (what computed it)} of the forward and backward passes of the SoNNET's strided 3x3
    conv (``first``: the backward passes of its first, one-channel conv), each pass alone (a VJP whose other
    cotangent XLA drops), per mode (STRIDED_MODES), interleaved; ``peak``: the FMA peak in GFLOP/s (for % peak)."""
    import jax
    import jax.numpy as jnp

    from sonnet_jax.ops import native, onednn

    if not native.available():
        return [{"w": w, "pass": "", "mode": "", "error": f"unavailable: {native.unavailable_reason()}"} for w in ws]
    rows = []
    for w in ws:
        ci, co, stride, pads, out = (_first_geometry if first else _strided_geometry)(w)
        rng = np.random.default_rng(ci)
        x = jnp.asarray(rng.normal(size=(batch, *HW, ci)), jnp.float32)
        k = jnp.asarray(rng.normal(size=(3, 3, ci, co)) / np.sqrt(9 * ci), jnp.float32)
        g = jnp.asarray(rng.normal(size=(batch, *out, co)), jnp.float32)

        def conv(x, k):  # traced in this iteration's rounds, below
            return onednn.conv(x, k, stride, pads, (1, 1), out)

        passes = {
            "fwd": (jax.jit(conv), (x, k)),
            "bwd_data": (jax.jit(lambda g, k: jax.vjp(lambda x: conv(x, k), x)[1](g)[0]), (g, k)),
            "bwd_weights": (jax.jit(lambda x, g: jax.vjp(lambda k: conv(x, k), k)[1](g)[0]), (x, g)),
        }
        if first:
            del passes["fwd"]
        flop = 2 * batch * out[0] * out[1] * 9 * ci * co
        fns, meta = {}, {}
        for name, (f, args) in passes.items():
            plan = {"bwd_data": onednn.dgrad_plan, "bwd_weights": onednn.wgrad_plan}.get(name)
            for mode, (pass_mode, native_mode) in STRIDED_MODES.items():
                if (mode == "gemm" and plan is None) or (mode == "native" and first):
                    continue  # the forward has no GEMM path; the first conv does not fit the native strided kernels
                env = {onednn.DGRAD_ENV: pass_mode, onednn.WGRAD_ENV: pass_mode, onednn.NATIVE_STRIDED_ENV: native_mode}

                def how(plan=plan, name=name):
                    isa = onednn.strided_plan(name, HW, ci, co, pads=pads, batch=batch, stride=stride)
                    if isa:
                        return False, f"native {isa}"
                    if plan is None:
                        return False, "oneDNN"
                    gemm, impl = plan(HW, ci, co, pads=pads, batch=batch, stride=stride)
                    return gemm, "GEMMs" if gemm else f"oneDNN {impl}"

                gemm, impl = _with_env(how, env)()
                fns[(name, mode)] = _with_env(lambda f=f, args=args: jax.block_until_ready(f(*args)), env)
                meta[(name, mode)] = {"gemm": gemm, "runs_as": impl}
        times = _interleaved(fns, rounds)
        for (name, mode), t in times.items():
            best = min(t)
            r = {"w": w, "pass": name, "mode": mode, "batch": batch, "x": [batch, *HW, ci], "kernel": [3, 3, ci, co]}
            r.update(s=best, median_s=float(np.median(t)), times=t, gflops=flop / best / 1e9, **meta[(name, mode)])
            r["pct_peak"] = 100 * r["gflops"] / peak if peak else float("nan")
            rows.append(r)
            how = r["runs_as"]
            log(
                f"[winograd] {'first' if first else 'strided'} conv w={w:g} B={batch} {name} {mode}: "
                f"{1e3 * best:.1f} ms best, "
                f"{1e3 * r['median_s']:.1f} median, {r['gflops']:.0f} GFLOP/s ({how})"
            )
    return rows


def _eqn_flops(eqn) -> float:
    """Multiply-add FLOPs (2 per MAC) of a conv or matmul jaxpr equation, as direct computation does them."""
    name = eqn.primitive.name
    if name == "conv_general_dilated":
        dn = eqn.params["dimension_numbers"]
        k = eqn.invars[1].aval.shape
        window = int(np.prod([k[d] for d in dn.rhs_spec[2:]]))
        cin = k[dn.rhs_spec[1]]
        return 2.0 * float(np.prod(eqn.outvars[0].aval.shape)) * window * cin
    if name == "dot_general":
        (lc, _), _ = eqn.params["dimension_numbers"]
        a = eqn.invars[0].aval.shape
        return 2.0 * float(np.prod(eqn.outvars[0].aval.shape)) * float(np.prod([a[d] for d in lc]))
    return 0.0


def _jaxpr_flops(jaxpr) -> float:
    import jax

    tot = 0.0
    for eqn in jaxpr.eqns:
        tot += _eqn_flops(eqn)
        for sub in jax.core.jaxprs_in_params(eqn.params):
            tot += _jaxpr_flops(sub)
    return tot


def step_direct_flops(cfg, spec, B) -> float:
    """FLOPs of one Triplet-SoNNET training step as direct convolution computes it: three times (the
    forward, the input gradient, the kernel gradient) the convs and matmuls of the forward, counted from
    its jaxpr with lax convs (the "effective GFLOP/s" of a step row)."""
    import jax

    from benchmarks.bench_models import make_batch
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.ops.conv import ConvSpec

    model, conv = get_model("triplet-sonnet"), ConvSpec("lax")
    v = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), cfg, spec, conv=conv))
    batch, _ = make_batch(spec, B, 0)
    fwd = jax.make_jaxpr(lambda v, b: model.apply(v, b, cfg=cfg, spec=spec, train=False, conv=conv)[0])(v, batch)
    return 3.0 * _jaxpr_flops(fwd.jaxpr)


def prepare_step(cfg, spec, B, impl, steps: int = 1):
    """One compiled Triplet-SoNNET training program of ``steps`` steps (a ``lax.scan``, as the trainer's
    default epoch driver runs them; 1: the bare step) -> (run, compile seconds, compiled); impl "auto" =
    the trainer's choice. run() runs one call (all ``steps`` steps)."""
    import jax

    from benchmarks.bench_models import make_batch, make_step
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.ops.conv import ConvSpec

    model = get_model("triplet-sonnet")
    conv = ConvSpec(impl)
    opt, step = make_step(model, cfg, spec, conv=conv)
    v = model.init(jax.random.PRNGKey(0), cfg, spec, conv=conv)
    state = [v["params"], v["batch_stats"], opt.init(v["params"])]
    batch, y = make_batch(spec, B, 0)
    rng = jax.random.PRNGKey(1)

    def program(p, s, o, batch, y, rng):
        if steps == 1:
            return step(p, s, o, batch, y, rng)

        def body(carry, _):
            p, s, o, loss = step(*carry, batch, y, rng)
            return (p, s, o), loss

        (p, s, o), losses = jax.lax.scan(body, (p, s, o), None, length=steps)
        return p, s, o, losses[-1]

    t0 = time.perf_counter()
    compiled = jax.jit(program, donate_argnums=(0, 1, 2)).lower(*state, batch, y, rng).compile()
    dt = time.perf_counter() - t0

    def run():
        p, s, o, loss = compiled(*state, batch, y, rng)
        state[:] = [p, s, o]
        return jax.block_until_ready(loss)

    return run, dt, compiled


def step_part(
    ws=(2.0, 1.0),
    batch=32,
    impls=("onednn", "winograd_native"),
    rounds=3,
    keras=True,
    log=print,
    profile=None,
    steps_per_call=STEPS_PER_CALL,
    peak=None,
) -> list[dict]:
    """Rows {w, impl, batch, steps_per_call, s_per_step (median), times (per step), vs_keras, direct_gflop,
    eff_gflops, pct_peak} of the paper-shape training step (effective GFLOP/s: :func:`step_direct_flops`
    over the median step time; ``peak``: the FMA peak in GFLOP/s, for % peak). Each timed call runs
    ``steps_per_call`` steps: one program of that many (a ``lax.scan``, as the trainer's epoch runs
    them), and as many ``train_on_batch`` calls of Keras.
    With ``profile`` (a directory), each row's program is then run once more under ``jax.profiler``
    (benchmarks/opprofile.py) and the row gets "profile": where its time went, per part of a step."""
    from benchmarks.bench_models import prepare_keras_step
    from sonnet_jax.models.registry import model_config
    from sonnet_jax.ops import onednn
    from sonnet_jax.ops.conv import resolve_impl
    from sonnet_jax.spec import FeatureSpec

    spec = FeatureSpec()
    rows = []
    for w in ws:
        cfg = model_config("triplet-sonnet", "paper", w=w)
        flop = step_direct_flops(cfg, spec, batch)
        runs, info, compiled = {}, {}, {}
        for label in impls:
            impl, env = _impl_of(label)
            why = _unavailable(impl, env)
            if why:
                rows.append({"w": w, "impl": label, "batch": batch, "error": why})
                continue
            run, c, compiled[label] = _with_env(
                lambda impl=impl: prepare_step(cfg, spec, batch, impl, steps_per_call), env
            )()
            runs[label] = _with_env(run, env)
            ch = int(round(32 * w))
            wide = _with_env(
                lambda impl=impl, ch=ch: resolve_impl(impl, (3, 3, ch, ch), 1, x_shape=(batch, *HW, ch)), env
            )()
            how = " (oneDNN kernel gradient)" if label == WCONV else ""
            if wide == "winograd_native":  # which kernels: the ISA the row's setting picks here
                how = f" ({_with_env(onednn.winograd_native_isa, env)()[0]} kernels)"
            info[label] = {"compile_s": c, "wide_conv": wide + how}
        if keras:
            run, kinfo = prepare_keras_step(cfg, spec, batch)
            if run is None:
                rows.append({"w": w, "impl": "keras", "batch": batch, "error": kinfo.get("error")})
            else:
                runs["keras"], info["keras"] = (lambda run=run: [run() for _ in range(steps_per_call)][-1]), kinfo
        faults = {}
        per_call = _interleaved(runs, rounds, settle=True, faults=faults)
        times = {k: [v / steps_per_call for v in t] for k, t in per_call.items()}
        for impl, t in times.items():
            r = {"w": w, "impl": impl, "batch": batch, "steps_per_call": steps_per_call, **info[impl]}
            r.update(s_per_step=float(np.median(t)), times=t, direct_gflop=flop / 1e9)
            r["eff_gflops"] = flop / r["s_per_step"] / 1e9
            r["pct_peak"] = 100 * r["eff_gflops"] / peak if peak else float("nan")
            r["minor_faults"] = int(np.median([f for f, _ in faults[impl]]) / steps_per_call)
            r["cpu_s_per_step"] = float(np.median([c for _, c in faults[impl]]) / steps_per_call)
            if "keras" in times:
                r["vs_keras"] = float(np.median(np.asarray(times["keras"]) / np.asarray(t)))
            rows.append(r)
            vs = r.get("vs_keras", float("nan"))
            log(
                f"[winograd] step w={w:g} B={batch} {impl}: {r['s_per_step']:.2f} s/step "
                f"({r['eff_gflops']:.0f} effective GFLOP/s), vs Keras {vs:.2f}x, "
                f"CPU {r['cpu_s_per_step']:.2f} s/step, {r['minor_faults']} minor page faults/step"
            )
            if profile and impl in compiled:
                from benchmarks import opprofile

                d = os.path.join(profile, f"w{w:g}-B{batch}-{impl}")
                r["profile"] = opprofile.profile_compiled(compiled[impl], runs[impl], d, per_call=steps_per_call)
                log(opprofile.render(r["profile"], f"[winograd] profile of the step w={w:g} B={batch} {impl}"))
    return rows


def run_winograd_case(
    case: WinogradCase,
    roofline: float,
    fma_peak: dict,
    deadline: float | None = None,
    keras: bool = True,
    log=print,
) -> dict:
    """The suite's case: the conv part, then the step part when the suite's deadline leaves room for it
    (estimated from the conv part: about 60x the slowest Winograd conv call, compiles included).
    ``roofline`` and ``fma_peak`` (benchmarks.machine.fma_peak) are the suite's own measurements."""
    out = {
        "fma_peak": fma_peak,
        "conv": conv_part(roofline, case.conv_batch, case.channels, case.conv_impls, case.rounds, log=log),
        "step": [],
        "roofline_gflops": roofline,
    }
    wt = [r["s"] for r in out["conv"] if r.get("impl") == "winograd" and "s" in r]
    need = 60 * max(wt) * case.batch / case.conv_batch if wt else 60.0
    if deadline is not None and time.perf_counter() + need > deadline:
        out["step_skipped"] = f"would overrun the time budget (about {need:.0f} s needed)"
        return out
    out["step"] = step_part(
        case.ws, case.batch, case.step_impls, case.rounds, keras, log=log, peak=fma_peak.get("gflops")
    )
    return out


def render(res: dict) -> str:
    """Markdown tables of a :func:`run_winograd_case` / script result."""
    roof = res.get("roofline_gflops") or float("nan")
    pk = res.get("fma_peak") or {}
    peak = pk.get("gflops")
    peak_txt = (
        f"fp32 FMA peak {peak:.0f} GFLOP/s ({pk['isa']} x {pk['threads']} threads, measured)"
        if peak
        else f"fp32 FMA peak not measured ({pk.get('error', 'not recorded')})"
    )
    L = [
        f"Full-resolution 3x3 conv at the paper window (90 x 173), forward + input and kernel gradient; "
        f"effective GFLOP/s = direct convolution's FLOPs / time; matmul roofline {roof:.1f} GFLOP/s; "
        f"{peak_txt}. Above 100 % of the FMA peak only a formulation with fewer multiplications can go.",
        "",
        "| channels | impl | B | s (best) | effective GFLOP/s | % roofline | % FMA peak |",
        "|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in res.get("conv", []):
        if "s" not in r:
            L.append(f"| {r['channels']} | {r['impl']} | | {r.get('error', '')} | | | |")
            continue
        pct_peak = f"{100 * r['eff_gflops'] / peak:.0f}%" if peak else ""
        L.append(
            f"| {r['channels']} | {r['impl']} | {r['batch']} | {r['s']:.3f} | {r['eff_gflops']:.1f} | "
            f"{r['pct_roofline']:.0f}% | {pct_peak} |"
        )
    titles = {
        "strided": "the SoNNET's strided 3x3 conv (90 x 173 x Cin -> 44 x 86 x Cout, stride 2, VALID)",
        "first": "the SoNNET's first conv of a branch (90 x 173 x 1 -> 90 x 173 x Cout, stride 1, same)",
    }
    for part, what in titles.items():
        if not res.get(part):
            continue
        out = "44 x 86" if part == "strided" else "90 x 173"
        L += [
            "",
            f"Passes of {what}, each pass alone, per mode (conv: oneDNN's kernel, gemm: the per-tap GEMMs, "
            "native: the native strided kernels, auto: what runs here; SONNET_JAX_ONEDNN_DGRAD / _WGRAD and "
            "SONNET_JAX_NATIVE_STRIDED); GFLOP/s = 2 x B x "
            f"{out} x 9 x Cin x Cout / best time:",
            "",
            "| w | B | Cin -> Cout | pass | mode | runs as | ms (best) | ms (median) | GFLOP/s | % FMA peak |",
            "|---:|---:|---|---|---|---|---:|---:|---:|---:|",
        ]
        for r in res[part]:
            if "s" not in r:
                L.append(f"| {r['w']:g} | | | | | {r.get('error', '')} | | | | |")
                continue
            how = r["runs_as"]
            pct = f"{r['pct_peak']:.0f}%" if r["pct_peak"] == r["pct_peak"] else ""
            L.append(
                f"| {r['w']:g} | {r['batch']} | {r['kernel'][2]} -> {r['kernel'][3]} | {r['pass']} | {r['mode']} | "
                f"{how} | {1e3 * r['s']:.1f} | {1e3 * r['median_s']:.1f} | {r['gflops']:.0f} | {pct} |"
            )
    if res.get("step"):
        per = res["step"][0].get("steps_per_call", 1)
        how = "one step per call"
        if per > 1:
            how = f"{per} steps per timed call: one scanned program, as the trainer's epoch"
        L += [
            "",
            "Triplet-SoNNET training step (fwd + bwd + Adam) at T = 90, F = 173, beside Keras 3 / TF "
            f"({how}; interleaved rounds; vs Keras = median over rounds of Keras' time / this row's):",
            "",
            "Effective GFLOP/s: the step's convs and matmuls as direct convolution computes them (3x the "
            "forward's) over the step time.",
            "",
            "| w | B | impl | wide 3x3 conv runs as | s/step | effective GFLOP/s | % FMA peak | vs Keras "
            "| CPU s/step | minor faults/step |",
            "|---:|---:|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for r in res["step"]:
            if "s_per_step" not in r:
                L.append(f"| {r['w']:g} | {r['batch']} | {r['impl']} | | {r.get('error', '')} | | | | | |")
                continue
            vs = f"{r['vs_keras']:.2f}x" if "vs_keras" in r else ""
            cpu = f"{r['cpu_s_per_step']:.2f}" if "cpu_s_per_step" in r else ""
            eff = f"{r['eff_gflops']:.0f}" if "eff_gflops" in r else ""
            pct = f"{r['pct_peak']:.0f}%" if r.get("pct_peak", float("nan")) == r.get("pct_peak") else ""
            L.append(
                f"| {r['w']:g} | {r['batch']} | {r['impl']} | {r.get('wide_conv', '')} | {r['s_per_step']:.2f} | "
                f"{eff} | {pct} | {vs} | {cpu} | {r.get('minor_faults', '')} |"
            )
    elif res.get("step_skipped"):
        L += ["", f"Training step not measured: {res['step_skipped']}."]
    return "\n".join(L)


def main(argv=None) -> dict:
    if argv is None:  # as `python -m benchmarks.bench_winograd`: the sonnet-jax command's process settings
        from sonnet_jax.hostenv import reexec_with_hugepages

        reexec_with_hugepages("benchmarks.bench_winograd", sys.argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--conv-batch", type=int, default=8)
    ap.add_argument("--channels", default="64,32")
    ap.add_argument("--conv-impls", default=f"lax,onednn,{WCONV},winograd,winograd_native")
    ap.add_argument(
        "--tile-blocks", default="", help="add a native Winograd conv row per tiles-per-block N (e.g. 24,36)"
    )
    ap.add_argument("--tiles", default="", help="add a native Winograd conv row per output tile M (2, 4, 6; e.g. 4,6)")
    ap.add_argument("--w", default="2,1", help="SoNNET widths of the step part ('' = no step part)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--step-impls", default="onednn,winograd_native")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--steps-per-call",
        type=int,
        default=STEPS_PER_CALL,
        help="training steps per timed call: one scanned program, as the trainer's epoch (1: the bare step)",
    )
    ap.add_argument(
        "--strided",
        default="",
        metavar="W",
        help="SoNNET widths (e.g. 2,1) whose strided 3x3 conv's backward passes to time per "
        "SONNET_JAX_ONEDNN_DGRAD / _WGRAD value, at --batch ('' = none)",
    )
    ap.add_argument(
        "--first",
        default="",
        metavar="W",
        help="SoNNET widths (e.g. 2,1) whose first, one-channel 3x3 conv's backward passes to time per "
        "SONNET_JAX_ONEDNN_DGRAD / _WGRAD value, at --batch ('' = none)",
    )
    ap.add_argument("--no-keras", action="store_true")
    ap.add_argument("--no-calibrate", action="store_true", help="do not store the conv timings as the calibration")
    ap.add_argument(
        "--profile",
        default=None,
        metavar="DIR",
        help="after the timed rounds, run each step row once under jax.profiler (traces under DIR) and "
        "print where its time went, per part of the step",
    )
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args(argv)
    from benchmarks.bench_models import matmul_roofline
    from benchmarks.machine import fma_peak
    from sonnet_jax.hostenv import cpu_line
    from sonnet_jax.ops import native

    native.ensure_built()
    roof = float(np.median([matmul_roofline() for _ in range(3)]))
    res = {"cpu": cpu_line(), "roofline_gflops": roof, "fma_peak": fma_peak(), "args": vars(a)}
    pk = res["fma_peak"].get("gflops", float("nan"))
    print(f"[winograd] {res['cpu']}; matmul roofline {roof:.1f}, FMA peak {pk:.0f} GFLOP/s", flush=True)
    split = lambda s: [v for v in s.split(",") if v]  # noqa: E731
    res["conv"] = conv_part(
        roof,
        a.conv_batch,
        [int(c) for c in split(a.channels)],
        split(a.conv_impls)
        + [f"winograd_native-tb{int(n)}" for n in split(a.tile_blocks)]
        + [f"winograd_native-f{int(m)}" for m in split(a.tiles)],
        a.rounds,
        calibrate=not a.no_calibrate,
    )
    res["strided"] = strided_part([float(w) for w in split(a.strided)], a.batch, max(a.rounds, 1), pk)
    res["first"] = strided_part([float(w) for w in split(a.first)], a.batch, max(a.rounds, 1), pk, first=True)
    res["step"] = step_part(
        [float(w) for w in split(a.w)],
        a.batch,
        split(a.step_impls),
        a.rounds,
        not a.no_keras,
        profile=a.profile,
        steps_per_call=a.steps_per_call,
        peak=pk,
    )
    print(render(res))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    return res


if __name__ == "__main__":
    main()


def with_winograd(order: list, size: str) -> list:
    """The suite plan of ``size`` with its Winograd case: at ci the small one, right after the latency
    case (before the paper-size SoNNET cases, which then run with the calibration it stores); at full
    the whole script's default (w = 2 and 1, B = 32). Smoke sizes get none."""
    if size not in ("ci", "full"):
        return list(order)
    case = WinogradCase() if size == "ci" else WinogradCase(conv_batch=8, rounds=3, ws=(2.0, 1.0), batch=32)
    names = [type(c).__name__ for c in order]
    at = names.index("LatencyCase") + 1 if "LatencyCase" in names else len(order)
    return list(order[:at]) + [case] + list(order[at:])
