"""Winograd convolutions F(2x2, 3x3) and F(4x4, 3x3) as pure XLA ops: a comparison for the benchmarks.

Not a formulation of the package (``exec.conv_impl`` has ``winograd_native``, the native kernels of
the same algorithm); ``python -m benchmarks.bench_winograd`` times it beside them and
``tests/test_winograd.py`` checks it against ``lax.conv_general_dilated``.

Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks" (2016). A 3x3 stride-1 conv is
computed on ``m x m`` output tiles from ``(m+2) x (m+2)`` input tiles:

    Y_tile = A^T [ (G g G^T) (.) (B^T d B) ] A

summed over input channels. With the transforms written out here that is

1. the input transform ``V = B^T d B`` of every tile, as linear combinations of strided slices of the
   padded input (separable: rows first, then columns; XLA fuses them into a few loops);
2. one batched matmul over the ``(m+2)^2`` transform points, ``M[p] = V[p] @ U[p]`` with
   ``V[p]: (tiles, Cin)`` and ``U[p] = (G g G^T)[p]: (Cin, Cout)``: the tile count (batch x tile
   rows x tile columns) is the matmul's M dimension, so each point is one large GEMM;
3. the output transform ``A^T M A`` back to ``m x m`` pixels per tile, cropped to the output size.

Multiplications in the matmuls: ``(m+2)^2 / (9 m^2)`` of direct convolution's, i.e. 1/2.25 for
F(2x2, 3x3) and 1/4 for F(4x4, 3x3). Every step is a linear map of jnp ops, so autodiff gives the
backward pass in the same reduced form (the input gradient is a Winograd correlation with the
transposed transforms, the kernel gradient one ``V[p]^T dM[p]`` GEMM per point, contracting over the
tiles), and ``jax.vmap`` over folds turns the fold axis into a batch dimension of those GEMMs.
The transformed input (2.25x the input's size for F4, 4x for F2) is kept for the backward pass;
``conv3x3(..., remat=True)`` recomputes it there instead (``jax.checkpoint``), which saves that memory
at the cost of one more input transform (measured about 1.35x slower forward + backward at the
paper window, B = 8, on the 2-core AMD EPYC box).

Only 3x3 kernels, stride 1, no dilation (:func:`applicable`). fp32 rounding: F(2x2) is as exact as direct convolution;
F(4x4)'s transforms have entries up to 8 and 1/24, which costs about one decimal digit
(tests/test_winograd.py bounds both against ``lax.conv_general_dilated``).
"""

from __future__ import annotations

from fractions import Fraction as Fr
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sonnet_jax.arch import conv_axis

TILES = (2, 4)  # supported output tile sizes m of F(m x m, 3 x 3)
DEFAULT_TILE = 4

# (B^T, G, A^T) of F(m, 3), exact rationals (Lavin and Gray 2016, section 4)
_MATS = {
    2: (
        [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]],
        [[1, 0, 0], [Fr(1, 2), Fr(1, 2), Fr(1, 2)], [Fr(1, 2), Fr(-1, 2), Fr(1, 2)], [0, 0, 1]],
        [[1, 1, 1, 0], [0, 1, -1, -1]],
    ),
    4: (
        [
            [4, 0, -5, 0, 1, 0],
            [0, -4, -4, 1, 1, 0],
            [0, 4, -4, -1, 1, 0],
            [0, -2, -1, 2, 1, 0],
            [0, 2, -1, -2, 1, 0],
            [0, 4, 0, -5, 0, 1],
        ],
        [
            [Fr(1, 4), 0, 0],
            [Fr(-1, 6), Fr(-1, 6), Fr(-1, 6)],
            [Fr(-1, 6), Fr(1, 6), Fr(-1, 6)],
            [Fr(1, 24), Fr(1, 12), Fr(1, 6)],
            [Fr(1, 24), Fr(-1, 12), Fr(1, 6)],
            [0, 0, 1],
        ],
        [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]],
    ),
}


def matrices(m: int):
    """(B^T, G, A^T) of F(m x m, 3 x 3) as float64 numpy arrays."""
    if m not in _MATS:
        raise ValueError(f"winograd tile must be one of {TILES}, got {m!r}")
    return tuple(np.array([[float(v) for v in row] for row in M]) for M in _MATS[m])


def applicable(kernel_shape, stride, dilation) -> bool:
    """Whether the Winograd formulation computes this conv: a 3x3 kernel, stride 1, no dilation."""
    return tuple(kernel_shape[:2]) == (3, 3) and tuple(stride) == (1, 1) and tuple(dilation) == (1, 1)


def _combine(coeffs, terms):
    """sum_k coeffs[k] * terms[k], skipping zeros and multiplying by +-1 as additions."""
    out = None
    for c, t in zip(coeffs, terms):
        if c == 0:
            continue
        v = t if c == 1 else (-t if c == -1 else t * jnp.asarray(c, t.dtype))
        out = v if out is None else out + v
    return out


def _out_and_pads(n: int, padding: str) -> tuple[int, int]:
    """(output length, low padding) of a 3-tap stride-1 conv along one axis (sonnet_jax/arch.py)."""
    out, (low, _) = conv_axis(n, 3, 1, padding)
    return out, low


def transform_kernel(kernel, m: int = DEFAULT_TILE):
    """(3, 3, Cin, Cout) -> ((m+2)^2, Cin, Cout): U = G g G^T per point, rows p = i * (m+2) + j."""
    _, G, _ = matrices(m)
    Gk = jnp.asarray(G, kernel.dtype)
    u = jnp.einsum("ik,klcd,jl->ijcd", Gk, kernel, Gk, precision=lax.Precision.HIGHEST)
    return u.reshape((m + 2) ** 2, kernel.shape[2], kernel.shape[3])


def _tiles_along(z, axis: int, m: int, n_tiles: int):
    """The a = m + 2 overlapping taps of every tile along ``axis`` (length (n_tiles + 1) * m):
    ``taps[r][..., t, ...] = z[..., t * m + r, ...]`` for r < a, t < n_tiles, as slices of a reshape."""
    shape = z.shape[:axis] + (n_tiles + 1, m) + z.shape[axis + 1 :]
    z = z.reshape(shape)

    def tap(t0, r):
        idx = [slice(None)] * z.ndim
        idx[axis], idx[axis + 1] = slice(t0, t0 + n_tiles), r
        return z[tuple(idx)]

    return [tap(0, r) for r in range(m)] + [tap(1, r) for r in range(2)]


def _untile_along(parts, axis: int, m: int):
    """Transpose of :func:`_tiles_along`: the ``a`` tap arrays (n_tiles along ``axis``) overlap-added back
    into one array of length (n_tiles + 1) * m along ``axis``."""
    nd = parts[0].ndim
    lo = [(0, 0)] * nd
    hi = [(0, 0)] * nd
    lo[axis], hi[axis] = (0, 1), (1, 0)  # tap r < m: tile t; taps m, m+1: tile t + 1
    cols = []
    for r in range(m):
        c = jnp.pad(parts[r], lo)
        if r < 2:
            c = c + jnp.pad(parts[m + r], hi)
        cols.append(c)
    z = jnp.stack(cols, axis=axis + 1)
    return z.reshape(z.shape[:axis] + (z.shape[axis] * m,) + z.shape[axis + 2 :])


def _geometry(h, w, m, padding):
    ho, plh = _out_and_pads(h, padding)
    wo, plw = _out_and_pads(w, padding)
    th, tw = -(-ho // m), -(-wo // m)
    return (ho, wo), (th, tw), (plh, plw)


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _input_transform(x, m, padding):
    """(B, H, W, C) -> (a, a, B, th, tw, C): V = B^T d B of every a x a input tile (a = m + 2)."""
    BT, _, _ = matrices(m)
    a = m + 2
    b, h, w, c = x.shape
    _, (th, tw), (plh, plw) = _geometry(h, w, m, padding)
    hp, wp = (th + 1) * m, (tw + 1) * m  # >= th*m + 2: the tiles' extent, extra zeros after odd sizes
    xp = jnp.pad(x, ((0, 0), (plh, hp - h - plh), (plw, wp - w - plw), (0, 0)))
    rows = _tiles_along(xp, 1, m, th)  # a x (B, th, Wp, C)
    t = jnp.stack([_combine(BT[i], rows) for i in range(a)])  # (a, B, th, Wp, C)
    cols = _tiles_along(t, 3, m, tw)  # a x (a, B, th, tw, C)
    return jnp.stack([_combine(BT[j], cols) for j in range(a)], axis=1)


def _input_transform_fwd(x, m, padding):
    return _input_transform(x, m, padding), x.shape


def _input_transform_bwd(m, padding, shape, dv):
    BT, _, _ = matrices(m)
    a = m + 2
    b, h, w, c = shape
    _, (th, tw), (plh, plw) = _geometry(h, w, m, padding)
    # columns: dT[tap q] = sum_j B^T[j, q] dV[:, j], overlap-added along the tile columns
    dcols = [_combine(BT[:, q], [dv[:, j] for j in range(a)]) for q in range(a)]
    dt = _untile_along(dcols, 3, m)  # (a, B, th, Wp, C)
    drows = [_combine(BT[:, r], [dt[i] for i in range(a)]) for r in range(a)]
    dxp = _untile_along(drows, 1, m)  # (B, Hp, Wp, C)
    return (dxp[:, plh : plh + h, plw : plw + w, :],)


_input_transform.defvjp(_input_transform_fwd, _input_transform_bwd)


def transform_input(x, m: int, padding: str):
    """(B, H, W, C) -> ((m+2)^2, B * th * tw, C), the tile grid (th, tw) and the output size (ho, wo)."""
    out_hw, tiles, _ = _geometry(x.shape[1], x.shape[2], m, padding)
    v = _input_transform(x, m, padding)
    return v.reshape((m + 2) ** 2, -1, x.shape[3]), tiles, out_hw


def _out_rows_cols(mm, AT, m):
    """(a, a, B, th, tw, D) -> (B, th, m, tw, m, D): Y = A^T M A per tile, rows then columns."""
    a = m + 2
    r = jnp.stack([_combine(AT[i], [mm[k] for k in range(a)]) for i in range(m)], axis=3)  # (a, B, th, m, tw, D)
    return jnp.stack([_combine(AT[j], [r[l] for l in range(a)]) for j in range(m)], axis=4)


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _output_transform(mm, m, out_hw):
    _, _, AT = matrices(m)
    y = _out_rows_cols(mm, AT, m)
    b, th, _, tw, _, d = y.shape
    return y.reshape(b, th * m, tw * m, d)[:, : out_hw[0], : out_hw[1], :]


def _output_transform_fwd(mm, m, out_hw):
    return _output_transform(mm, m, out_hw), mm.shape


def _output_transform_bwd(m, out_hw, shape, dy):
    _, _, AT = matrices(m)
    a = m + 2
    _, _, b, th, tw, d = shape
    dy = jnp.pad(dy, ((0, 0), (0, th * m - out_hw[0]), (0, tw * m - out_hw[1]), (0, 0)))
    dy = dy.reshape(b, th, m, tw, m, d)
    # dM[k, l] = sum_{i, j} A^T[i, k] A^T[j, l] dY[i, j]: columns first, then rows
    dr = jnp.stack(
        [_combine(AT[:, l], [dy[:, :, :, :, j] for j in range(m)]) for l in range(a)]
    )  # (a, B, th, m, tw, D)
    return (jnp.stack([_combine(AT[:, k], [dr[:, :, :, i] for i in range(m)]) for k in range(a)]),)


_output_transform.defvjp(_output_transform_fwd, _output_transform_bwd)


def transform_output(mm, m: int, batch: int, tiles, out_hw):
    """((m+2)^2, B * th * tw, D) -> (B, ho, wo, D): Y = A^T M A per tile, tiles side by side, cropped."""
    a = m + 2
    return _output_transform(mm.reshape(a, a, batch, tiles[0], tiles[1], mm.shape[-1]), m, tuple(out_hw))


def _point_matmul(v, u):
    # (P, M, Cin) x (P, Cin, Cout) -> (P, M, Cout): one GEMM per transform point (batch dim P)
    return lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))))


def _conv3x3(x, kernel, padding, m):
    v, tiles, out_hw = transform_input(x, m, padding)
    mm = _point_matmul(v, transform_kernel(kernel, m))
    return transform_output(mm, m, x.shape[0], tiles, out_hw)


_conv3x3_remat = jax.checkpoint(_conv3x3, static_argnums=(2, 3))


def conv3x3(x, kernel, padding: str = "same", m: int = DEFAULT_TILE, remat: bool = True):
    """NHWC x HWIO (3x3) -> NHWC stride-1 convolution by Winograd F(m x m, 3 x 3); "same" / "valid"."""
    if x.ndim != 4 or kernel.ndim != 4 or tuple(kernel.shape[:2]) != (3, 3):
        raise ValueError(f"winograd conv wants x (B,H,W,C) and a 3x3 kernel; got {x.shape}, {kernel.shape}")
    if x.shape[-1] != kernel.shape[2]:
        raise ValueError(f"winograd conv channel mismatch: x has {x.shape[-1]}, kernel expects {kernel.shape[2]}")
    padding = padding.lower()
    if m not in TILES:
        raise ValueError(f"winograd tile must be one of {TILES}, got {m!r}")
    out_hw, _, _ = _geometry(x.shape[1], x.shape[2], m, padding)
    if min(out_hw) <= 0:
        raise ValueError(f"winograd conv: input {x.shape[1]}x{x.shape[2]} too small for a 3x3 {padding!r} conv")
    return (_conv3x3_remat if remat else _conv3x3)(x, kernel, padding, m)
