"""Keras-semantics pieces shared by the Flax models: initialisers and max pooling (the BN
constants are sonnet_jax.arch's)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sonnet_jax.arch import pool_output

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
