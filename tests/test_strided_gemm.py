"""The backward passes of oneDNN convs as per-tap GEMMs over stride phases (``_conv_gemm.h``): the
input gradient (SONNET_JAX_ONEDNN_DGRAD) and the kernel gradient (SONNET_JAX_ONEDNN_WGRAD) of strided
convs equal lax's under every switch value, the GEMM path is the one taken exactly where it should
be, and empty shapes give zeros. The native strided kernels, which take some of these convs by default, are off
here (SONNET_JAX_NATIVE_STRIDED=0; tests/test_strided_native.py tests them). Skipped where the oneDNN library
cannot be built."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.ops import conv, onednn
from tests.marks import needs_onednn

MODES = ("auto", "gemm", "conv")
ENVS = (onednn.DGRAD_ENV, onednn.WGRAD_ENV)

CASES = [  # B, H, W, Cin, Cout, kernel, stride, padding
    (3, 9, 11, 4, 6, 3, 2, "valid"),  # an uncovered last column and row (VALID, even extent)
    (1, 19, 23, 64, 32, 3, 2, "valid"),  # the SoNNET's conv_ar / conv_cr channels, odd sizes
    (3, 10, 13, 16, 16, 3, 2, "same"),
    (1, 13, 17, 5, 3, (2, 3), 3, "same"),  # kernel narrower than the stride along H: dx rows no tap reaches
    (3, 12, 9, 5, 4, 1, 2, "valid"),  # the strided 1x1 reduction: three of four phases are zero
    (1, 11, 10, 7, 9, 3, 3, "valid"),
    (3, 8, 7, 3, 2, (3, 1), (2, 1), "same"),  # different strides along H and W
    (2, 7, 1, 3, 2, 3, 3, "same"),  # one column: a column phase that falls wholly in the padding
    # one input channel (the input gradient's one GEMM per phase with all its taps):
    (2, 9, 11, 1, 32, 3, 1, "same"),  # the SoNNET's first conv, small
    (1, 13, 17, 1, 8, 3, 2, "valid"),
    (2, 10, 9, 1, 16, (2, 3), (3, 1), "same"),  # kernel narrower than the stride along H, unequal strides
    (1, 6, 7, 1, 4, 1, 2, "valid"),
]


@pytest.fixture(autouse=True)
def _no_native_strided(monkeypatch):
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "0")


def _arrays(case, seed=0):
    B, H, W, ci, co, k, *_ = case
    kh, kw = (k, k) if isinstance(k, int) else k
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(B, H, W, ci)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(kh, kw, ci, co)) / np.sqrt(kh * kw * ci), jnp.float32)
    return x, kernel


def _loss(impl, case):
    *_, s, p = case
    return lambda x, k: jnp.sum(jnp.sin(conv.conv2d(x, k, stride=s, padding=p, impl=impl)))


def _close(got, want):
    for a, b in zip(got, want):  # fp32 sums over pixels and taps: the tolerance scales with the largest entry
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-5 * float(np.abs(b).max()))


def _counts():
    return onednn.dgrad_gemm_calls(), onednn.wgrad_gemm_calls()


def _counted(f, *args):
    """(f(*args), how far each GEMM counter (input gradient, kernel gradient) moved during the call)."""
    n0 = _counts()
    got = jax.block_until_ready(f(*args))
    return got, tuple(b - a for a, b in zip(n0, _counts()))


def _plans(case):
    """(input gradient by GEMMs?, kernel gradient by GEMMs?) for ``case`` under the switches as set now."""
    B, H, W, ci, co, k, s, p = case
    kh, kw = (k, k) if isinstance(k, int) else k
    sh, sw = (s, s) if isinstance(s, int) else s
    pads = conv._conv_pads((B, H, W, ci), kh, kw, sh, sw, p)
    kw_ = dict(kernel=(kh, kw), pads=pads, batch=B, stride=(sh, sw))
    return onednn.dgrad_plan((H, W), ci, co, **kw_)[0], onednn.wgrad_plan((H, W), ci, co, **kw_)[0]


@needs_onednn
@pytest.mark.parametrize("case", CASES)
def test_strided_backward_passes_match_lax_under_every_switch(case, monkeypatch):
    """Forward value, input gradient and kernel gradient equal lax's with both switches at auto, gemm
    and conv; the GEMM counters move by one per pass exactly where gemm (always, these convs fit) or
    auto (where the plan says so) puts the pass, and never under conv."""
    x, k = _arrays(case)
    *_, s, p = case
    y0 = conv.conv2d(x, k, stride=s, padding=p, impl="lax")
    y1 = jax.jit(lambda x, k: conv.conv2d(x, k, stride=s, padding=p, impl="onednn"))(x, k)
    np.testing.assert_allclose(y1, y0, rtol=1e-5, atol=1e-5)
    want = jax.grad(_loss("lax", case), (0, 1))(x, k)
    f = jax.jit(jax.grad(_loss("onednn", case), (0, 1)))
    for mode in MODES:
        for env in ENVS:
            monkeypatch.setenv(env, mode)
        moves = {"gemm": (1, 1), "conv": (0, 0), "auto": tuple(int(v) for v in _plans(case))}[mode]
        got, moved = _counted(f, x, k)
        assert moved == moves, mode
        _close(got, want)


@needs_onednn
def test_each_switch_moves_its_own_pass(monkeypatch):
    """SONNET_JAX_ONEDNN_DGRAD puts the input gradient alone on the GEMMs, _WGRAD the kernel gradient
    alone; what the plans report is what runs."""
    case = CASES[2]
    x, k = _arrays(case)
    want = jax.grad(_loss("lax", case), (0, 1))(x, k)
    f = jax.jit(jax.grad(_loss("onednn", case), (0, 1)))
    for dmode, wmode in (("gemm", "conv"), ("conv", "gemm")):
        monkeypatch.setenv(onednn.DGRAD_ENV, dmode)
        monkeypatch.setenv(onednn.WGRAD_ENV, wmode)
        assert _plans(case) == (dmode == "gemm", wmode == "gemm")
        got, moved = _counted(f, x, k)
        assert moved == (int(dmode == "gemm"), int(wmode == "gemm"))
        _close(got, want)


@needs_onednn
@pytest.mark.parametrize("case", [CASES[0], CASES[3]])
def test_strided_gemm_passes_under_vmap_over_folds(case, monkeypatch):
    """Per-fold weights (the trainer's fold axis, 2 folds): one GEMM pass per fold, each equal to lax's."""
    x, k = _arrays(case)
    X, K = jnp.stack([x, 0.5 - x]), jnp.stack([k, -2 * k])
    want = jax.vmap(jax.grad(_loss("lax", case), (0, 1)))(X, K)
    f = jax.jit(jax.vmap(jax.grad(_loss("onednn", case), (0, 1))))
    for mode, moves in (("gemm", (2, 2)), ("conv", (0, 0))):
        for env in ENVS:
            monkeypatch.setenv(env, mode)
        got, moved = _counted(f, X, K)
        assert moved == moves, mode
        _close(got, want)


@needs_onednn
def test_gemm_passes_of_empty_shapes_are_zeros(monkeypatch):
    """An empty batch gives empty gradients, a conv whose output is empty (the input smaller than the
    kernel) a zero input gradient and a zero kernel gradient; nothing crashes."""
    for env in ENVS:
        monkeypatch.setenv(env, "gemm")
    x, k = _arrays(CASES[0])
    loss = lambda x, k: jnp.sum(conv.conv2d(x, k, stride=2, padding="valid", impl="onednn"))
    gx, gk = jax.jit(jax.grad(loss, (0, 1)))(x[:0], k)
    assert gx.shape == (0,) + x.shape[1:] and gk.shape == k.shape and not np.any(np.asarray(gk))
    small = x[:, :2, :2]  # 2 x 2 input, 3 x 3 kernel, VALID: a 0 x 0 output (conv2d refuses it; the op takes it)
    empty = lambda x, k: jnp.sum(onednn.conv(x, k, (2, 2), ((0, 0), (0, 0)), (1, 1), (0, 0)))
    gx, gk = jax.jit(jax.grad(empty, (0, 1)))(small, k)
    assert gx.shape == small.shape and not np.any(np.asarray(gx)) and not np.any(np.asarray(gk))


@needs_onednn
def test_auto_follows_onednns_kernel_choice_and_bad_values_are_refused(monkeypatch):
    """auto: the kernel gradient of a strided conv by GEMMs exactly where oneDNN's kernel is not a brgemm
    one and both channel counts are >= 32 (the SoNNET's 64 -> 32 conv_ar, not its 32 -> 16 at w = 1, where
    oneDNN's was as fast); the input gradient keeps oneDNN's except for a one-channel input with >= 32
    output channels (the SoNNET's first conv at w >= 1: its gradient then runs by GEMMs and equals lax's);
    dilated convs never take the GEMMs; a mistyped switch is a ValueError naming it."""
    for env in ENVS:
        monkeypatch.delenv(env, raising=False)
    strided = dict(kernel=(3, 3), pads=((0, 0), (0, 0)), batch=4, stride=(2, 2))
    gemm, impl = onednn.wgrad_plan((90, 173), 64, 32, **strided)
    assert impl and gemm == ("brg" not in impl), impl
    assert onednn.wgrad_plan((90, 173), 32, 16, **strided)[0] is False
    gemm, impl = onednn.dgrad_plan((90, 173), 64, 32, **strided)
    assert impl and gemm is False, impl
    monkeypatch.setenv(onednn.DGRAD_ENV, "gemm")
    assert onednn.dgrad_plan((90, 173), 64, 32, **strided) == (True, impl)
    monkeypatch.delenv(onednn.DGRAD_ENV)
    same = dict(kernel=(3, 3), pads=((1, 1), (1, 1)), batch=4, stride=(1, 1))
    assert [onednn.dgrad_plan((90, 173), ci, co, **same)[0] for ci, co in ((1, 32), (1, 64), (1, 16), (2, 64))] == [
        True,
        True,
        False,
        False,
    ]
    first = (2, 9, 11, 1, 32, 3, 1, "same")  # the SoNNET's first conv at w = 1, small
    want = jax.grad(_loss("lax", first), 0)(*_arrays(first))
    dx = jax.grad(_loss("onednn", first), 0)
    got, moved = _counted(dx, *_arrays(first))
    assert moved[0] == 1
    _close([got], [want])
    monkeypatch.setenv(onednn.DGRAD_ENV, "conv")
    got, moved = _counted(dx, *_arrays(first))
    _close([got], [want])
    assert moved[0] == 0
    monkeypatch.delenv(onednn.DGRAD_ENV)
    case = (2, 13, 9, 5, 4, 3, 1, "same")
    x, k = _arrays(case)
    f = jax.jit(jax.grad(lambda x, k: jnp.sum(conv.conv2d(x, k, padding="same", dilation=2, impl="onednn")), (0, 1)))
    for env in ENVS:
        monkeypatch.setenv(env, "gemm")
    assert _counted(f, x, k)[1] == (0, 0)  # dilation: oneDNN's convolution even when the GEMMs are asked for
    for env in ENVS:
        monkeypatch.setenv(env, "fast")
        with pytest.raises(ValueError, match=f"{env}='fast'"):
            jax.grad(_loss("onednn", CASES[0]), (0, 1))(*_arrays(CASES[0]))
        monkeypatch.setenv(env, "auto")
