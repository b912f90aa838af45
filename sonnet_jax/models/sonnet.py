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

Rematerialisation (``remat``, from ``exec.remat``; training only): each full-resolution block (the
sum of its inputs, conv, ReLU, BN) keeps less for the backward pass, which recomputes the rest one
block at a time (:func:`remat_block`): ``"full"`` keeps the block's inputs only (the conv runs again),
``"conv"`` also the conv's output (ReLU, BN and the sum run again). The same layers, parameters and
values in every mode.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from sonnet_jax.arch import BITE_FEATURES, BN_EPS, SONNET_HEAD, small_input_rules, sonnet_flat_widths
from sonnet_jax.arch import sonnet_filters as filters
from sonnet_jax.ops.conv import ConvSpec

from .layers import (
    BatchNormReLU,
    ConvAndBias,
    channel_broadcast,
    fused_bn_relu_applies,
    fused_conv_bn_applies,
    glorot_uniform,
    he_normal,
    maxpool2d,
)

REMAT_MODES = ("off", "conv", "full")

__all__ = [
    "REMAT_MODES",
    "SoNNET",
    "block_input",
    "remat_block",
    "apply",
    "bite_input",
    "check_spec",
    "filters",
    "init",
    "l2_penalty",
    "small_input_rules",
]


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
    remat: str = "off"  # "off" | "conv" | "full" (see the module docstring)

    @nn.compact
    def __call__(self, batch, train: bool):
        cfg, spec = self.cfg, self.spec
        check_spec(spec, cfg, self.triplet)
        k, pool = small_input_rules(spec.width)
        f32, f16, f8 = filters(cfg.w)
        hook = self.conv.general_dilated()

        def bn(name, x):
            return nn.BatchNorm(
                use_running_average=not train,
                momentum=cfg.bn_momentum,
                epsilon=BN_EPS,
                use_fast_variance=False,
                name=name,
            )(x)

        def conv(name, x, features, kernel=k, stride=1, padding="SAME"):
            return nn.relu(
                nn.Conv(
                    features,
                    (kernel, kernel),
                    strides=(stride, stride),
                    padding=padding,
                    kernel_init=he_normal,
                    conv_general_dilated=hook,
                    name=name,
                )(x)
            )

        conv_kw = dict(padding="SAME", kernel_init=he_normal, conv_general_dilated=hook)
        bn_kw = dict(use_running_average=not train, momentum=cfg.bn_momentum, epsilon=BN_EPS, use_fast_variance=False)

        def block(name, *xs, uses=1):
            """BN(ReLU(conv(sum of xs))) as a tuple of ``uses`` arrays, one per consumer: layers conv_<name>,
            bn_<name> (the native fused BN sums the consumers' gradients itself: layers.BatchNormReLU)."""
            if not (fused and self.remat == "off"):  # (fused: a training step, not the init)
                return (plain_block(name, *xs),) * uses
            # the native fused BN + ReLU (layers.fused_bn_relu_applies): the same variables
            conv_mod = ConvAndBias(f32, k, self.conv, name=f"conv_{name}")
            bn_mod = BatchNormReLU(cfg.bn_momentum, BN_EPS, self.conv, name=f"bn_{name}")
            adds = native_addends(xs)
            if adds and fused_conv_bn_applies(self.conv, adds[0].shape, f32, k):  # one native op
                kernel, b = conv_mod(adds[0], run=False)
                out = bn_mod(adds[0], b, kernel=kernel, x2=adds[1], xb=adds[2], uses=uses)
            else:
                y, b = conv_mod(block_input(xs))  # the bias added in the BN
                out = bn_mod(y, b, uses=uses)
            return out if uses > 1 else (out,)

        def plain_block(name, *xs):
            if self.remat == "off" or not train or self.is_initializing():
                x = block_input(xs)
                return bn(f"bn_{name}", conv(f"conv_{name}", x, f32))
            pc, pb = self.get_variable("params", f"conv_{name}"), self.get_variable("params", f"bn_{name}")
            mods = nn.Conv(f32, (k, k), parent=None, **conv_kw), nn.BatchNorm(parent=None, **bn_kw)  # unbound: pure
            y, stats = remat_block(self.remat, *mods)(pc, pb, self.get_variable("batch_stats", f"bn_{name}"), tuple(xs))
            self.put_variable("batch_stats", f"bn_{name}", stats)
            return y

        shape = (jnp.shape(batch["left"])[0], spec.frames, spec.width, f32)
        fused = train and not self.is_initializing() and fused_bn_relu_applies(self.conv, f32, shape)

        def img(x):
            x = jnp.asarray(x, jnp.float32)
            if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
                raise ValueError(f"SoNNET expects diner windows (B, {spec.frames}, {spec.width}), got {x.shape}")
            return x[..., None]

        # Each block's output, one per use (block's ``uses``), in the order of the uses below.
        # Branch 1 (left co-diner)
        a0 = bn("bn_x1", img(batch["left"]))
        a1, a1_ = block("a1", a0, uses=2)
        a2, a2_ = block("a2", a1, uses=2)
        a3, a3_, a3__ = block("a3", a2, uses=3)
        # Branch 2 (right co-diner), interleaved with branch 1 (1-channel b0 broadcasts over channels)
        b0 = bn("bn_x2", img(batch["right"]))
        t = 2 if self.triplet else 1  # branch 3 uses b1, b2 and b3 too
        b1, *b1_ = block("b1", b0, a1_, a3, uses=t)
        b2, *b2_ = block("b2", b1, a2_, uses=t)
        b3, *b3_ = block("b3", b2, a3_, uses=2 * t - 1)
        # Branch 1 reduction: conv3x3(16w, s2, valid) -> pool -> BN -> conv1x1(8w, s2) -> pool -> BN
        r = bn("bn_ar1", maxpool2d(conv("conv_ar", a3__, f16, stride=2, padding="VALID"), pool))
        r = maxpool2d(conv("conv_ar2", r, f8, kernel=1, stride=2, padding="VALID"), pool)
        flats = [bn("bn_ar2", r)]
        # Branch 2 reduction: pool -> BN -> conv1x1(8w, s2) -> pool -> BN
        r = bn("bn_br1", maxpool2d(b3, pool))
        r = maxpool2d(conv("conv_br", r, f8, kernel=1, stride=2, padding="VALID"), pool)
        flats.append(bn("bn_br2", r))
        if self.triplet:
            # Branch 3 (target), interleaved with branch 2
            c0 = bn("bn_x3", img(batch["target"]))
            (c1,) = block("c1", c0, b1_[0], b3_[0])
            (c2,) = block("c2", c1, b2_[0])
            (c3,) = block("c3", c2, b3_[1])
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


def block_input(xs):
    """The sum of a block's inputs; a 1-channel input (the diner's BN'd window, b0 or c0) broadcast over the
    others' channels by :func:`~sonnet_jax.models.layers.channel_broadcast`."""
    c = max(x.shape[-1] for x in xs)
    total = None
    for x in xs:
        x = channel_broadcast(x, c) if x.shape[-1] == 1 and c > 1 else x
        total = x if total is None else total + x
    return total


def native_addends(xs):
    """A block's inputs as the native fused conv's addends (x, x2, xb): its input x (one channel: the native first
    conv's), x + x2, or (xb + x) + x2 with xb the 1-channel one first, summed inside the conv (sonnet_jax/ops/
    bnrelu.py :func:`~sonnet_jax.ops.bnrelu.conv_bn_relu`) in :func:`block_input`'s order; None for other inputs
    (their sum is made first)."""
    full = [x for x in xs if x.shape[-1] != 1]
    if len(xs) == 1:
        return xs[0], None, None
    if len(xs) == 2 and len(full) == 2:
        return xs[0], xs[1], None
    if len(xs) == 3 and xs[0].shape[-1] == 1 and len(full) == 2:
        return xs[1], xs[2], xs[0]
    return None


def _after_cotangent(tree, ct):
    """``tree`` plus zero times one element of ``ct``: the same values, computable only once ``ct`` is
    (a data dependence no XLA pass removes: x * 0 is not folded for floats)."""
    z = jnp.ravel(ct)[0] * 0
    return jax.tree_util.tree_map(lambda a: a + z.astype(a.dtype), tree)


def remat_block(mode: str, conv_mod: nn.Module, bn_mod: nn.Module):
    """``f(conv params, bn params, bn stats, xs) -> (BN(ReLU(conv(sum xs))), new bn stats)`` whose VJP
    keeps ``xs`` (and with mode "conv" the conv's output) and recomputes the rest in the backward pass.

    A ``jax.checkpoint`` (with any policy) saves no memory on XLA CPU: the CPU pipeline drops the
    optimisation barriers that keep the recomputation apart, and schedules it as soon as its inputs
    exist, during the forward pass, so every block's intermediates are live at once as without it
    (jax-ml/jax#19822; measured here: the same XLA plan and peak RSS, byte for byte). This VJP makes
    the recomputation's inputs depend on the block's incoming cotangent (:func:`_after_cotangent`), so
    it runs when the backward pass reaches the block, and its intermediates die with it."""

    def conv_f(pc, xs):
        return conv_mod.apply({"params": pc}, block_input(xs))

    def bn_f(pb, stats, y):
        out, upd = bn_mod.apply({"params": pb, "batch_stats": stats}, nn.relu(y), mutable=["batch_stats"])
        return out, upd["batch_stats"]

    def whole(pc, pb, stats, xs):
        return bn_f(pb, stats, conv_f(pc, xs))

    @jax.custom_vjp
    def f(pc, pb, stats, xs):
        return whole(pc, pb, stats, xs)

    def fwd(pc, pb, stats, xs):
        y = conv_f(pc, xs)
        out = bn_f(pb, stats, y)
        return out, (pc, pb, stats, xs, y if mode == "conv" else None)

    def bwd(res, ct):
        pc, pb, stats, xs, y = res
        xs, y = _after_cotangent((xs, y), ct[0])
        if y is None:  # "full": the whole block again, now that its cotangent exists
            return jax.vjp(whole, pc, pb, stats, xs)[1](ct)
        g_pb, g_stats, g_y = jax.vjp(bn_f, pb, stats, y)[1](ct)
        g_pc, g_xs = jax.vjp(conv_f, pc, xs)[1](g_y)
        return g_pc, g_pb, g_stats, g_xs

    f.defvjp(fwd, bwd)
    return f


def _dummy_batch(spec, B: int = 1) -> dict:
    z = jnp.zeros((B, spec.frames, spec.width), jnp.float32)
    return {"target": z, "left": z, "right": z, "bite": jnp.zeros((B, BITE_FEATURES), jnp.float32)}


def init(rng, cfg, spec, triplet: bool = True, conv: ConvSpec = ConvSpec()):
    """{"params", "batch_stats"} of a fresh model (Keras initialisers)."""
    check_spec(spec, cfg, triplet)
    v = SoNNET(cfg, spec, triplet, conv).init({"params": rng}, _dummy_batch(spec), train=False)
    return {"params": v["params"], "batch_stats": v["batch_stats"]}


def apply(
    variables,
    batch,
    *,
    cfg,
    spec,
    train: bool,
    rng=None,
    triplet: bool = True,
    conv: ConvSpec = ConvSpec(),
    remat: str = "off",
):
    """(logits (B,), new batch_stats): train=True normalises with batch moments, moves the running
    averages and applies dropout (needs ``rng``); train=False uses the running averages. ``remat``:
    the blocks' rematerialisation in a backward pass (the same values in every mode)."""
    if remat not in REMAT_MODES:
        raise ValueError(f"SoNNET remat must be one of {list(REMAT_MODES)}, got {remat!r}")
    module = SoNNET(cfg, spec, triplet, conv, remat)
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
