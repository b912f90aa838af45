"""The numpy runtime's im2col convolution against an independent per-tap computation and lax.conv."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.bench_latency import conv2d_per_tap
from sonnet_jax.runtime import nn


@pytest.mark.parametrize(
    "B,H,W,C,k,cout,stride,padding,dil",
    [
        (1, 30, 173, 1, 3, 8, 1, "same", 1),
        (2, 30, 173, 8, 3, 8, 1, "same", 1),
        (3, 29, 40, 5, 3, 4, 2, "valid", 1),
        (1, 17, 9, 4, 1, 6, 2, "valid", 1),
        (2, 20, 1, 6, 3, 5, 1, "valid", (2, 1)),
        (1, 9, 11, 2, 3, 3, 2, "same", 1),
    ],
)
def test_conv2d_im2col_equals_per_tap_and_lax(B, H, W, C, k, cout, stride, padding, dil, monkeypatch):
    import jax.numpy as jnp
    from jax import lax

    rng = np.random.default_rng(0)
    x = rng.standard_normal((B, H, W, C)).astype(np.float32)
    kern = rng.standard_normal((k, 1 if W == 1 else k, C, cout)).astype(np.float32)
    bias = rng.standard_normal(cout).astype(np.float32)
    monkeypatch.setattr(nn, "IM2COL_CHUNK_BYTES", 4096)  # many row chunks, a partial last one
    got = nn.conv2d(x, kern, bias, stride=stride, padding=padding, dilation=dil)
    ref = conv2d_per_tap(x, kern, bias, stride=stride, padding=padding, dilation=dil)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-4)
    s = (stride, stride) if isinstance(stride, int) else stride
    d = (dil, dil) if isinstance(dil, int) else dil
    lx = (
        lax.conv_general_dilated(
            jnp.asarray(x),
            jnp.asarray(kern),
            s,
            padding.upper(),
            rhs_dilation=d,
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        + bias
    )
    np.testing.assert_allclose(got, np.asarray(lx), rtol=1e-4, atol=1e-3)
    assert got.dtype == np.float32 and got.shape == ref.shape
