"""NumPy forward passes (inference only) of Triplet/Couplet-SoNNET and Triplet/Couplet-TCN.

They mirror sonnet_jax/models/sonnet.py and sonnet_jax/models/tcn.py layer by layer, with the
same variable names, so a bundle's tensors plug in unchanged. Inference mode: BN uses the running
statistics, dropout is the identity.
"""

from __future__ import annotations

import numpy as np

from .nn import BN_EPS, batchnorm, bn_affine, conv2d, dense, maxpool2d, out_size, relu

MODEL_NAMES = ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn")


def small_input_rules(F: int) -> tuple[int, int]:
    """(kernel of the '3x3' convs, pool size) for feature width F (as sonnet.small_input_rules)."""
    return (1 if F <= 4 else 3), (1 if F <= 5 else 2)


def sonnet_filters(w: float) -> tuple[int, int, int]:
    """(32w, 16w, 8w), rounded, at least 1 (as sonnet.filters)."""
    return tuple(max(1, int(round(base * w))) for base in (32, 16, 8))


def _sonnet_flat(frames: int, width: int, f16: int, f8: int, triplet: bool) -> tuple[int, int, int]:
    """Flattened widths of the three branches' reductions (as sonnet.check_spec)."""
    k, pool = small_input_rules(width)

    def conv(hw, kk):
        return tuple(out_size(n, kk, 2, "valid") for n in hw)

    def pl(hw):
        return tuple(n // pool for n in hw)

    hw = (frames, width)
    a, b, c = pl(conv(pl(conv(hw, k)), 1)), pl(conv(pl(hw), 1)), pl(pl(conv(hw, k)))
    if min(a + b + (c if triplet else (1,))) <= 0:
        raise ValueError(f"SoNNET input too small: {frames} frames x {width} features")
    return a[0] * a[1] * f8, b[0] * b[1] * f8, (c[0] * c[1] * f16 if triplet else 0)


def expected_shapes(name: str, config: dict, *, frames: int, width: int, use_bite: bool) -> dict[str, tuple]:
    """Every tensor a bundle of model ``name`` with ModelConfig dict ``config`` holds, with its shape
    ("params/conv_a1/kernel": (3, 3, 1, 64), ..., "scaler/lo": (3, width)); mirrors the JAX models'
    init (sonnet_jax/models/sonnet.py and tcn.py)."""
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}")
    triplet = name.startswith("triplet")
    gamma = int(config["gamma"])
    bite = 2 * gamma if use_bite else 0
    out: dict[str, tuple] = {"scaler/lo": (3, width), "scaler/hi": (3, width)}

    def bn(n, c):
        out[f"params/{n}/scale"] = out[f"params/{n}/bias"] = (c,)
        out[f"batch_stats/{n}/mean"] = out[f"batch_stats/{n}/var"] = (c,)

    def lin(n, shape):
        out[f"params/{n}/kernel"] = tuple(shape)
        out[f"params/{n}/bias"] = (shape[-1],)

    if "sonnet" in name:
        k, _ = small_input_rules(width)
        f32, f16, f8 = sonnet_filters(float(config["w"]))
        for i, br in enumerate(("a", "b", "c") if triplet else ("a", "b"), 1):
            bn(f"bn_x{i}", 1)
            for j in (1, 2, 3):
                lin(f"conv_{br}{j}", (k, k, 1 if (j == 1 and br == "a") else f32, f32))
                bn(f"bn_{br}{j}", f32)
        lin("conv_ar", (k, k, f32, f16))
        bn("bn_ar1", f16)
        lin("conv_ar2", (1, 1, f16, f8))
        bn("bn_ar2", f8)
        bn("bn_br1", f32)
        lin("conv_br", (1, 1, f32, f8))
        bn("bn_br2", f8)
        if triplet:
            lin("conv_cr", (k, k, f32, f16))
            bn("bn_cr1", f16)
            bn("bn_cr2", f16)
        lin("dense1", (sum(_sonnet_flat(frames, width, f16, f8, triplet)) + bite, 32))
        lin("dense2", (32, 8))
        bn("bn_head", 8)
        lin("out", (8, 1))
    else:
        nf, kk = int(config["tcn_filters"]), int(config["tcn_kernel"])
        cin = width * (3 if triplet else 2)
        for i, _ in enumerate(config["tcn_dilations"]):
            lin(f"block{i}/conv0", (kk, 1, cin, nf))
            lin(f"block{i}/conv1", (kk, 1, nf, nf))
            if cin != nf:
                lin(f"block{i}/match", (1, 1, cin, nf))
            cin = nf
        lin("out", (nf + bite, 1))
    return out


def _windows(batch: dict, names, frames: int, width: int, dtype) -> list[np.ndarray]:
    out = []
    for n in names:
        x = np.asarray(batch[n], dtype)
        if x.ndim != 3 or x.shape[1:] != (frames, width):
            raise ValueError(f"expected diner windows (B, {frames}, {width}) for {n!r}, got {x.shape}")
        out.append(x)
    return out


def _bite(batch: dict, B: int, bite_scale, dtype) -> np.ndarray:
    """(B, 2) bite features times the model's bite_scale (ModelConfig.bite_scale)."""
    return np.asarray(batch["bite"], dtype).reshape(B, 2) * np.asarray(bite_scale, dtype)


def sonnet_forward(
    params: dict,
    stats: dict,
    batch: dict,
    *,
    gamma: int,
    frames: int,
    width: int,
    use_bite: bool,
    triplet: bool,
    pool: int | None = None,
    bn_eps: float = BN_EPS,
    bite_scale=(1.0, 1.0),
    dtype=np.float32,
) -> np.ndarray:
    """Logits (B,) of Triplet-SoNNET (triplet=True) or Couplet-SoNNET."""
    p, s = params, stats
    if pool is None:
        pool = small_input_rules(width)[1]

    def bn(name, x, inplace=True):  # in place on the fresh outputs of conv and pool
        return batchnorm(x, p[name], s[name], bn_eps, inplace=inplace)

    def conv(name, x, stride=1, padding="same", bn_name=None):
        """relu(conv(x)), and the BN ``bn_name`` after it, fused into the conv's chunk loop."""
        aff = bn_affine(p[bn_name], s[bn_name], bn_eps) if bn_name else None
        return conv2d(x, p[name]["kernel"], p[name]["bias"], stride=stride, padding=padding, relu=True, affine=aff)

    names = ("target", "left", "right") if triplet else ("left", "right")
    xs = dict(zip(names, (x[..., None] for x in _windows(batch, names, frames, width, dtype))))

    a0 = bn("bn_x1", xs["left"], False)
    a1 = conv("conv_a1", a0, bn_name="bn_a1")
    a2 = conv("conv_a2", a1, bn_name="bn_a2")
    a3 = conv("conv_a3", a2, bn_name="bn_a3")
    b0 = bn("bn_x2", xs["right"], False)
    b1 = conv("conv_b1", b0 + a1 + a3, bn_name="bn_b1")
    b2 = conv("conv_b2", b1 + a2, bn_name="bn_b2")
    b3 = conv("conv_b3", b2 + a3, bn_name="bn_b3")

    r = bn("bn_ar1", maxpool2d(conv("conv_ar", a3, 2, "valid"), pool))
    flats = [bn("bn_ar2", maxpool2d(conv("conv_ar2", r, 2, "valid"), pool))]
    r = bn("bn_br1", maxpool2d(b3, pool), pool > 1)  # pool 1 returns b3 itself, which branch 3 reads
    flats.append(bn("bn_br2", maxpool2d(conv("conv_br", r, 2, "valid"), pool)))
    if triplet:
        c0 = bn("bn_x3", xs["target"], False)
        c1 = conv("conv_c1", c0 + b1 + b3, bn_name="bn_c1")
        c2 = conv("conv_c2", c1 + b2, bn_name="bn_c2")
        c3 = conv("conv_c3", c2 + b3, bn_name="bn_c3")
        r = bn("bn_cr1", maxpool2d(conv("conv_cr", c3, 2, "valid"), pool))
        flats.append(bn("bn_cr2", maxpool2d(r, pool)))
    B = flats[0].shape[0]
    h = [f.reshape(B, -1) for f in flats]
    if use_bite:
        h.append(np.tile(_bite(batch, B, bite_scale, dtype), (1, gamma)))
    h = np.concatenate(h, axis=-1)
    h = relu(dense(h, p["dense1"]))
    h = relu(dense(h, p["dense2"]))
    h = bn("bn_head", h)
    return dense(h, p["out"])[:, 0]


def _causal_conv1d(x: np.ndarray, q: dict, d: int) -> np.ndarray:
    """(B, T, Cin) causal dilated conv with a (k, 1, Cin, Cout) kernel -> (B, T, Cout)."""
    K = q["kernel"]
    k, T = K.shape[0], x.shape[1]
    xp = np.pad(x, ((0, 0), ((k - 1) * d, 0), (0, 0)))
    y = None
    for i in range(k):
        t = xp[:, i * d : i * d + T, :] @ K[i, 0]
        y = t if y is None else y + t
    return y + q["bias"]


def tcn_forward(
    params: dict,
    batch: dict,
    *,
    gamma: int,
    frames: int,
    width: int,
    use_bite: bool,
    triplet: bool,
    dilations,
    bite_scale=(1.0, 1.0),
    dtype=np.float32,
) -> np.ndarray:
    """Logits (B,) of Triplet-TCN (triplet=True) or Couplet-TCN (keras-tcn wiring, as tcn.py)."""
    names = ("target", "left", "right") if triplet else ("left", "right")
    x = np.concatenate(_windows(batch, names, frames, width, dtype), axis=-1)  # (B, T, C)
    skip = None
    for i, d in enumerate(dilations):
        blk = params[f"block{i}"]
        d = int(d)
        h = relu(_causal_conv1d(x, blk["conv0"], d))
        h = relu(_causal_conv1d(h, blk["conv1"], d))
        res = x
        if "match" in blk:
            m = blk["match"]
            res = x @ m["kernel"][0, 0] + m["bias"]
        x = relu(res + h)
        skip = h if skip is None else skip + h
    out = skip[:, -1, :]
    if use_bite:
        B = out.shape[0]
        out = np.concatenate([out, np.tile(_bite(batch, B, bite_scale, dtype), (1, gamma))], axis=-1)
    return dense(out, params["out"])[:, 0]
