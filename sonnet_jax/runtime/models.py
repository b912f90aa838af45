"""NumPy forward passes (inference only) of Triplet/Couplet-SoNNET and Triplet/Couplet-TCN.

They mirror sonnet_jax/models/sonnet.py and sonnet_jax/models/tcn.py layer by layer, with the
same variable names, so a bundle's tensors plug in unchanged; both read the architecture facts
(filters, small-input rules, BN epsilon, variable shapes) from sonnet_jax.arch, and ``cfg`` is the
same :class:`sonnet_jax.config.ModelConfig` (a bundle's ``model.config``). Inference mode: BN uses
the running statistics, dropout is the identity.
"""

from __future__ import annotations

import numpy as np

from sonnet_jax.arch import BN_EPS, diners, is_sonnet, is_triplet, small_input_rules

from .nn import batchnorm, bn_affine, conv2d, dense, maxpool2d, relu


def forward(params: dict, stats: dict, batch: dict, cfg, spec, dtype=np.float32) -> np.ndarray:
    """Logits (B,) of model ``cfg.name`` (ModelConfig ``cfg``) on ``batch`` ({"target", "left",
    "right": (B, T, W), "bite": (B, 2)}, scaled as in training); ``spec`` gives ``frames``,
    ``width`` and ``use_bite`` (a FeatureSpec, or a Bundle), as the Flax models' ``apply``."""
    if is_sonnet(cfg.name):
        return sonnet_forward(params, stats, batch, cfg, spec, dtype)
    return tcn_forward(params, batch, cfg, spec, dtype)


def _windows(batch: dict, cfg, spec, dtype) -> list[np.ndarray]:
    out = []
    for n in diners(is_triplet(cfg.name)):
        x = np.asarray(batch[n], dtype)
        if x.ndim != 3 or x.shape[1:] != (spec.frames, spec.width):
            raise ValueError(f"expected diner windows (B, {spec.frames}, {spec.width}) for {n!r}, got {x.shape}")
        out.append(x)
    return out


def _bite(batch: dict, B: int, cfg, dtype) -> np.ndarray:
    """The repeated bite input ``[b0, b1] * gamma``, the features times cfg.bite_scale."""
    bite = np.asarray(batch["bite"], dtype).reshape(B, 2) * np.asarray(cfg.bite_scale, dtype)
    return np.tile(bite, (1, cfg.gamma))


def sonnet_forward(params: dict, stats: dict, batch: dict, cfg, spec, dtype=np.float32) -> np.ndarray:
    """Logits (B,) of Triplet-SoNNET or Couplet-SoNNET (:func:`forward`)."""
    p, s = params, stats
    pool = small_input_rules(spec.width)[1]
    triplet = is_triplet(cfg.name)

    def bn(name, x, inplace=True):  # in place on the fresh outputs of conv and pool
        return batchnorm(x, p[name], s[name], BN_EPS, inplace=inplace)

    def conv(name, x, stride=1, padding="same", bn_name=None):
        """relu(conv(x)), and the BN ``bn_name`` after it, fused into the conv's chunk loop."""
        aff = bn_affine(p[bn_name], s[bn_name], BN_EPS) if bn_name else None
        return conv2d(x, p[name]["kernel"], p[name]["bias"], stride=stride, padding=padding, relu=True, affine=aff)

    xs = dict(zip(diners(triplet), (x[..., None] for x in _windows(batch, cfg, spec, dtype))))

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
    if spec.use_bite:
        h.append(_bite(batch, B, cfg, dtype))
    h = np.concatenate(h, axis=-1)
    h = relu(dense(h, p["dense1"]))
    h = relu(dense(h, p["dense2"]))
    h = bn("bn_head", h)
    return dense(h, p["out"])[:, 0]


def _causal_conv1d(x: np.ndarray, q: dict, d: int) -> np.ndarray:
    """(B, T, Cin) causal dilated conv with a (k, 1, Cin, Cout) kernel -> (B, T, Cout): tap i reads the
    frame (k - 1 - i) d steps back (zeros before the window's start, never materialised)."""
    K = q["kernel"]
    k, (B, T, _) = K.shape[0], x.shape
    y = np.zeros((B, T, K.shape[3]), np.result_type(x.dtype, K.dtype))
    for i in range(k):
        lag = (k - 1 - i) * d
        if lag < T:
            y[:, lag:] += x[:, : T - lag] @ K[i, 0]
    return y + q["bias"]


def tcn_forward(params: dict, batch: dict, cfg, spec, dtype=np.float32) -> np.ndarray:
    """Logits (B,) of Triplet-TCN or Couplet-TCN (keras-tcn wiring, as tcn.py; :func:`forward`)."""
    x = np.concatenate(_windows(batch, cfg, spec, dtype), axis=-1)  # (B, T, C)
    skip = None
    for i, d in enumerate(cfg.tcn_dilations):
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
    if spec.use_bite:
        out = np.concatenate([out, _bite(batch, out.shape[0], cfg, dtype)], axis=-1)
    return dense(out, params["out"])[:, 0]
