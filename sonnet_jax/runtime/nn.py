"""NumPy layers with the JAX models' semantics (sonnet_jax/ops/conv.py): NHWC, HWIO, Keras padding.

Everything here is plain numpy (no JAX): the robot-side runtime runs on it. Output sizes, pads and
the BN epsilon are sonnet_jax.arch's.
"""

from __future__ import annotations

import numpy as np

from sonnet_jax.arch import BN_EPS, conv_axis, pool_output

# im2col working set per chunk of output rows: small enough to stay in a core's L2 cache
IM2COL_CHUNK_BYTES = 1 << 20


def conv2d(
    x: np.ndarray,
    kernel: np.ndarray,
    bias: np.ndarray | None = None,
    *,
    stride=(1, 1),
    padding: str = "same",
    dilation=(1, 1),
    relu: bool = False,
    affine=None,
) -> np.ndarray:
    """(B, H, W, Cin) x (kh, kw, Cin, Cout) -> (B, Ho, Wo, Cout), TF/Keras "same"/"valid" rules.

    im2col by chunks of output rows: the (rows x Wo, kh * kw * Cin) patch matrix of a chunk (about
    ``IM2COL_CHUNK_BYTES``) times the (kh * kw * Cin, Cout) kernel, one matrix product per chunk,
    written into the output in place (float32 accumulation in BLAS). The epilogue runs on each
    chunk while it is in cache: + bias, then ReLU (``relu``), then ``y * scale + shift``
    (``affine=(scale, shift)``, an inference BN: ``bn_affine``)."""
    if isinstance(stride, int):
        stride = (stride, stride)
    if isinstance(dilation, int):
        dilation = (dilation, dilation)
    B, H, W, C = x.shape
    kh, kw, cin, cout = kernel.shape
    if cin != C:
        raise ValueError(f"conv2d channel mismatch: input has {C} channels, kernel expects {cin}")
    sh, sw = stride
    dh, dw = dilation
    (ho, ph), (wo, pw) = conv_axis(H, kh, sh, padding, dh), conv_axis(W, kw, sw, padding, dw)
    if ho <= 0 or wo <= 0:
        raise ValueError(f"conv2d: input {H}x{W} too small for kernel {kh}x{kw}, stride {stride}, padding {padding!r}")
    if ph != (0, 0) or pw != (0, 0):
        xp = np.zeros((B, H + sum(ph), W + sum(pw), C), x.dtype)
        xp[:, ph[0] : ph[0] + H, pw[0] : pw[0] + W] = x
        x = xp
    dtype = np.result_type(x.dtype, kernel.dtype)
    kk = kh * kw * C
    kmat = np.ascontiguousarray(kernel.reshape(kk, cout), dtype)
    y = np.empty((B, ho, wo, cout), dtype)

    def epilogue(c):
        if bias is not None:
            c += bias
        if relu:
            np.maximum(c, 0, out=c)
        if affine is not None:
            c *= affine[0]
            c += affine[1]

    if kh == kw == 1 and sh == sw == 1:
        np.matmul(x.reshape(B * ho * wo, C), kmat, out=y.reshape(B * ho * wo, cout))
        epilogue(y)
    else:
        rows = max(1, min(ho, IM2COL_CHUNK_BYTES // max(1, wo * kk * x.dtype.itemsize)))
        patches = np.empty((rows, wo, kh, kw, C), x.dtype)
        for b in range(B):
            for r0 in range(0, ho, rows):
                n = min(ho, r0 + rows) - r0
                for i in range(kh):
                    h0 = r0 * sh + i * dh
                    for j in range(kw):
                        w0 = j * dw
                        patches[:n, :, i, j, :] = x[
                            b, h0 : h0 + sh * (n - 1) + 1 : sh, w0 : w0 + sw * (wo - 1) + 1 : sw
                        ]
                out = y[b, r0 : r0 + n].reshape(n * wo, cout)
                np.matmul(patches[:n].reshape(n * wo, kk), kmat, out=out)
                epilogue(out)
    return y


def relu(x: np.ndarray, inplace: bool = False) -> np.ndarray:
    return np.maximum(x, 0, out=x) if inplace else np.maximum(x, 0)


def bn_affine(p: dict, s: dict, eps: float = BN_EPS) -> tuple[np.ndarray, np.ndarray]:
    """(scale, shift) of inference-mode BN: x * scale + shift."""
    inv = (1.0 / np.sqrt(s["var"] + eps)) * p["scale"]
    return inv, p["bias"] - s["mean"] * inv


def batchnorm(x: np.ndarray, p: dict, s: dict, eps: float = BN_EPS, inplace: bool = False) -> np.ndarray:
    """Inference-mode BN over the last axis with the running statistics (``inplace``: overwrite x)."""
    inv, shift = bn_affine(p, s, eps)
    if not inplace:
        return x * inv + shift
    x *= inv
    x += shift
    return x


def maxpool2d(x: np.ndarray, pool: int) -> np.ndarray:
    if pool == 1:
        return x
    b, h, w, c = x.shape
    ho, wo = pool_output(h, w, pool)
    return x[:, : ho * pool, : wo * pool, :].reshape(b, ho, pool, wo, pool, c).max(axis=(2, 4))


def dense(x: np.ndarray, p: dict) -> np.ndarray:
    return x @ p["kernel"] + p["bias"]


def sigmoid(z: np.ndarray) -> np.ndarray:
    z = np.asarray(z, np.float64)
    out = np.empty_like(z)
    pos = z >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-z[pos]))
    e = np.exp(z[~pos])
    out[~pos] = e / (1.0 + e)
    return out
