"""Triplet-TCN / Couplet-TCN as pure functions, wired exactly like keras-tcn 3.5 ``tcn.TCN``.

keras-tcn ``ResidualBlock`` (padding 'causal', no norm), for each dilation d:

    x1 = relu(conv1d_k,d(x)) -> SpatialDropout1D -> relu(conv1d_k,d(.)) -> SpatialDropout1D -> relu
    x2 = conv1x1(x) if channels(x) != nb_filters else x          ("matching_conv1D")
    block output (to the next block) = relu(x1 + x2);   skip output = x1

``TCN(use_skip_connections=True, return_sequences=False)`` returns ``sum(skip outputs)[:, -1]``.
Then ``concat(tcn_out, bite tiled gamma times) -> Dense 1``. Convs are causal (left pad
``(k-1)*d``), He-normal kernels, zero biases, no regulariser (keras-tcn has none); the Dense is
Glorot-uniform (Keras default).

Variables: ``{"params": {"block{i}": {"conv0", "conv1"[, "match"]}, "out": {...}}, "batch_stats": {}}``;
conv kernels are ``(k, 1, Cin, Cout)`` (HWIO with W = 1), the same numbers as a Keras Conv1D
kernel ``(k, Cin, Cout)`` with a unit axis inserted.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sonnet_jax.ops.conv import conv2d

from .layers import conv_init, dense, dense_init, dropout


def _in_width(spec, triplet: bool) -> int:
    return spec.width * (3 if triplet else 2)


def receptive_field(cfg) -> int:
    return 1 + 2 * (cfg.tcn_kernel - 1) * sum(cfg.tcn_dilations)


def init(rng, cfg, spec, triplet: bool = True):
    if spec.frames < 1:
        raise ValueError(f"TCN needs at least one frame per window, spec gives {spec.frames}")
    nf, k = cfg.tcn_filters, cfg.tcn_kernel
    keys = iter(jax.random.split(rng, 3 * len(cfg.tcn_dilations) + 1))
    params = {}
    cin = _in_width(spec, triplet)
    for i, _ in enumerate(cfg.tcn_dilations):
        blk = {"conv0": conv_init(next(keys), k, 1, cin, nf), "conv1": conv_init(next(keys), k, 1, nf, nf)}
        mk = next(keys)
        if cin != nf:
            blk["match"] = conv_init(mk, 1, 1, cin, nf)
        params[f"block{i}"] = blk
        cin = nf
    bite = 2 * cfg.gamma if spec.use_bite else 0
    params["out"] = dense_init(next(keys), nf + bite, 1)
    return {"params": params, "batch_stats": {}}


def _causal_conv(q, x, d, impl, precision="float32"):
    k = q["kernel"].shape[0]
    xp = jnp.pad(x, ((0, 0), ((k - 1) * d, 0), (0, 0), (0, 0)))
    return conv2d(xp, q["kernel"], q["bias"], stride=1, padding="valid", dilation=(d, 1), impl=impl,
                  precision=precision)


def apply(variables, batch, *, cfg, spec, train: bool, rng=None, triplet: bool = True):
    p = variables["params"]
    names = ("target", "left", "right") if triplet else ("left", "right")
    xs = []
    for n in names:
        x = jnp.asarray(batch[n], jnp.float32)
        if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
            raise ValueError(f"TCN expects diner windows (B, {spec.frames}, {spec.width}) for {n!r}, got {x.shape}")
        xs.append(x)
    x = jnp.concatenate(xs, axis=-1)[:, :, None, :]  # (B, T, 1, C): time as H, W = 1
    B = x.shape[0]
    use_drop = train and cfg.dropout > 0
    if use_drop and rng is None:
        raise ValueError("TCN apply(train=True) needs rng for dropout")
    keys = iter(jax.random.split(rng, 2 * len(cfg.tcn_dilations))) if use_drop else None
    skip = None
    for i, d in enumerate(cfg.tcn_dilations):
        blk = p[f"block{i}"]
        h = x
        for j in (0, 1):
            h = jax.nn.relu(_causal_conv(blk[f"conv{j}"], h, d, cfg.conv_impl, cfg.conv_precision))
            # SpatialDropout1D: one mask per (sample, channel), shared over time
            h = dropout(h, cfg.dropout, next(keys) if use_drop else None, train,
                        noise_shape=(B, 1, 1, h.shape[-1]))
        h = jax.nn.relu(h)  # keras-tcn's 'Act_Conv_Blocks' (a no-op after ReLU, kept for wiring)
        res = x
        if "match" in blk:
            m = blk["match"]
            res = conv2d(x, m["kernel"], m["bias"], stride=1, padding="same", impl=cfg.conv_impl,
                         precision=cfg.conv_precision)
        x = jax.nn.relu(res + h)
        skip = h if skip is None else skip + h
    out = skip[:, -1, 0, :]
    if spec.use_bite:
        out = jnp.concatenate([out, jnp.tile(jnp.asarray(batch["bite"], jnp.float32) * jnp.asarray(cfg.bite_scale, jnp.float32),
                                           (1, cfg.gamma))], axis=-1)
    logits = dense(p["out"], out)[:, 0]
    return logits, {}


def l2_penalty(params, cfg):
    """keras-tcn puts no regulariser on its convs: the TCN's L2 term is 0 (cfg.l2 ignored)."""
    return jnp.float32(0.0)
