"""Calibrating "auto": time the native Winograd kernels against oneDNN at a conv shape, store the choice.

An explicit step, never part of tracing: ``sonnet-jax env --calibrate`` (the paper window's 3x3 convs),
and ``sonnet-jax plan`` / ``loso``, which calibrate the paper-size shapes of their model that this
machine has no record of before anything is traced (:func:`calibrate_missing`, one line on stderr
per shape). ``SONNET_JAX_CONV_CALIBRATE`` = ``auto`` (default: shapes whose one-image forward conv is
at least AUTO_CALIBRATE_FLOPS, the paper window's) | ``1`` (every shape "auto" could send to
Winograd) | ``0`` (none) says which shapes ``plan`` / ``loso`` calibrate.
"""

from __future__ import annotations

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.arch import conv_flops

from . import calibration, conv, onednn

CALIBRATION_BATCH = 8
CALIBRATION_ROUNDS = 3
CALIBRATE_ENV = "SONNET_JAX_CONV_CALIBRATE"
# one image's forward conv of at least this many FLOPs is calibrated by default: the paper window's
# convs (90 x 173 at 32 and 64 channels: 0.29 and 1.15 GFLOP), where a run takes hours, not the small
# presets' (15 x 33 x 32: 9 MFLOP)
AUTO_CALIBRATE_FLOPS = 1e8
PAPER_SHAPES = (((90, 173), 64, 64), ((90, 173), 32, 32))  # the SoNNET's full-resolution 3x3 convs, w = 2, 1


def calibration_mode() -> str:
    """``SONNET_JAX_CONV_CALIBRATE``: "auto" (default), "1" (every shape), "0" (never); ValueError otherwise."""
    v = os.environ.get(CALIBRATE_ENV, "auto").lower()
    if v in ("1", "true", "yes", "on"):
        return "1"
    if v in ("0", "false", "no", "off"):
        return "0"
    if v != "auto":
        raise ValueError(f"{CALIBRATE_ENV}={v!r}: choose auto, 1 or 0")
    return v


def wants_calibration(hw, cin: int, cout: int) -> bool:
    """Whether ``plan`` / ``loso`` calibrate a 3x3 conv shape this machine has no record of."""
    mode = calibration_mode()
    return mode == "1" or (mode == "auto" and conv_flops((1, *hw, cin), (3, 3, cin, cout)) >= AUTO_CALIBRATE_FLOPS)


def fwd_bwd(impl: str):
    """jit(x, k, g) -> (<conv(x, k), g>, d/dx, d/dk) of a "same" conv with ``impl``: the work one
    conv layer does in a training step (forward, input and kernel gradient), for timing. The
    forward's value is returned, so XLA cannot drop the forward conv as dead code (with ``jax.grad``
    alone it does: the cotangent ``g`` does not depend on the forward's output)."""
    return jax.jit(jax.value_and_grad(lambda x, k, g: jnp.vdot(conv.conv2d(x, k, impl=impl), g), (0, 1)))


def calibrate(hw, cin: int, cout: int, batch: int = CALIBRATION_BATCH, rounds: int = CALIBRATION_ROUNDS, path=None):
    """Time one forward + backward (input and kernel gradient) of a 3x3 "same" conv at this shape,
    the native Winograd kernels (where this CPU and shape take them) against what "auto" picks
    without them, interleaved round by round (best of ``rounds``); store and return the record
    {"choice", "baseline", "times", "batch", "when"}."""
    baseline = conv.resolve_impl("auto", (3, 3, cin, cout), 1)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(batch, hw[0], hw[1], cin)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, cin, cout)) * 0.05, jnp.float32)
    g = jnp.asarray(rng.normal(size=(batch, hw[0], hw[1], cout)), jnp.float32)
    native_ok = onednn.winograd_native_support()[0] and onednn.winograd_native_fits((3, 3, cin, cout), (1, 1), (1, 1))
    fns = {}
    for impl in (baseline,) + (("winograd_native",) if native_ok else ()):
        fns[impl] = fwd_bwd(impl)
        jax.block_until_ready(fns[impl](x, k, g))
    times = {i: [] for i in fns}
    for _ in range(rounds):
        for impl, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(x, k, g))
            times[impl].append(time.perf_counter() - t)
    return calibration.store_calibration(hw, cin, cout, {i: min(t) for i, t in times.items()}, baseline, batch, path)


def missing(convs) -> list[tuple[tuple[int, int], int, int]]:
    """The (hw, cin, cout) of the 3x3 stride-1 convs among ``convs`` ((x_shape, kernel_shape, stride,
    dilation, precision) each) that "auto" would look up, that this machine has no calibration of and
    that :func:`wants_calibration` says to calibrate; [] where the native Winograd kernels cannot run."""
    if not onednn.winograd_native_support()[0]:
        return []
    have = calibration.load_calibration()
    out = []
    for x_shape, k_shape, stride, dilation, precision in convs:
        if precision != "float32" or not onednn.winograd_native_fits(k_shape, stride, dilation):
            continue
        hw, cin, cout = (int(x_shape[1]), int(x_shape[2])), int(k_shape[2]), int(k_shape[3])
        if min(cin, cout) < conv.WIDE_CHANNELS or calibration.shape_key(hw, cin, cout) in have:
            continue
        if wants_calibration(hw, cin, cout) and (hw, cin, cout) not in out:
            out.append((hw, cin, cout))
    return out


def calibrate_missing(convs, log=None) -> list[dict]:
    """Calibrate every shape :func:`missing` names, one line on stderr (or ``log``) each; the records.
    Nothing where the calibration file's folder cannot be written (one warning)."""
    todo = missing(convs)
    if not todo or not calibration.writable(calibration.calibration_path()):
        return []
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = []
    for hw, cin, cout in todo:
        key = calibration.shape_key(hw, cin, cout)
        say(f"sonnet-jax: no conv calibration of {key} on this machine: timing it now (once; {CALIBRATE_ENV}=0 skips)")
        out.append(calibrate(hw, cin, cout))
    return out
