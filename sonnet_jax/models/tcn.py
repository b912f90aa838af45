"""Triplet-TCN / Couplet-TCN: a Flax (linen) module wired exactly like keras-tcn 3.5 ``tcn.TCN``.

keras-tcn ``ResidualBlock`` (padding 'causal', no norm), for each dilation d:

    x1 = relu(conv1d_k,d(x)) -> SpatialDropout1D -> relu(conv1d_k,d(.)) -> SpatialDropout1D -> relu
    x2 = conv1x1(x) if channels(x) != nb_filters else x          ("matching_conv1D")
    block output (to the next block) = relu(x1 + x2);   skip output = x1

``TCN(use_skip_connections=True, return_sequences=False)`` returns ``sum(skip outputs)[:, -1]``.
Then ``concat(tcn_out, bite tiled gamma times) -> Dense 1``. Convs are causal (left pad
``(k-1)*d``), He-normal kernels, zero biases, no regulariser (keras-tcn has none); the Dense is
Glorot-uniform (Keras default). Time is the image height: inputs ``(B, T, 1, C)``.

Variables: ``{"params": {"block{i}": {"conv0", "conv1"[, "match"]}, "out": {...}}, "batch_stats": {}}``;
conv kernels are ``(k, 1, Cin, Cout)`` (HWIO with W = 1), the same numbers as a Keras Conv1D
kernel ``(k, Cin, Cout)`` with a unit axis inserted.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from sonnet_jax.arch import BITE_FEATURES, diners
from sonnet_jax.arch import tcn_receptive_field as receptive_field
from sonnet_jax.ops.conv import ConvSpec

from .layers import glorot_uniform, he_normal
from .sonnet import bite_input

__all__ = ["TCN", "ResidualBlock", "apply", "init", "l2_penalty", "receptive_field"]


class ResidualBlock(nn.Module):
    filters: int
    kernel: int
    dilation: int
    dropout: float
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, x, train: bool):
        hook = self.conv.general_dilated()
        k, d = self.kernel, self.dilation
        h = x
        for j in (0, 1):
            h = jnp.pad(h, ((0, 0), ((k - 1) * d, 0), (0, 0), (0, 0)))  # causal: pad the past only
            h = nn.relu(
                nn.Conv(
                    self.filters,
                    (k, 1),
                    padding="VALID",
                    kernel_dilation=(d, 1),
                    kernel_init=he_normal,
                    conv_general_dilated=hook,
                    name=f"conv{j}",
                )(h)
            )
            # SpatialDropout1D: one mask per (sample, channel), shared over time
            h = nn.Dropout(self.dropout, broadcast_dims=(1, 2), deterministic=not train)(h)
        h = nn.relu(h)  # keras-tcn's 'Act_Conv_Blocks' (a no-op after ReLU, kept for wiring)
        res = x
        if x.shape[-1] != self.filters:
            res = nn.Conv(
                self.filters, (1, 1), padding="SAME", kernel_init=he_normal, conv_general_dilated=hook, name="match"
            )(x)
        return nn.relu(res + h), h


class TCN(nn.Module):
    cfg: object
    spec: object
    triplet: bool = True
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, batch, train: bool):
        cfg, spec = self.cfg, self.spec
        xs = []
        for n in diners(self.triplet):
            x = jnp.asarray(batch[n], jnp.float32)
            if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
                raise ValueError(f"TCN expects diner windows (B, {spec.frames}, {spec.width}) for {n!r}, got {x.shape}")
            xs.append(x)
        x = jnp.concatenate(xs, axis=-1)[:, :, None, :]  # (B, T, 1, C): time as H, W = 1
        skip = None
        for i, d in enumerate(cfg.tcn_dilations):
            x, h = ResidualBlock(cfg.tcn_filters, cfg.tcn_kernel, d, cfg.dropout, self.conv, name=f"block{i}")(x, train)
            skip = h if skip is None else skip + h
        out = skip[:, -1, 0, :]
        bite = bite_input(batch, cfg, spec)
        if bite is not None:
            out = jnp.concatenate([out, bite], axis=-1)
        return nn.Dense(1, kernel_init=glorot_uniform, name="out")(out)[:, 0]


def init(rng, cfg, spec, triplet: bool = True, conv: ConvSpec = ConvSpec()):
    if spec.frames < 1:
        raise ValueError(f"TCN needs at least one frame per window, spec gives {spec.frames}")
    z = jnp.zeros((1, spec.frames, spec.width), jnp.float32)
    batch = {"target": z, "left": z, "right": z, "bite": jnp.zeros((1, BITE_FEATURES), jnp.float32)}
    v = TCN(cfg, spec, triplet, conv).init({"params": rng}, batch, train=False)
    return {"params": v["params"], "batch_stats": {}}


def apply(variables, batch, *, cfg, spec, train: bool, rng=None, triplet: bool = True, conv: ConvSpec = ConvSpec()):
    module = TCN(cfg, spec, triplet, conv)
    if train and cfg.dropout > 0:
        if rng is None:
            raise ValueError("TCN apply(train=True) needs rng for dropout")
        return module.apply({"params": variables["params"]}, batch, train=True, rngs={"dropout": rng}), {}
    return module.apply({"params": variables["params"]}, batch, train=train), {}


def l2_penalty(params, cfg):
    """keras-tcn puts no regulariser on its convs: the TCN's L2 term is 0 (cfg.l2 ignored)."""
    return jnp.float32(0.0)
