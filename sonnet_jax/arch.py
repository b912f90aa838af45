"""The architecture facts of the four neural models, in one place, without JAX.

The Flax modules (``sonnet_jax/models/``), the convolution formulations' shape rules
(``sonnet_jax/ops/conv.py``), the exporter (``sonnet_jax/deploy/``) and the numpy runtime
(``sonnet_jax/runtime/``) all read them from here:

- the model names and their input diners (:data:`MODEL_NAMES`, :func:`diners`);
- Keras' BatchNormalization constants (:data:`BN_EPS`, :data:`BN_MOMENTUM`);
- conv and pool output sizes and "same" pads (:func:`out_size`, :func:`pads`, :func:`conv_axis`,
  :func:`pool_size`, :func:`pool_output`), Keras/TF rules;
- the SoNNET's filter widths, small-input rules and branch map sizes (:func:`sonnet_filters`,
  :func:`small_input_rules`, :func:`sonnet_branch_maps`, :func:`sonnet_flat_widths`);
- the TCN's receptive field (:func:`tcn_receptive_field`);
- every variable a model holds, with its shape, derived from the ModelConfig and the input size
  (:func:`param_shapes`): what the runtime checks a bundle's tensors against, and what
  ``tests/test_bundle_safety.py`` checks against the Flax modules' init.

``cfg`` below is a :class:`sonnet_jax.config.ModelConfig` (any object with its attributes).
Standard library only: importing this never imports numpy, jax or flax.
"""

from __future__ import annotations

MODEL_NAMES = ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn")
DINERS = ("target", "left", "right")  # the diner slots of a window, in the cache's order
BN_EPS = 1e-3  # Keras BatchNormalization defaults, as the trainer and the runtime use them
BN_MOMENTUM = 0.99
BITE_FEATURES = 2  # (time since the last bite, number of bites), repeated gamma times
SONNET_HEAD = (32, 8)  # units of the SoNNET's two hidden Dense layers (dense1, dense2)


def check_name(name: str) -> str:
    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; choose from {MODEL_NAMES}")
    return name


def is_triplet(name: str) -> bool:
    """Triplet models read the target's frames; Couplet models the two co-diners' only."""
    return check_name(name).startswith("triplet")


def is_sonnet(name: str) -> bool:
    return check_name(name).endswith("sonnet")


def diners(triplet: bool) -> tuple[str, ...]:
    """The diner windows a model reads, in the order it concatenates them."""
    return DINERS if triplet else DINERS[1:]


# ------------------------------------------------------------------------------------------ conv geometry


def out_size(n: int, k: int, s: int, padding: str) -> int:
    """Output length of a conv/pool along one axis (Keras/TF rules; ``k`` the dilated extent)."""
    p = padding.lower()
    if p == "same":
        return -(-n // s)
    if p == "valid":
        return (n - k) // s + 1 if n >= k else 0
    raise ValueError(f"padding must be 'same' or 'valid', got {padding!r}")


def pads(n: int, k: int, s: int, padding: str) -> tuple[int, int]:
    """(before, after) zero padding of one axis: "same" puts the odd row or column after."""
    if padding.lower() == "valid":
        return (0, 0)
    o = out_size(n, k, s, "same")
    total = max((o - 1) * s + k - n, 0)
    return (total // 2, total - total // 2)


def conv_axis(n: int, k: int, s: int, padding: str, dilation: int = 1) -> tuple[int, tuple[int, int]]:
    """(output length, pads) of a conv of kernel ``k`` dilated by ``dilation`` along one axis."""
    ek = (k - 1) * dilation + 1
    return out_size(n, ek, s, padding), pads(n, ek, s, padding)


def conv_flops(x_shape, kernel_shape, stride=1, padding="same") -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward NHWC x HWIO conv; ``stride`` an int or pair."""
    sh, sw = (stride, stride) if isinstance(stride, int) else tuple(int(v) for v in stride)
    kh, kw, cin, cout = kernel_shape
    ho, wo = out_size(x_shape[1], kh, sh, padding), out_size(x_shape[2], kw, sw, padding)
    return 2 * x_shape[0] * ho * wo * kh * kw * cin * cout


def pool_size(n: int, pool: int) -> int:
    """Output length of MaxPooling(pool) (stride pool, "valid")."""
    return n // pool


def pool_output(h: int, w: int, pool: int) -> tuple[int, int]:
    """(height, width) after MaxPooling2D(pool); ValueError when the map would be empty."""
    ho, wo = pool_size(h, pool), pool_size(w, pool)
    if ho <= 0 or wo <= 0:
        raise ValueError(f"maxpool {pool}x{pool}: input {h}x{w} too small")
    return ho, wo


# ------------------------------------------------------------------------------------------ SoNNET


def sonnet_filters(w: float) -> tuple[int, int, int]:
    """(32w, 16w, 8w), rounded, at least 1."""
    return tuple(max(1, int(round(base * w))) for base in (32, 16, 8))


def small_input_rules(width: int) -> tuple[int, int]:
    """(kernel size of the '3x3' convs, pool size) for feature width ``width`` (docs/models.md)."""
    return (1 if width <= 4 else 3), (1 if width <= 5 else 2)


def sonnet_branch_maps(frames: int, width: int) -> dict[str, tuple[int, int]]:
    """Spatial size of each branch's map after its reduction (a, b: co-diners; c: the target)."""
    k, pool = small_input_rules(width)

    def conv(hw, kk):  # the reductions' convs: stride 2, "valid"
        return tuple(out_size(n, kk, 2, "valid") for n in hw)

    def pl(hw):
        return tuple(pool_size(n, pool) for n in hw)

    hw = (frames, width)
    return {"a": pl(conv(pl(conv(hw, k)), 1)), "b": pl(conv(pl(hw), 1)), "c": pl(pl(conv(hw, k)))}


def sonnet_flat_widths(frames: int, width: int, w: float, triplet: bool, where: str = "") -> dict[str, int]:
    """Flattened width of each branch's reduction (c: 0 for Couplet); ValueError when a map is empty
    (``where`` describes the input in the message)."""
    maps = sonnet_branch_maps(frames, width)
    k, pool = small_input_rules(width)
    for br in ("a", "b", "c") if triplet else ("a", "b"):
        if min(maps[br]) <= 0:
            raise ValueError(
                f"SoNNET input too small: window {frames} frames x {width} features{where} gives an empty "
                f"branch-{br} map {maps[br]} (kernel {k}, pool {pool}); use more frames or features"
            )
    _, f16, f8 = sonnet_filters(w)
    a, b, c = maps["a"], maps["b"], maps["c"]
    return {"a": a[0] * a[1] * f8, "b": b[0] * b[1] * f8, "c": c[0] * c[1] * f16 if triplet else 0}


# ------------------------------------------------------------------------------------------ TCN


def tcn_receptive_field(cfg) -> int:
    """Frames that reach the last step: 1 + 2 (k - 1) sum(dilations) (two convs per block)."""
    return 1 + 2 * (cfg.tcn_kernel - 1) * sum(cfg.tcn_dilations)


# ------------------------------------------------------------------------------------------ variables


def bite_width(cfg, use_bite: bool) -> int:
    """Width of the repeated bite input ``[b0, b1] * gamma`` (0 without bite features)."""
    return BITE_FEATURES * int(cfg.gamma) if use_bite else 0


def param_shapes(cfg, *, frames: int, width: int, use_bite: bool) -> dict[str, tuple[int, ...]]:
    """Every variable of model ``cfg.name`` with config ``cfg`` on (frames x width) windows, flattened
    as a bundle stores them: ``{"params/conv_a1/kernel": (3, 3, 1, 64), ..., "batch_stats/bn_x1/mean":
    (1,), ...}``. Equal to the Flax modules' init (tests/test_bundle_safety.py)."""
    name = cfg.name
    triplet = is_triplet(name)
    bite = bite_width(cfg, use_bite)
    out: dict[str, tuple[int, ...]] = {}

    def bn(n, c):
        out[f"params/{n}/scale"] = out[f"params/{n}/bias"] = (c,)
        out[f"batch_stats/{n}/mean"] = out[f"batch_stats/{n}/var"] = (c,)

    def lin(n, shape):
        out[f"params/{n}/kernel"] = tuple(shape)
        out[f"params/{n}/bias"] = (shape[-1],)

    if is_sonnet(name):
        k, _ = small_input_rules(width)
        f32, f16, f8 = sonnet_filters(float(cfg.w))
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
        flat = sum(sonnet_flat_widths(frames, width, float(cfg.w), triplet).values())
        h1, h2 = SONNET_HEAD
        lin("dense1", (flat + bite, h1))
        lin("dense2", (h1, h2))
        bn("bn_head", h2)
        lin("out", (h2, 1))
    else:
        nf, kk = int(cfg.tcn_filters), int(cfg.tcn_kernel)
        cin = width * len(diners(triplet))
        for i, _ in enumerate(cfg.tcn_dilations):
            lin(f"block{i}/conv0", (kk, 1, cin, nf))
            lin(f"block{i}/conv1", (kk, 1, nf, nf))
            if cin != nf:
                lin(f"block{i}/match", (1, 1, cin, nf))
            cin = nf
        lin("out", (nf + bite, 1))
    return out


# ------------------------------------------------------------------------------------ input scaler

SCALER_GRANULARITIES = ("column", "frame-column")


def scaler_shape(granularity: str, *, frames: int, width: int) -> tuple[int, ...]:
    """The shape of ``scaler/lo`` and ``scaler/hi``: one row per diner slot, one min/max per column
    ("column": (3, width)) or per (frame, column) ("frame-column": (3, frames, width), the reference
    TCN's scaler on the flattened window)."""
    return (3, width) if granularity == "column" else (3, frames, width)
