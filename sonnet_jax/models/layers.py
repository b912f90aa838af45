"""Keras-semantics pieces shared by the Flax models: initialisers, max pooling and the native fused
batch norm of a ReLU (the BN constants are sonnet_jax.arch's)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sonnet_jax.arch import pool_output
from sonnet_jax.ops import bnrelu
from sonnet_jax.ops.conv import ConvSpec, resolve_impl

# Keras he_normal (truncated normal, stddev sqrt(2 / fan_in)) and glorot_uniform (the Dense
# default), as flax initialisers (key, shape, dtype): fan_in = prod(shape[:-1]) for HWIO and (in, out).
he_normal = jax.nn.initializers.he_normal(in_axis=-2, out_axis=-1)
glorot_uniform = jax.nn.initializers.glorot_uniform(in_axis=-2, out_axis=-1)


def maxpool2d(x, pool: int):
    """Keras MaxPooling2D(pool) (strides = pool, 'valid') on NHWC via reshape: no select-and-scatter
    in the gradient (flax's nn.max_pool is reduce_window, slower on CPU).

    The maximum is selected by its argmax (a one-hot mask), so the gradient goes to the first
    maximal element of each window, as in TensorFlow. Not ``jnp.max``: its gradient is the mask
    ``x == max(x)``, and XLA CPU may compute ``x`` in two fusions with different rounding; then the
    mask misses and whole gradient entries vanish (seen: jit(grad) of the SoNNET with im2col
    convolutions 10-30 % off the eager gradient; tests/test_models.py checks jit against eager)."""
    if pool == 1:
        return x
    b, h, w, c = x.shape
    ho, wo = pool_output(h, w, pool)
    x = x[:, : ho * pool, : wo * pool, :].reshape(b, ho, pool, wo, pool, c)
    x = x.transpose(0, 1, 3, 5, 2, 4).reshape(b, ho, wo, c, pool * pool)
    first = jnp.argmax(x, axis=-1)[..., None] == jnp.arange(pool * pool)
    return jnp.sum(jnp.where(first, x, 0.0), axis=-1)


def fused_bn_relu_applies(conv: ConvSpec, channels: int, x_shape) -> bool:
    """Whether a training step runs the SoNNET's full-resolution ``BN(ReLU(conv))`` blocks with the native
    fused batch norm + ReLU (sonnet_jax/ops/bnrelu.py): where the model's wide 3x3 convs (``channels`` ->
    ``channels`` at ``x_shape``) run as native Winograd kernels under ``conv`` (exec.conv_impl), the
    native library is loaded and ``SONNET_JAX_FUSED_BN`` is not 0 (read when the step is traced)."""
    if not bnrelu.support()[0]:
        return False
    return resolve_impl(conv.impl, (3, 3, channels, channels), 1, conv.precision, x_shape) == "winograd_native"


class BatchNormReLU(nn.Module):
    """``nn.BatchNorm(use_running_average=False, use_fast_variance=False)(nn.relu(y))`` as one native fused
    op (batch statistics, training mode only), with flax BatchNorm's variables: params ``scale``, ``bias``
    and batch_stats ``mean``, ``var`` (updated by ``momentum`` as flax does, with the biased variance)."""

    momentum: float
    epsilon: float

    @nn.compact
    def __call__(self, y):
        c = y.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        ra_mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((c,), jnp.float32))
        ra_var = self.variable("batch_stats", "var", lambda: jnp.ones((c,), jnp.float32))
        out, mean, var = bnrelu.bn_relu(y, scale, bias, self.epsilon)
        if not self.is_initializing():
            ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
            ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
        return out
