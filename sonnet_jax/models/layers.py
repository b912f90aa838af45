"""Keras-semantics pieces shared by the Flax models: initialisers, max pooling and the native fused
batch norm of a ReLU (the BN constants are sonnet_jax.arch's)."""

from __future__ import annotations

from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp

from sonnet_jax.arch import pool_output
from sonnet_jax.ops import bnrelu, onednn, opaque
from sonnet_jax.ops.conv import ConvSpec, conv2d, conv2d_bn_relu, conv_bn_relu_applies, resolve_impl

# Keras he_normal (truncated normal, stddev sqrt(2 / fan_in)) and glorot_uniform (the Dense
# default), as flax initialisers (key, shape, dtype): fan_in = prod(shape[:-1]) for HWIO and (in, out).
he_normal = jax.nn.initializers.he_normal(in_axis=-2, out_axis=-1)
glorot_uniform = jax.nn.initializers.glorot_uniform(in_axis=-2, out_axis=-1)


# Below this many channels the pool takes the argmax over each window's transposed elements instead: at
# the quick preset's 4 channels, vmapped over 29 folds, the phases made the Triplet-SoNNET step 1.05x and
# 1.16x slower in two interleaved runs (each phase slice moves 16 bytes per pixel); at the paper's 64
# channels they made it 1.17x faster (a 2-core Zen 5 EPYC).
PHASE_POOL_CHANNELS = 16


def maxpool2d(x, pool: int):
    """Keras MaxPooling2D(pool) (strides = pool, 'valid') on NHWC.

    The window's pool x pool phases are strided slices of x (``x[:, i::pool, j::pool]``, cropped to
    the output), compared in row-major order: the output is the first maximal element of each window
    (the first NaN, where the window holds one), and its index in the window is kept (int8) for the
    gradient, which goes to that element alone, as in TensorFlow. Output and index are computed once
    (sonnet_jax/ops/opaque.py's barrier: XLA's CPU pipeline drops an optimization barrier): XLA would
    otherwise recompute the pool inside each consumer's fusion (a batch norm's two reductions and its
    normalisation, and the pool's backward, read the 4x larger input each).
    Not ``jnp.max``, whose gradient is the mask ``x == max(x)``: where XLA CPU computes ``x`` in two
    fusions with different rounding that mask misses and gradient entries vanish (tests/test_models.py
    checks jit against eager). Measured: pool + batch norm forward and backward at the SoNNET's branch-2
    shape (32 x 90 x 173 x 64) 2.2x faster than the argmax over each window's transposed elements,
    which inputs of fewer than PHASE_POOL_CHANNELS channels still take (same output and gradient;
    docs/models.md)."""
    if pool == 1:
        return x
    if x.shape[-1] < PHASE_POOL_CHANNELS:
        return _maxpool_window(x, int(pool))
    return _maxpool(x, int(pool))


def _maxpool_window(x, p):
    """The same pool (first maximum, its gradient to it alone) by argmax over each window's p * p elements."""
    b, h, w, c = x.shape
    ho, wo = pool_output(h, w, p)
    x = x[:, : ho * p, : wo * p, :].reshape(b, ho, p, wo, p, c)
    x = x.transpose(0, 1, 3, 5, 2, 4).reshape(b, ho, wo, c, p * p)
    first = jnp.argmax(x, axis=-1)[..., None] == jnp.arange(p * p)
    return jnp.sum(jnp.where(first, x, 0.0), axis=-1)


def _phases(x, p):
    ho, wo = pool_output(x.shape[1], x.shape[2], p)
    return [x[:, i : ho * p : p, j : wo * p : p, :] for i in range(p) for j in range(p)]


def _pool_and_index(x, p):
    ph = _phases(x, p)
    m, idx = ph[0], jnp.zeros(ph[0].shape, jnp.int8 if p * p < 128 else jnp.int32)
    for k, v in enumerate(ph[1:], 1):
        later = (v > m) | (jnp.isnan(v) & ~jnp.isnan(m))  # a later element wins only if strictly larger
        m = jnp.where(later, v, m)
        idx = jnp.where(later, jnp.asarray(k, idx.dtype), idx)
    return m, idx


def _maxpool_fwd(x, p):
    m, idx = opaque.barrier(_pool_and_index(x, p))  # (differentiated only: inference graphs hold no native call)
    return m, (idx, x.shape)


def _maxpool_bwd(p, res, g):
    idx, (b, h, w, c) = res
    ho, wo = g.shape[1], g.shape[2]
    parts = jnp.stack([jnp.where(idx == k, g, jnp.zeros((), g.dtype)) for k in range(p * p)])
    dx = parts.reshape(p, p, b, ho, wo, c).transpose(2, 3, 0, 4, 1, 5).reshape(b, ho * p, wo * p, c)
    return (jnp.pad(dx, ((0, 0), (0, h - ho * p), (0, w - wo * p), (0, 0))),)


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def _maxpool(x, p):
    return _pool_and_index(x, p)[0]


_maxpool.defvjp(_maxpool_fwd, _maxpool_bwd)


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def channel_broadcast(x, channels: int):
    """``x`` (..., 1) broadcast to (..., channels). Its gradient, the channel sum of the cotangent, is a
    matrix-vector product with ones: XLA CPU's reduction over the minor 32 channels made each of the
    Triplet-SoNNET's two (b0 and c0, w = 1, B = 32) take 8.9 ms, and with the product the step took 0.97x
    the time (8 interleaved rounds, a 2-core Zen 5 EPYC)."""
    return jnp.broadcast_to(x, x.shape[:-1] + (channels,))


def _channel_broadcast_fwd(x, channels):
    return channel_broadcast(x, channels), None


def _channel_broadcast_bwd(channels, _, g):
    return (onednn.channel_sum(g),)


channel_broadcast.defvjp(_channel_broadcast_fwd, _channel_broadcast_bwd)


def fused_bn_relu_applies(conv: ConvSpec, channels: int, x_shape) -> bool:
    """Whether a training step runs the SoNNET's full-resolution ``BN(ReLU(conv))`` blocks with the native
    fused batch norm + ReLU (sonnet_jax/ops/bnrelu.py): where the model's wide 3x3 convs (``channels`` ->
    ``channels`` at ``x_shape``) run as native Winograd kernels under ``conv`` (exec.conv_impl), the
    native library is loaded and ``SONNET_JAX_FUSED_BN`` is not 0 (read when the step is traced)."""
    if not bnrelu.support()[0]:
        return False
    return resolve_impl(conv.impl, (3, 3, channels, channels), 1, conv.precision, x_shape) == "winograd_native"


def fused_conv_bn_applies(conv: ConvSpec, x_shape, features: int, kernel_size: int) -> bool:
    """Whether a fused block's conv (``x_shape`` -> ``features``, ``kernel_size`` square, "same") and its batch norm
    run as one native op, the Winograd forward summing the batch statistics (sonnet_jax/ops/conv.py
    :func:`~sonnet_jax.ops.conv.conv_bn_relu_applies`; ``SONNET_JAX_FUSED_CONV_BN=0`` turns it off)."""
    kernel_shape = (kernel_size, kernel_size, x_shape[-1], features)
    return conv_bn_relu_applies(x_shape, kernel_shape, conv.impl, conv.precision)


class ConvAndBias(nn.Module):
    """``nn.Conv(features, (k, k), padding="SAME")``'s variables (``kernel`` HWIO, ``bias``) and convolution,
    returning the conv without its bias and the bias, for the caller to add where it reads the output
    anyway (:class:`BatchNormReLU`'s ``shift``: no XLA pass over the conv's output of its own, forward
    or backward)."""

    features: int
    kernel_size: int
    conv: ConvSpec

    @nn.compact
    def __call__(self, x, run: bool = True):
        """``(conv(x), bias)``; ``run`` False: ``(kernel, bias)``, for :class:`BatchNormReLU` to run the conv with
        the batch norm (its ``kernel``)."""
        k = self.kernel_size
        kernel = self.param("kernel", he_normal, (k, k, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        if not run:
            return kernel, bias
        return conv2d(x, kernel, padding="same", impl=self.conv.impl, precision=self.conv.precision), bias


class BatchNormReLU(nn.Module):
    """``nn.BatchNorm(use_running_average=False, use_fast_variance=False)(nn.relu(y + shift))`` as one native
    fused op (batch statistics, training mode only), with flax BatchNorm's variables: params ``scale``,
    ``bias`` and batch_stats ``mean``, ``var`` (updated by ``momentum`` as flax does, with the biased
    variance). ``shift``: the bias of the conv that made ``y`` (:class:`ConvAndBias`), or none."""

    momentum: float
    epsilon: float
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, y, shift=None, kernel=None, x2=None, xb=None, uses: int = 1):
        """``kernel`` given: ``y`` is the input of the 3x3 "same" conv by ``kernel`` (3, 3, Cin, C) whose output
        the batch norm takes, run with it as one native op (sonnet_jax/ops/conv.py
        :func:`~sonnet_jax.ops.conv.conv2d_bn_relu`, under ``conv``; :func:`fused_conv_bn_applies`); with ``x2``
        (and ``xb``) that input is y + x2 (or (xb + y) + x2), summed inside the op. ``uses`` > 1: the output as a
        tuple of that many arrays, one per consumer, whose gradients the native backward sums
        (:func:`~sonnet_jax.ops.bnrelu.bn_relu`)."""
        c = y.shape[-1] if kernel is None else kernel.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        if kernel is None:
            out, mean, var = bnrelu.bn_relu(y, scale, bias, self.epsilon, shift=shift, uses=uses)
        else:
            out, mean, var = conv2d_bn_relu(
                y,
                kernel,
                shift,
                scale,
                bias,
                self.epsilon,
                impl=self.conv.impl,
                precision=self.conv.precision,
                x2=x2,
                xb=xb,
                uses=uses,
            )
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
        return out
