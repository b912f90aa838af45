"""Batch norm of a ReLU in training mode, fused and native: ``BN(ReLU(y))`` with batch statistics, the
SoNNET's ``BN(Conv2D(..., activation="relu"))``, as two XLA FFI calls (``_bn_relu.cc``, built into the
native library by sonnet_jax/ops/native.py) instead of XLA's chain of fusions.

:func:`bn_relu` ``(y, gamma, beta, eps, shift) -> (out, mean, var)``: ``z = max(y + shift, 0)`` (``shift``: the
bias of the conv that made ``y``, added here), ``mean``/``var`` (biased)
of ``z`` over every axis of ``y`` but the last (channels), ``out = (z - mean) / sqrt(var + eps) * gamma +
beta``, as flax's ``nn.BatchNorm(use_running_average=False)(nn.relu(y))`` computes it; differentiable
(custom VJP, one fused native backward: the BN and ReLU gradients in two passes over ``y``). Under
``jax.vmap`` (folds) the calls take the vmapped axis as a group axis (``vmap_method="broadcast_all"``,
as the native convolutions do): one call, each fold with its own statistics.

:func:`conv_bn_relu` ``(x, kernel, bias, gamma, beta, eps, pads, out_hw) -> (out, mean, var)``: the same of a native
Winograd conv's output, the statistics summed by the conv's forward as it writes its output (one pass over it
less; ``SONNET_JAX_FUSED_CONV_BN=0`` keeps the statistics pass).

Both take ``uses`` (1-3): the output as that many arrays, one per consumer, whose cotangents the backward sums
in its first pass instead of XLA summing them before it (``SONNET_JAX_BN_PER_USE=0``: one output, XLA's sum).

Used by the SoNNET's full-resolution blocks in training when their convolution runs natively
(sonnet_jax/models/layers.py :func:`~sonnet_jax.models.layers.fused_bn_relu_applies`);
``SONNET_JAX_FUSED_BN=0`` turns it off (read when a step is traced).
"""

from __future__ import annotations

import ctypes
import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.ops import native, onednn

FUSED_BN_ENV = "SONNET_JAX_FUSED_BN"
# 0: the SoNNET's 3x3 convs that run natively keep the batch norm's statistics pass (bn_relu) instead of summing
# the statistics inside the Winograd forward (conv_bn_relu); read when a step is traced
FUSED_CONV_BN_ENV = "SONNET_JAX_FUSED_CONV_BN"


# 0: a branch's first conv (one input channel) runs as the conv impl picks, its batch norm making its own statistics
# pass, instead of the native first conv with the statistics summed as it writes (conv1_bn_relu); read when traced
CONV1_ENV = "SONNET_JAX_NATIVE_CONV1"
# 0: a fused batch norm's output is one array for all its consumers (XLA sums their gradients) instead of one per use
# (``uses``, summed inside the backward); read when a step is traced
PER_USE_ENV = "SONNET_JAX_BN_PER_USE"


def per_use_enabled() -> bool:
    """Whether ``SONNET_JAX_BN_PER_USE`` leaves the outputs one per use on (default on)."""
    return os.environ.get(PER_USE_ENV, "1").lower() not in ("0", "false", "no", "off")


def fused_bn_enabled() -> bool:
    """Whether ``SONNET_JAX_FUSED_BN`` leaves the fused batch norm on (default on)."""
    return os.environ.get(FUSED_BN_ENV, "1").lower() not in ("0", "false", "no", "off")


def support() -> tuple[bool, str]:
    """Whether the native fused batch norm + ReLU runs here, and why (not)."""
    if not fused_bn_enabled():
        return False, f"turned off by {FUSED_BN_ENV}=0"
    if not native.loaded():
        return False, f"the native library is not loaded: {native.library_reason()}"
    return True, "native library loaded"


def isa_calls() -> dict:
    """Fused batch norm calls (forward or backward, one per vmapped batch) run in this process, per
    kernel ISA: {"avx512": n, "avx2": n, "plain": n}."""
    lib = native.lib(onednn=False)
    lib.sonnet_bnrelu_isa_calls.restype = ctypes.c_long
    return {k: int(lib.sonnet_bnrelu_isa_calls(i)) for i, k in ((2, "avx512"), (1, "avx2"), (0, "plain"))}


def _fwd_call(y, h, gamma, beta, eps):
    p = jax.ShapeDtypeStruct(gamma.shape, jnp.float32)
    return jax.ffi.ffi_call(
        native.TARGETS["bnrelu_fwd"],
        (jax.ShapeDtypeStruct(y.shape, jnp.float32), p, p),
        vmap_method="broadcast_all",
    )(y, h, gamma, beta, eps=np.float32(eps))


def _bwd_call(y, h, gamma, mean, var, gs, gmean, gvar, eps):
    """The fused backward from ``gs``: the output's cotangents, one per use (1-3), summed inside the kernel's
    first pass in that order (``_bn_relu.cc`` Bwd), instead of by XLA before it."""
    p = jax.ShapeDtypeStruct(gamma.shape, jnp.float32)
    none = jnp.zeros((1,), jnp.float32)
    douts = tuple(gs) + (none,) * (3 - len(gs))
    return jax.ffi.ffi_call(
        native.TARGETS["bnrelu_bwd"],
        (jax.ShapeDtypeStruct(y.shape, jnp.float32), p, p, p),
        vmap_method="broadcast_all",
    )(y, h, gamma, mean, var, *douts, gmean, gvar, eps=np.float32(eps), cotangents=np.int64(len(gs)))


@partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _bn_relu(y, h, gamma, beta, eps, uses):
    return _bn_relu_fwd(y, h, gamma, beta, eps, uses)[0]


def _bn_relu_fwd(y, h, gamma, beta, eps, uses):
    out, mean, var = _fwd_call(y, h, gamma, beta, eps)
    return (out,) * uses + (mean, var), (y, h, gamma, mean, var)


def _bn_relu_bwd(eps, uses, res, cts):
    y, h, gamma, mean, var = res
    gmean, gvar = cts[uses:]  # the cotangents of mean and var: zero in a training step, not assumed
    dy, dgamma, dbeta, dh = _bwd_call(y, h, gamma, mean, var, cts[:uses], gmean, gvar, eps)
    return dy, dh, dgamma, dbeta


_bn_relu.defvjp(_bn_relu_fwd, _bn_relu_bwd)


def _apply_call(y, h, gamma, beta, mean, var, eps):
    return jax.ffi.ffi_call(
        native.TARGETS["bnrelu_apply"], jax.ShapeDtypeStruct(y.shape, jnp.float32), vmap_method="broadcast_all"
    )(y, h, gamma, beta, mean, var, eps=np.float32(eps))


@partial(jax.custom_vjp, nondiff_argnums=(7, 8, 9, 10))
def _conv_bn_relu(x, x2, xb, k, h, gamma, beta, eps, geom, out_hw, uses):
    return _conv_bn_relu_fwd(x, x2, xb, k, h, gamma, beta, eps, geom, out_hw, uses)[0]


def _conv_bn_relu_fwd(x, x2, xb, k, h, gamma, beta, eps, geom, out_hw, uses):
    y, mean, var = onednn.winograd_fwd_stats(x, k, h, geom, out_hw, x2, xb)
    out = (_apply_call(y, h, gamma, beta, mean, var, eps),) * uses + (mean, var)
    return out, (x, x2, xb, k, y, h, gamma, mean, var)


def _conv_bn_relu_bwd(eps, geom, out_hw, uses, res, cts):
    x, x2, xb, k, y, h, gamma, mean, var = res
    gmean, gvar = cts[uses:]
    dy, dgamma, dbeta, dh = _bwd_call(y, h, gamma, mean, var, cts[:uses], gmean, gvar, eps)
    dx, dk = onednn.conv_grads(x, k, dy, geom, x2, xb)
    dx2 = None if x2 is None else dx
    dxb = None if xb is None else onednn.channel_sum(dx)
    return dx, dx2, dxb, dk, dh, dgamma, dbeta


_conv_bn_relu.defvjp(_conv_bn_relu_fwd, _conv_bn_relu_bwd)


def _conv1_fwd_call(x, k, h):
    p = jax.ShapeDtypeStruct(h.shape, jnp.float32)
    y = jax.ShapeDtypeStruct(x.shape[:-1] + k.shape[-1:], jnp.float32)
    return jax.ffi.ffi_call(native.TARGETS["bnrelu_conv1_fwd"], (y, p, p), vmap_method="broadcast_all")(x, k, h)


def _conv1_bwd_call(x, k, dy):
    shapes = (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct(k.shape, jnp.float32))
    return jax.ffi.ffi_call(native.TARGETS["bnrelu_conv1_bwd"], shapes, vmap_method="broadcast_all")(x, k, dy)


@partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _conv1_bn_relu(x, k, h, gamma, beta, eps, uses):
    return _conv1_bn_relu_fwd(x, k, h, gamma, beta, eps, uses)[0]


def _conv1_bn_relu_fwd(x, k, h, gamma, beta, eps, uses):
    y, mean, var = _conv1_fwd_call(x, k, h)
    out = (_apply_call(y, h, gamma, beta, mean, var, eps),) * uses + (mean, var)
    return out, (x, k, y, h, gamma, mean, var)


def _conv1_bn_relu_bwd(eps, uses, res, cts):
    x, k, y, h, gamma, mean, var = res
    gmean, gvar = cts[uses:]
    dy, dgamma, dbeta, dh = _bwd_call(y, h, gamma, mean, var, cts[:uses], gmean, gvar, eps)
    dx, dk = _conv1_bwd_call(x, k, dy)
    return dx, dk, dh, dgamma, dbeta


_conv1_bn_relu.defvjp(_conv1_bn_relu_fwd, _conv1_bn_relu_bwd)


def conv1_enabled() -> bool:
    """Whether ``SONNET_JAX_NATIVE_CONV1`` leaves the native first conv on (default on)."""
    return os.environ.get(CONV1_ENV, "1").lower() not in ("0", "false", "no", "off")


def conv1_applies(x_shape, kernel_shape) -> bool:
    """Whether :func:`conv1_bn_relu` takes this conv: x (N, H, W, 1), kernel (3, 3, 1, C) with C a multiple of 16,
    the library loaded (:func:`support`) and ``SONNET_JAX_NATIVE_CONV1`` not 0 (read when a step is traced)."""
    return (
        conv1_enabled()
        and support()[0]
        and len(x_shape) == 4
        and x_shape[-1] == 1
        and tuple(kernel_shape[:3]) == (3, 3, 1)
        and len(kernel_shape) == 4
        and kernel_shape[-1] % 16 == 0
    )


def conv1_isa_calls() -> dict:
    """Native first-conv calls (forward or backward, one per vmapped batch) run in this process, per kernel ISA."""
    lib = native.lib(onednn=False)
    lib.sonnet_conv1_isa_calls.restype = ctypes.c_long
    return {k: int(lib.sonnet_conv1_isa_calls(i)) for i, k in ((2, "avx512"), (1, "avx2"), (0, "plain"))}


def conv1_bn_relu(x, kernel, bias, gamma, beta, eps: float, uses: int = 1):
    """``(out, mean, var)`` of :func:`bn_relu` ``(conv(x, kernel), gamma, beta, eps, shift=bias)`` for the SoNNET's
    first conv of a branch: 3x3, "same", one input channel (:func:`conv1_applies`), in native code (``_bn_relu.cc``
    conv1): the forward sums the batch statistics as it writes the conv's output, the backward computes the input
    and the kernel gradient in one pass over dL/dy. ``uses``: as :func:`bn_relu`'s. ValueError where it does not
    apply."""
    uses, made = _uses(uses)
    if not conv1_applies(jnp.shape(x), jnp.shape(kernel)):
        why = support()[1] if not support()[0] else f"{CONV1_ENV} is 0" if not conv1_enabled() else "the shapes"
        raise ValueError(
            f"conv1_bn_relu takes (N, H, W, 1) x (3, 3, 1, 16k) convs with the native library; got "
            f"{jnp.shape(x)} x {jnp.shape(kernel)} ({why})"
        )
    c = kernel.shape[-1:]
    if gamma.shape != c or beta.shape != c or jnp.shape(bias) != c:
        raise ValueError(
            f"conv1_bn_relu takes gamma, beta and bias of the kernel's output channels {c}; got {gamma.shape}, "
            f"{beta.shape}, {jnp.shape(bias)}"
        )
    res = _conv1_bn_relu(*(jnp.asarray(a, jnp.float32) for a in (x, kernel, bias, gamma, beta)), float(eps), made)
    return _outputs(res, uses, made)


def conv_bn_relu_enabled() -> bool:
    """Whether ``SONNET_JAX_FUSED_CONV_BN`` leaves the batch statistics in the Winograd forward on (default on)."""
    return os.environ.get(FUSED_CONV_BN_ENV, "1").lower() not in ("0", "false", "no", "off")


def _uses(uses) -> tuple[int, int]:
    """(uses, the outputs the op makes: ``uses``, or 1 where ``SONNET_JAX_BN_PER_USE=0``)."""
    if not isinstance(uses, (int, np.integer)) or not 1 <= uses <= 3:
        raise ValueError(f"the fused batch norm's output has 1 to 3 uses; got {uses!r}")
    return int(uses), (int(uses) if per_use_enabled() else 1)


def _outputs(res, uses, made):
    """``(out, mean, var)`` from a fused op's ``made`` outputs then mean, var: out a tuple of ``uses`` arrays where
    uses > 1 (the one output repeated where the op made one)."""
    outs, mean, var = res[:made], res[made], res[made + 1]
    outs = outs if made == uses else outs * uses
    return (outs[0] if uses == 1 else outs), mean, var


def conv_bn_relu(
    x, kernel, bias, gamma, beta, eps: float, pads, out_hw, tile: int | None = None, x2=None, xb=None, uses: int = 1
):
    """``(out, mean, var)`` of :func:`bn_relu` ``(conv(x, kernel), gamma, beta, eps, shift=bias)`` with the conv a
    native Winograd one (sonnet_jax/ops/onednn.py :func:`~sonnet_jax.ops.onednn.winograd_conv`: 3x3, stride 1,
    ``pads``, ``out_hw``, ``tile``), whose forward also sums the batch statistics as it writes the conv's output
    (``_winograd_ffi.cc``): the batch norm's forward then makes one pass over it instead of two. Differentiable
    (one custom VJP: the fused batch norm's backward, then the conv's). ``x2`` (x's shape) and ``xb`` (x's shape with
    one channel): the conv's input is x + x2, or (xb + x) + x2, summed where the kernels read it (the sum never
    written, forward or backward). ``uses``: as :func:`bn_relu`'s. ValueError where either op cannot run here
    (:func:`support`, :func:`~sonnet_jax.ops.onednn.winograd_geom`) or an addend's shape does not fit."""
    uses, made = _uses(uses)
    ok, why = support()
    if not ok:
        raise ValueError(f"the fused batch norm + ReLU cannot run here: {why}")
    c = kernel.shape[-1:]
    if gamma.shape != c or beta.shape != c or jnp.shape(bias) != c:
        raise ValueError(
            f"conv_bn_relu takes gamma, beta and bias of the kernel's output channels {c}; got {gamma.shape}, "
            f"{beta.shape}, {jnp.shape(bias)}"
        )
    if x2 is not None and jnp.shape(x2) != jnp.shape(x):
        raise ValueError(
            f"conv_bn_relu's second addend must have the input's shape {jnp.shape(x)}; got {jnp.shape(x2)}"
        )
    if xb is not None and (x2 is None or jnp.shape(xb) != jnp.shape(x)[:-1] + (1,)):
        raise ValueError(
            f"conv_bn_relu's broadcast addend must have shape {jnp.shape(x)[:-1] + (1,)} and come with a second one; "
            f"got {jnp.shape(xb)}"
        )
    geom = onednn.winograd_geom(x, kernel, pads, tile)
    f32 = jnp.float32
    res = _conv_bn_relu(
        x,
        x2,
        xb,
        kernel,
        jnp.asarray(bias, f32),
        jnp.asarray(gamma, f32),
        jnp.asarray(beta, f32),
        float(eps),
        geom,
        tuple(int(v) for v in out_hw),
        made,
    )
    return _outputs(res, uses, made)


def bn_relu(y, gamma, beta, eps: float, shift=None, uses: int = 1):
    """``(out, mean, var)`` of batch norm (batch statistics over all axes but the last) of ``relu(y + shift)``;
    fp32. ``shift`` (C,): the bias of the conv that made ``y`` (default none), added inside the kernels
    instead of in an XLA pass over ``y`` of its own, its gradient (the sum of ``y``'s) summed in the backward
    pass's first sweep. ``uses`` (1-3): ``out`` is a tuple of that many arrays, the same values, one per consumer:
    their cotangents reach the backward apart, which sums them in its first pass (writing the sum where it then
    writes dy) instead of XLA summing them first (a pass over each less; ``SONNET_JAX_BN_PER_USE=0``, read when
    traced: one output repeated, XLA's sum). ValueError where the native library is not loaded (:func:`support`)."""
    uses, made = _uses(uses)
    ok, why = support()
    if not ok:
        raise ValueError(f"the fused batch norm + ReLU cannot run here: {why}")
    shift = jnp.zeros_like(gamma) if shift is None else shift
    if y.ndim < 2 or gamma.shape != y.shape[-1:] or beta.shape != gamma.shape or jnp.shape(shift) != gamma.shape:
        raise ValueError(
            f"bn_relu takes y (..., C) and gamma, beta, shift (C,); got {y.shape}, {gamma.shape}, {beta.shape}, "
            f"{jnp.shape(shift)}"
        )
    f32 = jnp.float32
    res = _bn_relu(
        jnp.asarray(y, f32), jnp.asarray(shift, f32), jnp.asarray(gamma, f32), jnp.asarray(beta, f32), float(eps), made
    )
    return _outputs(res, uses, made)
