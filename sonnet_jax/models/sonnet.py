"""Triplet-SoNNET and Couplet-SoNNET: a Flax (linen) module and the pure init/apply contract.

Wiring as the reference implementation builds it (docs/models.md): three interleaved branches (left
co-diner, right co-diner, target), each diner's window a ``T x F x 1`` image (NHWC). Every conv is
ReLU-activated and followed by BN (Keras: ``BN(Conv2D(..., activation="relu")(x))``); Keras
semantics throughout (BN epsilon 1e-3, He-normal conv kernels, Glorot-uniform Dense kernels,
"same" padding with the extra row after). The convolution formulation is injected
(``nn.Conv(conv_general_dilated=ConvSpec.general_dilated())``, sonnet_jax.ops.conv). Variables::

    {"params": {layer: {...}}, "batch_stats": {bn_layer: {"mean", "var"}}}

Layer names: ``bn_x{1,2,3}`` (input BNs), ``conv_{a,b,c}{1,2,3}`` / ``bn_{a,b,c}{1,2,3}`` (the
interleaved convs), ``conv_ar``/``bn_ar1``/``conv_ar2``/``bn_ar2`` (branch 1 reduction),
``bn_br1``/``conv_br``/``bn_br2`` (branch 2), ``conv_cr``/``bn_cr1``/``bn_cr2`` (branch 3), then
``dense1``, ``dense2``, ``bn_head``, ``out``.

Rematerialisation (``exec.remat``, sonnet_jax/train/engine.py): every conv's output is named
:data:`CONV_OUT` and every block's output (the BN after it) :data:`BLOCK_OUT` (``checkpoint_name``:
the identity unless a ``jax.checkpoint`` policy saves by name), so a policy can keep either and
recompute the rest in the backward pass.
"""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from sonnet_jax.arch import BITE_FEATURES, BN_EPS, SONNET_HEAD, small_input_rules, sonnet_flat_widths
from sonnet_jax.arch import sonnet_filters as filters
from sonnet_jax.ops.conv import ConvSpec

from .layers import glorot_uniform, he_normal, maxpool2d

CONV_OUT, BLOCK_OUT = "sonnet_conv_out", "sonnet_block_out"  # the names remat policies keep

__all__ = ["BLOCK_OUT", "CONV_OUT", "SoNNET", "apply", "bite_input", "check_spec", "filters", "init", "l2_penalty", "small_input_rules"]


def check_spec(spec, cfg, triplet: bool = True) -> dict:
    """Flattened widths of each branch (sonnet_jax.arch.sonnet_flat_widths); ValueError naming the
    spec when a map would be empty."""
    where = f" (spec groups {spec.groups}, fps {spec.fps})"
    return sonnet_flat_widths(spec.frames, spec.width, cfg.w, triplet, where)


def bite_input(batch, cfg, spec):
    """The repeated bite vector ``[b0, b1] * gamma`` (scaled by cfg.bite_scale), or None."""
    if not spec.use_bite:
        return None
    bite = jnp.asarray(batch["bite"], jnp.float32) * jnp.asarray(cfg.bite_scale, jnp.float32)
    return jnp.tile(bite, (1, cfg.gamma))


class SoNNET(nn.Module):
    cfg: object  # sonnet_jax.config.ModelConfig
    spec: object  # sonnet_jax.spec.FeatureSpec
    triplet: bool = True
    conv: ConvSpec = ConvSpec()

    @nn.compact
    def __call__(self, batch, train: bool):
        cfg, spec = self.cfg, self.spec
        check_spec(spec, cfg, self.triplet)
        k, pool = small_input_rules(spec.width)
        f32, f16, f8 = filters(cfg.w)
        hook = self.conv.general_dilated()

        def bn(name, x):
            y = nn.BatchNorm(
                use_running_average=not train,
                momentum=cfg.bn_momentum,
                epsilon=BN_EPS,
                use_fast_variance=False,
                name=name,
            )(x)
            return checkpoint_name(y, BLOCK_OUT)

        def conv(name, x, features, kernel=k, stride=1, padding="SAME"):
            y = nn.Conv(
                features,
                (kernel, kernel),
                strides=(stride, stride),
                padding=padding,
                kernel_init=he_normal,
                conv_general_dilated=hook,
                name=name,
            )(x)
            return nn.relu(checkpoint_name(y, CONV_OUT))

        def img(x):
            x = jnp.asarray(x, jnp.float32)
            if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
                raise ValueError(f"SoNNET expects diner windows (B, {spec.frames}, {spec.width}), got {x.shape}")
            return x[..., None]

        # Branch 1 (left co-diner)
        a0 = bn("bn_x1", img(batch["left"]))
        a1 = bn("bn_a1", conv("conv_a1", a0, f32))
        a2 = bn("bn_a2", conv("conv_a2", a1, f32))
        a3 = bn("bn_a3", conv("conv_a3", a2, f32))
        # Branch 2 (right co-diner), interleaved with branch 1 (1-channel b0 broadcasts over channels)
        b0 = bn("bn_x2", img(batch["right"]))
        b1 = bn("bn_b1", conv("conv_b1", b0 + a1 + a3, f32))
        b2 = bn("bn_b2", conv("conv_b2", b1 + a2, f32))
        b3 = bn("bn_b3", conv("conv_b3", b2 + a3, f32))
        # Branch 1 reduction: conv3x3(16w, s2, valid) -> pool -> BN -> conv1x1(8w, s2) -> pool -> BN
        r = bn("bn_ar1", maxpool2d(conv("conv_ar", a3, f16, stride=2, padding="VALID"), pool))
        r = maxpool2d(conv("conv_ar2", r, f8, kernel=1, stride=2, padding="VALID"), pool)
        flats = [bn("bn_ar2", r)]
        # Branch 2 reduction: pool -> BN -> conv1x1(8w, s2) -> pool -> BN
        r = bn("bn_br1", maxpool2d(b3, pool))
        r = maxpool2d(conv("conv_br", r, f8, kernel=1, stride=2, padding="VALID"), pool)
        flats.append(bn("bn_br2", r))
        if self.triplet:
            # Branch 3 (target), interleaved with branch 2
            c0 = bn("bn_x3", img(batch["target"]))
            c1 = bn("bn_c1", conv("conv_c1", c0 + b1 + b3, f32))
            c2 = bn("bn_c2", conv("conv_c2", c1 + b2, f32))
            c3 = bn("bn_c3", conv("conv_c3", c2 + b3, f32))
            # Branch 3 reduction: conv3x3(16w, s2, valid) -> pool -> BN -> pool -> BN
            r = bn("bn_cr1", maxpool2d(conv("conv_cr", c3, f16, stride=2, padding="VALID"), pool))
            flats.append(bn("bn_cr2", maxpool2d(r, pool)))
        B = flats[0].shape[0]
        h = [f.reshape(B, -1) for f in flats]
        bite = bite_input(batch, cfg, spec)
        if bite is not None:
            h.append(bite)  # [b0, b1, b0, b1, ...] gamma times: the last rows of dense1's kernel
        h = jnp.concatenate(h, axis=-1)

        def dense(name, x, n):
            return nn.Dense(n, kernel_init=glorot_uniform, name=name)(x)

        h1, h2 = SONNET_HEAD
        h = nn.Dropout(cfg.dropout, deterministic=not train)(nn.relu(dense("dense1", h, h1)))
        h = nn.Dropout(cfg.dropout, deterministic=not train)(nn.relu(dense("dense2", h, h2)))
        h = bn("bn_head", h)
        return dense("out", h, 1)[:, 0]


def _dummy_batch(spec, B: int = 1) -> dict:
    z = jnp.zeros((B, spec.frames, spec.width), jnp.float32)
    return {"target": z, "left": z, "right": z, "bite": jnp.zeros((B, BITE_FEATURES), jnp.float32)}


def init(rng, cfg, spec, triplet: bool = True, conv: ConvSpec = ConvSpec()):
    """{"params", "batch_stats"} of a fresh model (Keras initialisers)."""
    check_spec(spec, cfg, triplet)
    v = SoNNET(cfg, spec, triplet, conv).init({"params": rng}, _dummy_batch(spec), train=False)
    return {"params": v["params"], "batch_stats": v["batch_stats"]}


def apply(variables, batch, *, cfg, spec, train: bool, rng=None, triplet: bool = True, conv: ConvSpec = ConvSpec()):
    """(logits (B,), new batch_stats): train=True normalises with batch moments, moves the running
    averages and applies dropout (needs ``rng``); train=False uses the running averages."""
    module = SoNNET(cfg, spec, triplet, conv)
    v = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    if not train:
        return module.apply(v, batch, train=False), variables["batch_stats"]
    if rng is None and cfg.dropout > 0:
        raise ValueError("SoNNET apply(train=True) needs rng for dropout")
    logits, upd = module.apply(
        v, batch, train=True, mutable=["batch_stats"], rngs={"dropout": rng} if rng is not None else {}
    )
    return logits, upd["batch_stats"]


def l2_penalty(params, cfg):
    """cfg.l2 * sum of squares of every conv kernel and bias (docs/models.md: L2 on the convs), and of
    the two hidden Dense layers' kernels and biases too when ``cfg.l2_dense`` (the reference code)."""
    tot = jnp.float32(0.0)
    for name, q in params.items():
        if name.startswith("conv_") or (cfg.l2_dense and name in ("dense1", "dense2")):
            tot = tot + jnp.sum(jnp.square(q["kernel"])) + jnp.sum(jnp.square(q["bias"]))
    return cfg.l2 * tot
