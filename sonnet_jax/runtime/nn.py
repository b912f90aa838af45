"""NumPy layers with the JAX models' semantics (sonnet_jax/ops/conv.py): NHWC, HWIO, Keras padding.

Everything here is plain numpy (no JAX): the robot-side runtime runs on it.
"""
from __future__ import annotations

import numpy as np

BN_EPS = 1e-3  # Keras BatchNormalization default, as the trainer uses


def out_size(n: int, k: int, s: int, padding: str) -> int:
    if padding == "same":
        return -(-n // s)
    return (n - k) // s + 1 if n >= k else 0


def _pads(n: int, k: int, s: int, padding: str) -> tuple[int, int]:
    if padding == "valid":
        return (0, 0)
    o = out_size(n, k, s, "same")
    total = max((o - 1) * s + k - n, 0)
    return (total // 2, total - total // 2)


def conv2d(x: np.ndarray, kernel: np.ndarray, bias: np.ndarray | None = None, *, stride=(1, 1),
           padding: str = "same", dilation=(1, 1)) -> np.ndarray:
    """(B, H, W, Cin) x (kh, kw, Cin, Cout) -> (B, Ho, Wo, Cout), TF/Keras "same"/"valid" rules."""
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
    ekh, ekw = (kh - 1) * dh + 1, (kw - 1) * dw + 1
    ho, wo = out_size(H, ekh, sh, padding), out_size(W, ekw, sw, padding)
    if ho <= 0 or wo <= 0:
        raise ValueError(f"conv2d: input {H}x{W} too small for kernel {kh}x{kw}, stride {stride}, padding {padding!r}")
    ph, pw = _pads(H, ekh, sh, padding), _pads(W, ekw, sw, padding)
    if ph != (0, 0) or pw != (0, 0):
        x = np.pad(x, ((0, 0), ph, pw, (0, 0)))
    y = None
    for i in range(kh):
        for j in range(kw):
            tap = x[:, i * dh: i * dh + sh * (ho - 1) + 1: sh, j * dw: j * dw + sw * (wo - 1) + 1: sw, :]
            t = tap @ kernel[i, j]
            y = t if y is None else y + t
    if bias is not None:
        y = y + bias
    return y


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0)


def batchnorm(x: np.ndarray, p: dict, s: dict, eps: float = BN_EPS) -> np.ndarray:
    """Inference-mode BN over the last axis with the running statistics."""
    inv = (1.0 / np.sqrt(s["var"] + eps)) * p["scale"]
    return x * inv + (p["bias"] - s["mean"] * inv)


def maxpool2d(x: np.ndarray, pool: int) -> np.ndarray:
    if pool == 1:
        return x
    b, h, w, c = x.shape
    ho, wo = h // pool, w // pool
    if ho <= 0 or wo <= 0:
        raise ValueError(f"maxpool {pool}x{pool}: input {h}x{w} too small")
    return x[:, :ho * pool, :wo * pool, :].reshape(b, ho, pool, wo, pool, c).max(axis=(2, 4))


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
