"""Triplet-SoNNET and Couplet-SoNNET as pure functions (wiring of reference/models.md).

Each diner's window is a ``T x F x 1`` image (NHWC). Every conv is ReLU-activated and followed by
BN (Keras: ``BN(Conv2D(..., activation="relu")(x))``). Variables are plain dicts::

    {"params": {layer: {...}}, "batch_stats": {bn_layer: {"mean", "var"}}}

Layer names: ``bn_x{1,2,3}`` (input BNs), ``conv_{a,b,c}{1,2,3}`` / ``bn_{a,b,c}{1,2,3}`` (the
interleaved convs), ``conv_ar``/``bn_ar1``/``conv_ar2``/``bn_ar2`` (branch 1 reduction),
``bn_br1``/``conv_br``/``bn_br2`` (branch 2), ``conv_cr``/``bn_cr1``/``bn_cr2`` (branch 3), then
``dense1``, ``dense2``, ``bn_head``, ``out``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from sonnet_jax.ops.conv import conv2d, out_size

from .layers import batchnorm, bn_init, conv_init, dense, dense_init, dropout, maxpool2d


def filters(w: float) -> tuple[int, int, int]:
    """(32w, 16w, 8w), rounded, at least 1."""
    return tuple(max(1, int(round(base * w))) for base in (32, 16, 8))


def small_input_rules(F: int) -> tuple[int, int]:
    """(kernel size of the '3x3' convs, pool size) for feature width F (models.md)."""
    k = 1 if F <= 4 else 3
    pool = 1 if F <= 5 else 2
    return k, pool


def _red_shapes(T: int, F: int, k: int, pool: int):
    """Spatial sizes after each reduction step, per branch. Raises ValueError on empty dims."""
    def conv(hw, kk, s, pad):
        return tuple(out_size(n, kk, s, pad) for n in hw)

    def pl(hw):
        return tuple(n // pool for n in hw)

    hw = (T, F)
    a = pl(conv(pl(conv(hw, k, 2, "valid")), 1, 2, "valid"))
    b = pl(conv(pl(hw), 1, 2, "valid"))
    c = pl(pl(conv(hw, k, 2, "valid")))
    return {"a": a, "b": b, "c": c}


def check_spec(spec, cfg, triplet: bool = True) -> dict:
    """Flattened widths of each branch; ValueError naming the spec when a dim would be empty."""
    T, F = spec.frames, spec.width
    k, pool = small_input_rules(F)
    shapes = _red_shapes(T, F, k, pool)
    used = ("a", "b", "c") if triplet else ("a", "b")
    for br in used:
        if min(shapes[br]) <= 0:
            raise ValueError(f"SoNNET input too small: window {T} frames x {F} features (spec groups "
                             f"{spec.groups}, fps {spec.fps}) gives an empty branch-{br} map {shapes[br]} "
                             f"(kernel {k}, pool {pool}); use more frames or features")
    f32, f16, f8 = filters(cfg.w)
    return {"a": shapes["a"][0] * shapes["a"][1] * f8, "b": shapes["b"][0] * shapes["b"][1] * f8,
            "c": shapes["c"][0] * shapes["c"][1] * f16 if triplet else 0}


def _bite_width(spec, cfg) -> int:
    return 2 * cfg.gamma if spec.use_bite else 0


def init(rng, cfg, spec, triplet: bool = True):
    flat = check_spec(spec, cfg, triplet)
    k, _ = small_input_rules(spec.width)
    f32, f16, f8 = filters(cfg.w)
    params, stats = {}, {}
    keys = iter(jax.random.split(rng, 32))

    def add_bn(name, c):
        params[name], stats[name] = bn_init(c)

    def add_conv(name, kk, cin, cout):
        params[name] = conv_init(next(keys), kk, kk, cin, cout)

    branches = ("a", "b", "c") if triplet else ("a", "b")
    for i, br in enumerate(branches, 1):
        add_bn(f"bn_x{i}", 1)
        for j in (1, 2, 3):
            add_conv(f"conv_{br}{j}", k, 1 if j == 1 and br == "a" else f32, f32)
            add_bn(f"bn_{br}{j}", f32)
    # Branch 1 reduction: conv3x3(16w, s2, valid) -> pool -> BN -> conv1x1(8w, s2) -> pool -> BN
    add_conv("conv_ar", k, f32, f16); add_bn("bn_ar1", f16)
    add_conv("conv_ar2", 1, f16, f8); add_bn("bn_ar2", f8)
    # Branch 2 reduction: pool -> BN -> conv1x1(8w, s2) -> pool -> BN
    add_bn("bn_br1", f32); add_conv("conv_br", 1, f32, f8); add_bn("bn_br2", f8)
    if triplet:
        # Branch 3 reduction: conv3x3(16w, s2, valid) -> pool -> BN -> pool -> BN
        add_conv("conv_cr", k, f32, f16); add_bn("bn_cr1", f16); add_bn("bn_cr2", f16)
    head_in = flat["a"] + flat["b"] + flat["c"] + _bite_width(spec, cfg)
    params["dense1"] = dense_init(next(keys), head_in, 32)
    params["dense2"] = dense_init(next(keys), 32, 8)
    add_bn("bn_head", 8)
    params["out"] = dense_init(next(keys), 8, 1)
    return {"params": params, "batch_stats": stats}


def apply(variables, batch, *, cfg, spec, train: bool, rng=None, triplet: bool = True):
    p, s = variables["params"], variables["batch_stats"]
    impl = cfg.conv_impl
    check_spec(spec, cfg, triplet)
    _, pool = small_input_rules(spec.width)
    new_stats = {}

    def bn(name, x):
        y, new_stats[name] = batchnorm(p[name], s[name], x, train, momentum=cfg.bn_momentum)
        return y

    def conv(name, x, stride=1, padding="same"):
        q = p[name]
        return jax.nn.relu(conv2d(x, q["kernel"], q["bias"], stride=stride, padding=padding, impl=impl,
                                  precision=cfg.conv_precision))

    def img(x):
        x = jnp.asarray(x, jnp.float32)
        if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
            raise ValueError(f"SoNNET expects diner windows (B, {spec.frames}, {spec.width}), got {x.shape}")
        return x[..., None]

    # Branch 1 (left co-diner)
    a0 = bn("bn_x1", img(batch["left"]))
    a1 = bn("bn_a1", conv("conv_a1", a0))
    a2 = bn("bn_a2", conv("conv_a2", a1))
    a3 = bn("bn_a3", conv("conv_a3", a2))
    # Branch 2 (right co-diner), interleaved with branch 1 (1-channel b0 broadcasts over channels)
    b0 = bn("bn_x2", img(batch["right"]))
    b1 = bn("bn_b1", conv("conv_b1", b0 + a1 + a3))
    b2 = bn("bn_b2", conv("conv_b2", b1 + a2))
    b3 = bn("bn_b3", conv("conv_b3", b2 + a3))

    r = maxpool2d(conv("conv_ar", a3, 2, "valid"), pool)
    r = bn("bn_ar1", r)
    r = maxpool2d(conv("conv_ar2", r, 2, "valid"), pool)
    flats = [bn("bn_ar2", r)]

    r = bn("bn_br1", maxpool2d(b3, pool))
    r = maxpool2d(conv("conv_br", r, 2, "valid"), pool)
    flats.append(bn("bn_br2", r))

    if triplet:
        # Branch 3 (target), interleaved with branch 2
        c0 = bn("bn_x3", img(batch["target"]))
        c1 = bn("bn_c1", conv("conv_c1", c0 + b1 + b3))
        c2 = bn("bn_c2", conv("conv_c2", c1 + b2))
        c3 = bn("bn_c3", conv("conv_c3", c2 + b3))
        r = bn("bn_cr1", maxpool2d(conv("conv_cr", c3, 2, "valid"), pool))
        flats.append(bn("bn_cr2", maxpool2d(r, pool)))

    B = flats[0].shape[0]
    h = [f.reshape(B, -1) for f in flats]
    if spec.use_bite:
        bite = jnp.asarray(batch["bite"], jnp.float32) * jnp.asarray(cfg.bite_scale, jnp.float32)
        h.append(jnp.tile(bite, (1, cfg.gamma)))  # [b0, b1, b0, b1, ...] gamma times
    h = jnp.concatenate(h, axis=-1)
    r1 = r2 = None
    if train and cfg.dropout > 0:
        if rng is None:
            raise ValueError("SoNNET apply(train=True) needs rng for dropout")
        r1, r2 = jax.random.split(rng)
    h = dropout(jax.nn.relu(dense(p["dense1"], h)), cfg.dropout, r1, train)
    h = dropout(jax.nn.relu(dense(p["dense2"], h)), cfg.dropout, r2, train)
    h = bn("bn_head", h)
    logits = dense(p["out"], h)[:, 0]
    return logits, new_stats


def l2_penalty(params, cfg):
    """cfg.l2 * sum of squares of every conv kernel and bias (models.md: L2 on the convs only)."""
    tot = jnp.float32(0.0)
    for name, q in params.items():
        if name.startswith("conv_"):
            tot = tot + jnp.sum(jnp.square(q["kernel"])) + jnp.sum(jnp.square(q["bias"]))
    return cfg.l2 * tot
