"""Small functional layers shared by the SoNNET and TCN models (Keras semantics)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


BN_MOMENTUM = 0.99  # Keras BatchNormalization defaults
BN_EPS = 1e-3


def he_normal(rng, shape):
    """Keras he_normal: truncated normal, stddev sqrt(2 / fan_in), fan_in = prod(shape[:-1])."""
    return jax.nn.initializers.he_normal(in_axis=-2, out_axis=-1)(rng, shape, jnp.float32)


def glorot_uniform(rng, shape):
    """Keras glorot_uniform (the Dense default)."""
    return jax.nn.initializers.glorot_uniform(in_axis=-2, out_axis=-1)(rng, shape, jnp.float32)


def conv_init(rng, kh, kw, cin, cout):
    return {"kernel": he_normal(rng, (kh, kw, cin, cout)), "bias": jnp.zeros((cout,), jnp.float32)}


def dense_init(rng, cin, cout, init=glorot_uniform):
    return {"kernel": init(rng, (cin, cout)), "bias": jnp.zeros((cout,), jnp.float32)}


def dense(p, x):
    return x @ p["kernel"] + p["bias"]


def bn_init(c):
    params = {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}
    stats = {"mean": jnp.zeros((c,), jnp.float32), "var": jnp.ones((c,), jnp.float32)}
    return params, stats


def batchnorm(p, s, x, train: bool, momentum: float = BN_MOMENTUM, eps: float = BN_EPS):
    """Keras BatchNormalization over the last axis -> (y, new_stats).

    train: normalise with the batch's (biased) moments and move the running averages;
    eval: normalise with the running averages, stats returned unchanged.
    """
    if train:
        axes = tuple(range(x.ndim - 1))
        mean = jnp.mean(x, axes)
        var = jnp.mean(jnp.square(x - mean), axes)
        new = {"mean": s["mean"] * momentum + mean * (1.0 - momentum),
               "var": s["var"] * momentum + var * (1.0 - momentum)}
    else:
        mean, var, new = s["mean"], s["var"], s
    inv = lax.rsqrt(var + eps) * p["scale"]
    return x * inv + (p["bias"] - mean * inv), new


def maxpool2d(x, pool: int):
    """Keras MaxPooling2D(pool) (strides = pool, 'valid') on NHWC via reshape (no select-and-scatter)."""
    if pool == 1:
        return x
    b, h, w, c = x.shape
    ho, wo = h // pool, w // pool
    if ho <= 0 or wo <= 0:
        raise ValueError(f"maxpool {pool}x{pool}: input {h}x{w} too small")
    x = x[:, :ho * pool, :wo * pool, :].reshape(b, ho, pool, wo, pool, c)
    return jnp.max(x, axis=(2, 4))


def dropout(x, rate: float, rng, train: bool, noise_shape=None):
    """Keras (inverted) dropout; ``noise_shape`` with 1s broadcasts the mask (SpatialDropout)."""
    if not train or rate <= 0.0:
        return x
    if rng is None:
        raise ValueError("dropout in training mode needs an rng key (apply(..., train=True, rng=key))")
    keep = jax.random.bernoulli(rng, 1.0 - rate, noise_shape or x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)
