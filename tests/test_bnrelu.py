"""The native fused batch norm + ReLU (sonnet_jax/ops/bnrelu.py, _bn_relu.cc) against flax's
``nn.BatchNorm(nn.relu(y))`` in training mode: forward, batch statistics, gradients (the statistics'
cotangents included), vmapped folds, both kernel ISAs, and the SoNNET training step that uses it."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.arch import BN_EPS
from sonnet_jax.hostenv import cpu_flags
from sonnet_jax.ops import bnrelu

_OK, _WHY = bnrelu.support()
needs_native = pytest.mark.skipif(not _OK, reason=f"native fused batch norm unavailable: {_WHY}")
_FLAGS = cpu_flags() or set()


def _flax(y, g, b, momentum=0.9):
    """flax's BN(ReLU(y)) in training mode -> (out, new running mean, new running var)."""
    bn = nn.BatchNorm(use_running_average=False, momentum=momentum, epsilon=BN_EPS, use_fast_variance=False)
    c = y.shape[-1]
    v = {"params": {"scale": g, "bias": b}, "batch_stats": {"mean": jnp.full((c,), 0.5), "var": jnp.full((c,), 2.0)}}
    out, upd = bn.apply(v, nn.relu(y), mutable=["batch_stats"])
    return out, upd["batch_stats"]["mean"], upd["batch_stats"]["var"]


def _data(shape, seed=0):
    rng = np.random.default_rng(seed)
    c = shape[-1]
    y = jnp.asarray(rng.normal(size=shape) + 0.3, jnp.float32)
    g = jnp.asarray(1 + 0.3 * rng.normal(size=(c,)), jnp.float32)
    b = jnp.asarray(0.2 * rng.normal(size=(c,)), jnp.float32)
    ct = jnp.asarray(rng.normal(size=shape), jnp.float32)
    return y, g, b, ct


def _close(a, b, rtol=2e-5, atol=2e-5):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol * max(1.0, float(np.abs(b).max())))


@needs_native
@pytest.mark.parametrize("shape", [(3, 9, 17, 32), (2, 5, 7, 64), (4, 6, 5, 24)])  # 24: the plain kernels
def test_forward_and_gradients_match_flax(shape):
    y, g, b, ct = _data(shape)
    out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS)
    ref, rmean, rvar = _flax(y, g, b, momentum=0.0)  # momentum 0: the new running stats are the batch's
    _close(out, ref)
    _close(mean, rmean)
    _close(var, rvar)
    ours = jax.grad(lambda *a: jnp.vdot(bnrelu.bn_relu(*a, BN_EPS)[0], ct), (0, 1, 2))(y, g, b)
    theirs = jax.grad(lambda *a: jnp.vdot(_flax(*a)[0], ct), (0, 1, 2))(y, g, b)
    for o, t in zip(ours, theirs):
        _close(o, t, rtol=1e-4, atol=1e-5)


@needs_native
@pytest.mark.parametrize("shape", [(3, 9, 17, 32), (2, 5, 7, 64), (4, 6, 5, 24)])  # 24: the plain kernels
def test_the_conv_bias_shift_matches_flax_and_gets_its_gradient(shape):
    """``shift`` (the conv's bias, added in the kernels): flax's BN(ReLU(y + shift)) in value and in the
    gradients of y, gamma, beta and shift, with nonzero cotangents of the statistics too."""
    y, g, b, ct = _data(shape, seed=4)
    c = shape[-1]
    h = jnp.asarray(np.random.default_rng(8).normal(size=(c,)) * 0.5, jnp.float32)
    wm, wv = jnp.linspace(-1, 1, c), jnp.linspace(2, 0, c)
    out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS, shift=h)
    ref, rmean, rvar = _flax(y + h, g, b, momentum=0.0)
    _close(out, ref)
    _close(mean, rmean)
    _close(var, rvar)

    def ours(y, g, b, h):
        out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS, shift=h)
        return jnp.vdot(out, ct) + jnp.vdot(mean, wm) + jnp.vdot(var, wv)

    def theirs(y, g, b, h):
        z = nn.relu(y + h)
        m = jnp.mean(z, axis=tuple(range(y.ndim - 1)))
        v = jnp.mean(jnp.square(z - m), axis=tuple(range(y.ndim - 1)))
        return jnp.vdot(_flax(y + h, g, b)[0], ct) + jnp.vdot(m, wm) + jnp.vdot(v, wv)

    for o, t in zip(jax.grad(ours, (0, 1, 2, 3))(y, g, b, h), jax.grad(theirs, (0, 1, 2, 3))(y, g, b, h)):
        _close(o, t, rtol=1e-4, atol=1e-5)
    folds = jax.vmap(lambda y, h: bnrelu.bn_relu(y, g, b, BN_EPS, shift=h)[0])(jnp.stack([y, y]), jnp.stack([h, -h]))
    _close(folds[1], _flax(y - h, g, b, momentum=0.0)[0])  # each fold its own shift


@needs_native
@pytest.mark.parametrize("c", [64, 24])  # the vector kernels and the plain ones
def test_a_nan_propagates_as_in_flax(c):
    """A NaN in y makes its channel's statistics and outputs NaN, as flax's ReLU + BN does (a diverged
    step must not look finite), and leaves the other channels alone."""
    y, g, b, _ = _data((2, 5, 6, c), seed=9)
    y = y.at[1, 2, 3, 5].set(jnp.nan)
    out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS)
    ref, rmean, _ = _flax(y, g, b, momentum=0.0)
    assert np.isnan(np.asarray(mean)[5]) and np.isnan(np.asarray(var)[5]) and np.isnan(np.asarray(rmean)[5])
    assert np.isnan(np.asarray(out)[..., 5]).all() and np.isnan(np.asarray(ref)[..., 5]).all()
    keep = np.arange(c) != 5
    _close(np.asarray(out)[..., keep], np.asarray(ref)[..., keep])
    assert np.isfinite(np.asarray(var)[keep]).all()


@needs_native
def test_gradients_through_the_batch_statistics():
    """The cotangents of mean and var reach dy (zero in a training step, but not assumed)."""
    y, g, b, ct = _data((2, 8, 9, 16), seed=3)
    wm, wv = jnp.linspace(-1, 1, 16), jnp.linspace(2, 0, 16)

    def ours(y):
        out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS)
        return jnp.vdot(out, ct) + jnp.vdot(mean, wm) + jnp.vdot(var, wv)

    def theirs(y):
        z = nn.relu(y)
        m = jnp.mean(z, axis=(0, 1, 2))
        v = jnp.mean(jnp.square(z - m), axis=(0, 1, 2))
        return jnp.vdot(_flax(y, g, b)[0], ct) + jnp.vdot(m, wm) + jnp.vdot(v, wv)

    _close(jax.grad(ours)(y), jax.grad(theirs)(y), rtol=1e-4, atol=1e-5)


@needs_native
def test_vmapped_folds_have_their_own_statistics_in_one_call():
    """Under vmap over folds (per-fold y and gamma, shared beta) each fold is normalised by its own
    batch statistics, in one native call per pass (the fold axis is a group axis of the call)."""
    folds = 3
    y, _, b, ct = _data((folds, 2, 6, 7, 32), seed=5)
    g = jnp.asarray(np.random.default_rng(6).normal(size=(folds, 32)) + 1, jnp.float32)

    def f(y, g, ct):
        out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS)
        return jnp.vdot(out, ct), (out, mean, var)

    before = sum(bnrelu.isa_calls().values())
    (vals, (out, mean, var)), (dy, dg) = jax.vmap(jax.value_and_grad(f, (0, 1), has_aux=True))(y, g, ct)
    assert sum(bnrelu.isa_calls().values()) - before == 2  # one forward and one backward call for all folds
    for i in range(folds):
        ref, rmean, rvar = _flax(y[i], g[i], b, momentum=0.0)
        _close(out[i], ref)
        _close(mean[i], rmean)
        _close(var[i], rvar)
        rdy, rdg = jax.grad(lambda y, g: jnp.vdot(_flax(y, g, b)[0], ct[i]), (0, 1))(y[i], g[i])
        _close(dy[i], rdy, rtol=1e-4, atol=1e-5)
        _close(dg[i], rdg, rtol=1e-4, atol=1e-5)


@needs_native
@pytest.mark.skipif("avx512f" not in _FLAGS, reason="the CPU lacks AVX-512F: only the AVX2 kernels run here")
def test_avx2_and_avx512_kernels_agree(monkeypatch):
    y, g, b, ct = _data((2, 9, 11, 64), seed=7)
    fn = jax.jit(jax.value_and_grad(lambda *a: jnp.vdot(bnrelu.bn_relu(*a, BN_EPS)[0], ct), (0, 1, 2)))
    res = {}
    for isa in ("avx512", "avx2"):
        monkeypatch.setenv("SONNET_JAX_WINOGRAD_ISA", isa if isa == "avx2" else "auto")
        before = bnrelu.isa_calls()[isa]
        res[isa] = jax.block_until_ready(fn(y, g, b))
        assert bnrelu.isa_calls()[isa] - before == 2, isa
    for a, c in zip(jax.tree_util.tree_leaves(res["avx2"]), jax.tree_util.tree_leaves(res["avx512"])):
        _close(a, c, rtol=1e-5, atol=1e-6)


def _conv1_ref(x, k, b, g, be):
    """lax's 3x3 "same" conv (fp32, highest precision), then flax's BN(ReLU(y + b)) in training mode: (out, mean,
    var) of the batch."""
    y = jax.lax.conv_general_dilated(
        x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"), precision="highest"
    )
    out, mean, var = _flax(y + b, g, be, momentum=0.0)
    return out, mean, var


def _conv1_data(shape, c, seed):
    rng = np.random.default_rng(seed)
    f32 = jnp.float32
    x = jnp.asarray(rng.normal(size=shape), f32)
    k = jnp.asarray(0.5 * rng.normal(size=shape[:-4] + (3, 3, 1, c)), f32)
    b, g, be = (jnp.asarray(v * rng.normal(size=shape[:-4] + (c,)) + m, f32) for v, m in ((0.2, 0), (0.2, 1), (0.1, 0)))
    ct = jnp.asarray(rng.normal(size=shape[:-1] + (c,)), f32)
    return x, k, b, g, be, ct


@needs_native
@pytest.mark.parametrize("c", [16, 32, 64, 48])  # 48: the plain kernels (not 1, 2, 4 or 8 vectors)
@pytest.mark.parametrize("isa", ["auto", "avx2"])
def test_native_first_conv_matches_lax_and_flax(monkeypatch, c, isa):
    """conv1_bn_relu (one input channel, 3x3 "same"): output, batch statistics and all five gradients against lax's
    conv and flax's batch norm, on each kernel ISA; one forward and one backward call."""
    if isa == "avx2" and "avx2" not in _FLAGS:
        pytest.skip("the CPU lacks AVX2")
    monkeypatch.setenv("SONNET_JAX_WINOGRAD_ISA", isa)
    x, k, b, g, be, ct = _conv1_data((3, 9, 17, 1), c, seed=c)
    want = "plain" if c == 48 else "avx2" if isa == "avx2" or "avx512f" not in _FLAGS else "avx512"
    before = bnrelu.conv1_isa_calls()[want]
    out, mean, var = bnrelu.conv1_bn_relu(x, k, b, g, be, BN_EPS)
    ours = jax.grad(lambda *a: jnp.vdot(bnrelu.conv1_bn_relu(*a, BN_EPS)[0], ct), (0, 1, 2, 3, 4))(x, k, b, g, be)
    jax.block_until_ready((out, ours))
    assert bnrelu.conv1_isa_calls()[want] - before == 3  # forward; the gradient's forward and backward
    ref, rmean, rvar = _conv1_ref(x, k, b, g, be)
    _close(out, ref)
    _close(mean, rmean)
    _close(var, rvar)
    theirs = jax.grad(lambda *a: jnp.vdot(_conv1_ref(*a)[0], ct), (0, 1, 2, 3, 4))(x, k, b, g, be)
    for o, t in zip(ours, theirs):
        _close(o, t, rtol=1e-4, atol=1e-5)


@needs_native
def test_native_first_conv_of_vmapped_folds_in_one_call_and_the_same_bits_on_any_thread_count(monkeypatch):
    """Folds (vmapped) are one call per pass, each with its own statistics; the output and the statistics do not
    depend on how many threads ran (each row's sums added in row order), the gradients only to rounding (the batch
    norm's backward sums per thread)."""
    x, k, b, g, be, ct = _conv1_data((3, 2, 7, 13, 1), 32, seed=4)

    def f(x, k, b, g, be, ct):
        out, mean, var = bnrelu.conv1_bn_relu(x, k, b, g, be, BN_EPS, uses=2)
        return jnp.vdot(out[0], ct) + jnp.vdot(out[1], ct), (out[0], mean, var)

    fn = jax.jit(jax.vmap(jax.value_and_grad(f, (0, 1), has_aux=True)))
    res = {}
    for threads in ("2", "1"):
        monkeypatch.setenv("SONNET_JAX_NATIVE_THREADS", threads)
        before = sum(bnrelu.conv1_isa_calls().values())
        res[threads] = jax.block_until_ready(fn(x, k, b, g, be, ct))
        assert sum(bnrelu.conv1_isa_calls().values()) - before == 2
    ((_, (out, mean, var)), (dx, dk)) = res["2"]
    ((_, (out1, mean1, var1)), (dx1, dk1)) = res["1"]
    for a, c in ((out, out1), (mean, mean1), (var, var1)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    _close(dx, dx1, rtol=1e-5, atol=1e-6)
    _close(dk, dk1, rtol=1e-5, atol=1e-6)
    for i in range(3):
        ref, rmean, rvar = _conv1_ref(x[i], k[i], b[i], g[i], be[i])
        _close(out[i], ref)
        _close(mean[i], rmean)
        _close(var[i], rvar)
        rdx, rdk = jax.grad(lambda x, k: 2 * jnp.vdot(_conv1_ref(x, k, b[i], g[i], be[i])[0], ct[i]), (0, 1))(
            x[i], k[i]
        )
        _close(dx[i], rdx, rtol=1e-4, atol=1e-5)
        _close(dk[i], rdk, rtol=1e-4, atol=1e-5)


@needs_native
def test_native_first_conv_refuses_what_it_does_not_take(monkeypatch):
    x, k, b, g, be, _ = _conv1_data((2, 5, 6, 1), 32, seed=1)
    with pytest.raises(ValueError, match="conv1_bn_relu takes"):
        bnrelu.conv1_bn_relu(jnp.ones((2, 5, 6, 2)), jnp.ones((3, 3, 2, 32)), b, g, be, BN_EPS)
    with pytest.raises(ValueError, match="conv1_bn_relu takes"):
        bnrelu.conv1_bn_relu(x, jnp.ones((3, 3, 1, 24)), jnp.ones(24), jnp.ones(24), jnp.ones(24), BN_EPS)
    with pytest.raises(ValueError, match="output channels"):
        bnrelu.conv1_bn_relu(x, k, b[:16], g, be, BN_EPS)
    # the C++ handler refuses a kernel that is not (3, 3, 1, C)
    bad = jax.ffi.ffi_call(
        "sonnet_conv1_fwd_stats",
        (jax.ShapeDtypeStruct((2, 5, 6, 32), jnp.float32),) + (jax.ShapeDtypeStruct((32,), jnp.float32),) * 2,
    )
    with pytest.raises(Exception, match="conv1: the kernel must be"):
        jax.block_until_ready(bad(x, jnp.ones((3, 3, 2, 32)), b))
    monkeypatch.setenv(bnrelu.CONV1_ENV, "0")
    assert not bnrelu.conv1_applies(x.shape, k.shape)
    with pytest.raises(ValueError, match="SONNET_JAX_NATIVE_CONV1 is 0"):
        bnrelu.conv1_bn_relu(x, k, b, g, be, BN_EPS)


def test_refused_where_the_library_is_off(monkeypatch):
    monkeypatch.setenv(bnrelu.FUSED_BN_ENV, "0")
    assert bnrelu.support() == (False, f"turned off by {bnrelu.FUSED_BN_ENV}=0")
    with pytest.raises(ValueError, match="cannot run here"):
        bnrelu.bn_relu(jnp.ones((2, 3, 16)), jnp.ones((16,)), jnp.zeros((16,)), BN_EPS)


@needs_native
def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"gamma, beta, shift \(C,\)"):
        bnrelu.bn_relu(jnp.ones((2, 3, 16)), jnp.ones((8,)), jnp.zeros((8,)), BN_EPS)
    with pytest.raises(ValueError, match=r"gamma, beta, shift \(C,\)"):
        bnrelu.bn_relu(jnp.ones((2, 3, 16)), jnp.ones((16,)), jnp.zeros((16,)), BN_EPS, shift=jnp.zeros((8,)))


@needs_native
@pytest.mark.parametrize("folds", [None, 2])
@pytest.mark.parametrize("shape", [(3, 9, 17, 32), (4, 6, 5, 24), (2, 5, 7, 8)])  # vector (streamed), plain, AVX2 width
@pytest.mark.parametrize("uses", [2, 3])
def test_an_output_of_several_uses_sums_their_cotangents_in_the_kernel(shape, uses, folds):
    """``uses`` > 1: that many outputs, the same values, whose cotangents the backward sums (in order) inside its
    first pass; every gradient, and the statistics' cotangents too, bit for bit those of one output whose
    cotangent is that sum made by XLA. One backward call, vmapped too; no XLA sum of the cotangents."""
    shape = shape if folds is None else (folds,) + shape
    y, g, b, _ = _data(shape, seed=31)
    h = jnp.asarray(np.random.default_rng(32).normal(size=shape[-1:]) * 0.3, jnp.float32)
    cts = [_data(shape, seed=40 + i)[3] for i in range(uses)]

    def several(y, g, b, h, *cts):
        outs, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS, shift=h, uses=uses)
        return sum(jnp.vdot(o, c) for o, c in zip(outs, cts)) + jnp.vdot(mean, mean) + jnp.sum(var)

    def one(y, g, b, h, *cts):  # one output, its cotangent the sum of cts in order, made by XLA
        out, mean, var = bnrelu.bn_relu(y, g, b, BN_EPS, shift=h)
        total = cts[0]
        for c in cts[1:]:
            total = total + c
        return jnp.vdot(out, total) + jnp.vdot(mean, mean) + jnp.sum(var)

    def loss(f):
        grad = jax.grad(f, (0, 1, 2, 3))
        return jax.jit(grad if folds is None else jax.vmap(grad, in_axes=(0, None, None, None) + (0,) * uses))

    outs, mean, var = bnrelu.bn_relu(y[0] if folds else y, g, b, BN_EPS, shift=h, uses=uses)
    assert len(outs) == uses and all(o is outs[0] for o in outs)
    got, want = loss(several)(y, g, b, h, *cts), loss(one)(y, g, b, h, *cts)
    for a, c in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    text = loss(several).lower(y, g, b, h, *cts).compile().as_text()
    assert text.count('custom_call_target="sonnet_bnrelu_bwd"') == 1
    assert re.findall(r"cotangents = (\d)", text) == [str(uses)]
    full = "f32[" + ",".join(map(str, shape)) + "]"
    assert not re.search(re.escape(full) + r"\{[\d,]*\} (add|fusion)\(", text)  # no sum of the cotangents by XLA


@needs_native
def test_per_use_outputs_off_leave_the_sum_to_xla(monkeypatch):
    """``SONNET_JAX_BN_PER_USE=0``: the uses share one output, the backward takes one cotangent, XLA's sum."""
    monkeypatch.setenv(bnrelu.PER_USE_ENV, "0")
    y, g, b, ct = _data((2, 5, 7, 16), seed=61)
    outs, _, _ = bnrelu.bn_relu(y, g, b, BN_EPS, uses=2)
    assert len(outs) == 2 and outs[0] is outs[1]
    f = lambda y, *cts: sum(jnp.vdot(o, c) for o, c in zip(bnrelu.bn_relu(y, g, b, BN_EPS, uses=2)[0], cts))  # noqa: E731
    text = jax.jit(jax.grad(f)).lower(y, ct, 2 * ct).compile().as_text()
    assert re.findall(r"cotangents = (\d)", text) == ["1"]
    assert re.search(r"f32\[2,5,7,16\]\{[\d,]*\} (add|fusion)\(", text)


@needs_native
def test_an_output_has_one_to_three_uses():
    y, g, b, _ = _data((2, 3, 4, 16))
    for uses in (0, 4, 1.5):
        with pytest.raises(ValueError, match="1 to 3 uses"):
            bnrelu.bn_relu(y, g, b, BN_EPS, uses=uses)


def _needs_winograd():
    from sonnet_jax.ops import onednn

    ok, why = onednn.winograd_native_support()
    if not ok:
        pytest.skip(f"native Winograd conv unavailable: {why}")


def _conv_data(shape, cout, seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, shape[-1], cout)) / np.sqrt(9 * shape[-1]), jnp.float32)
    h = jnp.asarray(0.3 * rng.normal(size=(cout,)), jnp.float32)
    g = jnp.asarray(1 + 0.3 * rng.normal(size=(cout,)), jnp.float32)
    b = jnp.asarray(0.2 * rng.normal(size=(cout,)), jnp.float32)
    ct = jnp.asarray(rng.normal(size=shape[:-1] + (cout,)), jnp.float32)
    return x, k, h, g, b, ct


@needs_native
@pytest.mark.parametrize("isa", ["auto", "avx2"])
@pytest.mark.parametrize("tile", [2, 4, 6])
@pytest.mark.parametrize("shape", [(2, 9, 13, 32), (3, 8, 12, 16)])  # cropped edge tiles; whole tiles at m = 2, 4
def test_the_winograd_forward_sums_the_batch_statistics(tile, shape, isa, monkeypatch):
    """The Winograd forward with statistics (WinoFwdStatsImpl), by the widest kernels here and by the AVX2 ones:
    y bit for bit the plain forward's, and the biased mean and variance of max(y + h, 0) over every pixel (the
    edge tiles' cropped pixels left out), as numpy computes them in double from that y; the same bits at every
    call (the blocks' sums added in block order, whichever thread took which)."""
    from sonnet_jax.ops import onednn

    _needs_winograd()
    monkeypatch.setenv("SONNET_JAX_WINOGRAD_ISA", isa)
    before = onednn.winograd_isa_calls()["avx2"]
    x, k, h, *_ = _conv_data(shape, 32, seed=tile)
    geom = onednn.winograd_geom(x, k, ((1, 1), (1, 1)), tile)
    stats = jax.jit(lambda x, k, h: onednn.winograd_fwd_stats(x, k, h, geom, shape[1:3]))
    y, mean, var = stats(x, k, h)
    np.testing.assert_array_equal(
        np.asarray(y), np.asarray(onednn.winograd_conv(x, k, ((1, 1), (1, 1)), shape[1:3], tile))
    )
    z = np.maximum(np.asarray(y, np.float64) + np.asarray(h, np.float64), 0).reshape(-1, 32)
    np.testing.assert_allclose(np.asarray(mean), z.mean(0), rtol=2e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(var), z.var(0), rtol=2e-5, atol=1e-7)
    for a, b in zip(stats(x, k, h), (y, mean, var)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if isa == "avx2" or "avx512f" not in _FLAGS:
        assert onednn.winograd_isa_calls()["avx2"] > before  # the AVX2 kernels ran


@needs_native
def test_a_nan_in_the_conv_input_reaches_the_statistics():
    """A NaN in x makes the conv's output NaN around it, and so every channel's batch statistics and the
    normalised output NaN (a diverged step must not look finite), as the batch norm's own pass does."""
    from sonnet_jax.ops.conv import conv2d_bn_relu

    _needs_winograd()
    x, k, h, g, b, _ = _conv_data((2, 7, 9, 16), 16, seed=3)
    out, mean, var = conv2d_bn_relu(x.at[1, 3, 4, 2].set(jnp.nan), k, h, g, b, BN_EPS, impl="winograd_native")
    assert np.isnan(np.asarray(mean)).all() and np.isnan(np.asarray(var)).all() and np.isnan(np.asarray(out)).all()
    out, mean, var = conv2d_bn_relu(x, k, h, g, b, BN_EPS, impl="winograd_native")
    assert np.isfinite(np.asarray(mean)).all() and np.isfinite(np.asarray(out)).all()


@needs_native
@pytest.mark.parametrize("cout", [32, 48])  # 48 (3 vectors): the plain batch norm kernels after the Winograd forward
def test_conv_bn_relu_matches_the_conv_then_flax_batch_norm(cout):
    """conv_bn_relu (the statistics from the Winograd forward, the batch norm's elementwise pass alone) against
    lax's conv then flax's BN(ReLU(y + bias)): output, statistics and the gradients of x, kernel, bias, gamma and
    beta, with nonzero cotangents of the statistics too."""
    from jax import lax

    from sonnet_jax.ops.conv import conv2d_bn_relu

    _needs_winograd()
    x, k, h, g, b, ct = _conv_data((2, 10, 14, 16), cout, seed=1)
    wm, wv = jnp.linspace(-1, 1, cout), jnp.linspace(2, 0, cout)

    def ours(x, k, h, g, b):
        out, mean, var = conv2d_bn_relu(x, k, h, g, b, BN_EPS, impl="winograd_native")
        return jnp.vdot(out, ct) + jnp.vdot(mean, wm) + jnp.vdot(var, wv), (out, mean, var)

    def theirs(x, k, h, g, b):
        y = lax.conv_general_dilated(x, k, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        z = nn.relu(y + h)
        m = jnp.mean(z, axis=(0, 1, 2))
        v = jnp.mean(jnp.square(z - m), axis=(0, 1, 2))
        out = _flax(y + h, g, b, momentum=0.0)[0]
        return jnp.vdot(out, ct) + jnp.vdot(m, wm) + jnp.vdot(v, wv), (out, m, v)

    args = (x, k, h, g, b)
    (val, fwd), grads = jax.value_and_grad(ours, (0, 1, 2, 3, 4), has_aux=True)(*args)
    (rval, rfwd), rgrads = jax.value_and_grad(theirs, (0, 1, 2, 3, 4), has_aux=True)(*args)
    for o, t in zip(fwd, rfwd):
        _close(o, t, rtol=1e-4, atol=2e-5)  # the Winograd conv's own error: about 1e-5 of its output
    for o, t in zip(grads, rgrads):
        _close(o, t, rtol=1e-3, atol=1e-4)


@needs_native
def test_conv_bn_relu_under_vmap_is_one_call_with_statistics_per_fold():
    """vmapped over folds (per-fold x, kernel and bias): one Winograd forward with statistics for all folds,
    each fold normalised by its own batch statistics, as the per-fold call computes them."""
    from sonnet_jax.ops import onednn
    from sonnet_jax.ops.conv import conv2d_bn_relu

    _needs_winograd()
    folds = 3
    data = [_conv_data((2, 7, 9, 16), 16, seed=10 + i) for i in range(folds)]
    x, k, h = (jnp.stack([d[i] for d in data]) for i in range(3))
    g, b = data[0][3], data[0][4]
    f = lambda x, k, h: conv2d_bn_relu(x, k, h, g, b, BN_EPS, impl="winograd_native")  # noqa: E731
    text = jax.jit(jax.vmap(f)).lower(x, k, h).as_text()
    assert text.count("sonnet_winograd_fwd_stats") == 1 and "sonnet_bnrelu_fwd" not in text
    before = onednn.winograd_isa_calls()
    out, mean, var = jax.vmap(f)(x, k, h)
    assert sum(onednn.winograd_isa_calls().values()) - sum(before.values()) == folds  # one per group, one call
    for i in range(folds):
        for a, c in zip((out[i], mean[i], var[i]), f(x[i], k[i], h[i])):
            _close(a, c, rtol=1e-6, atol=1e-6)
    assert not np.allclose(np.asarray(mean[0]), np.asarray(mean[1]))


@needs_native
@pytest.mark.parametrize("fused_bwd", ["1", "0"])
@pytest.mark.parametrize("folds", [None, 2])
@pytest.mark.parametrize("broadcast", [False, True])
def test_conv_bn_relu_of_addends_is_the_op_of_their_sum(monkeypatch, broadcast, folds, fused_bwd):
    """The input as addends x + x2, or (xb + x) + x2 (xb one channel; the SoNNET's block sums), summed inside the
    Winograd kernels: outputs, statistics and gradients equal, bit for bit, the op of the sum that XLA makes first
    (the 1-channel addend's gradient, a channel sum, to float rounding), vmapped over folds too, with the
    backward as one call or two (SONNET_JAX_WINOGRAD_FUSED_BWD)."""
    from sonnet_jax.ops import onednn

    _needs_winograd()
    monkeypatch.setenv(onednn.WINOGRAD_FUSED_BWD_ENV, fused_bwd)
    shape = (2, 7, 11, 16) if folds is None else (folds, 2, 7, 11, 16)
    x, k, h, g, b, ct = _conv_data(shape, 16, seed=21)
    x2 = _conv_data(shape, 16, seed=22)[0]
    xb = _conv_data(shape[:-1] + (1,), 16, seed=23)[0] if broadcast else None
    pads, hw = ((1, 1), (1, 1)), shape[-3:-1]

    def loss(op):
        def f(x, x2, xb, k, h, g, b, ct):
            out, mean, var = op(x, x2, xb, k, h, g, b)
            return jnp.sum(out * ct) + jnp.sum(mean * mean) + jnp.sum(var), (out, mean, var)

        f = f if folds is None else jax.vmap(f, in_axes=(0, 0, 0 if broadcast else None, None, None, None, None, 0))
        total = lambda *a: tuple(jnp.sum(v) for v in jax.tree_util.tree_leaves(f(*a)[0]))  # noqa: E731
        wrt = (0, 1, 2, 3, 4, 5, 6) if broadcast else (0, 1, 3, 4, 5, 6)
        return jax.jit(lambda *a: (f(*a)[1], jax.grad(lambda *a: sum(total(*a)), wrt)(*a)))

    def summed(x, x2, xb, k, h, g, b):
        total = x + x2 if xb is None else jnp.broadcast_to(xb, x.shape) + x + x2
        return bnrelu.conv_bn_relu(total, k, h, g, b, BN_EPS, pads, hw)

    def added(x, x2, xb, k, h, g, b):
        return bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, hw, x2=x2, xb=xb)

    want, got = loss(summed)(x, x2, xb, k, h, g, b, ct), loss(added)(x, x2, xb, k, h, g, b, ct)
    for a, c in zip(got[0], want[0]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    for i, (a, c) in enumerate(zip(got[1], want[1])):
        if broadcast and i == 2:  # d/dxb: the channel sum of d/dx (a matrix-vector product against XLA's reduce)
            _close(a, c, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    one = (lambda a: a[0]) if folds else (lambda a: a)  # noqa: E731
    text = jax.jit(added).lower(one(x), one(x2), None if xb is None else one(xb), k, h, g, b).as_text()
    assert "stablehlo.add" not in text  # no sum of the addends outside the kernels


@needs_native
def test_conv_bn_relu_of_several_uses_sums_their_cotangents_in_the_kernel():
    """The fused conv + batch norm's output in two uses (the SoNNET's blocks): the gradients of the one output whose
    cotangent is their sum, bit for bit."""
    _needs_winograd()
    x, k, h, g, b, ct = _conv_data((2, 7, 11, 16), 16, seed=51)
    ct2 = _conv_data((2, 7, 11, 16), 16, seed=52)[5]
    pads, hw = ((1, 1), (1, 1)), (7, 11)

    def two(x, k, h, g, b):
        (o1, o2), mean, var = bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, hw, uses=2)
        return jnp.vdot(o1, ct) + jnp.vdot(o2, ct2) + jnp.sum(var)

    def one(x, k, h, g, b):
        out, mean, var = bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, hw)
        return jnp.vdot(out, ct + ct2) + jnp.sum(var)

    got, want = (jax.jit(jax.grad(f, (0, 1, 2, 3, 4)))(x, k, h, g, b) for f in (two, one))
    for a, c in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


@needs_native
def test_conv_bn_relu_refuses_addends_that_do_not_fit():
    _needs_winograd()
    x, k, h, g, b, _ = _conv_data((1, 6, 6, 16), 16)
    pads = ((1, 1), (1, 1))
    with pytest.raises(ValueError, match="second addend must have the input's shape"):
        bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, (6, 6), x2=x[:, :5])
    with pytest.raises(ValueError, match="broadcast addend must have shape \\(1, 6, 6, 1\\)"):
        bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, (6, 6), x2=x, xb=x)
    with pytest.raises(ValueError, match="come with a second one"):
        bnrelu.conv_bn_relu(x, k, h, g, b, BN_EPS, pads, (6, 6), xb=x[..., :1])


@needs_native
def test_conv_bn_relu_refuses_what_it_cannot_run(monkeypatch):
    from sonnet_jax.ops.conv import conv2d_bn_relu, conv_bn_relu_applies

    _needs_winograd()
    x, k, h, g, b, _ = _conv_data((1, 6, 6, 16), 16)
    assert conv_bn_relu_applies(x.shape, k.shape, "winograd_native")
    assert not conv_bn_relu_applies(x.shape, k.shape, "lax")
    assert not conv_bn_relu_applies(x.shape, (5, 5, 16, 16), "winograd_native")
    with pytest.raises(ValueError, match="takes 3x3 'same' convs"):
        conv2d_bn_relu(x, k, h, g, b, BN_EPS, impl="lax")
    with pytest.raises(ValueError, match="gamma, beta and bias of the kernel's output channels"):
        bnrelu.conv_bn_relu(x, k, h[:8], g, b, BN_EPS, ((1, 1), (1, 1)), (6, 6))
    monkeypatch.setenv(bnrelu.FUSED_CONV_BN_ENV, "0")
    assert not conv_bn_relu_applies(x.shape, k.shape, "winograd_native")


def _sonnet_step(
    conv_impl,
    monkeypatch,
    fused: bool,
    folds: int | None = None,
    remat: str = "off",
    conv_stats: bool = True,
    triplet: bool = True,
):
    """Loss, gradients and new batch stats of one SoNNET training step (w = 0.5: 16-channel convs),
    with the fused batch norm on or off (and, on, the statistics summed by the Winograd forward and the native
    first conv, or by the batch norm's own pass after the first conv of oneDNN: ``conv_stats``), optionally
    vmapped over folds; and the compiled HLO text."""
    from sonnet_jax.config import ModelConfig
    from sonnet_jax.models import sonnet
    from sonnet_jax.ops.conv import ConvSpec
    from sonnet_jax.spec import FeatureSpec

    monkeypatch.setenv(bnrelu.FUSED_BN_ENV, "1" if fused else "0")
    monkeypatch.setenv(bnrelu.FUSED_CONV_BN_ENV, "1" if conv_stats else "0")
    monkeypatch.setenv(bnrelu.CONV1_ENV, "1" if conv_stats else "0")
    cfg, spec, conv = ModelConfig(w=0.5, dropout=0.0), FeatureSpec(), ConvSpec(conv_impl)
    rng = np.random.default_rng(0)
    B = 8
    batch = {
        k: jnp.asarray(rng.normal(size=(B, spec.frames, spec.width)), jnp.float32) for k in ("left", "right", "target")
    }
    batch["bite"] = jnp.asarray(rng.normal(size=(B, 2)), jnp.float32)
    v = sonnet.init(jax.random.PRNGKey(0), cfg, spec, triplet=triplet, conv=conv)

    def loss(p, stats, batch):
        v = {"params": p, "batch_stats": stats}
        logits, new = sonnet.apply(v, batch, cfg=cfg, spec=spec, train=True, triplet=triplet, conv=conv, remat=remat)
        return jnp.mean(jnp.square(logits - 0.5)), new

    step = jax.value_and_grad(loss, has_aux=True)
    if folds:
        stack = lambda t: jax.tree_util.tree_map(lambda a: jnp.stack([a * (1 + 0.1 * i) for i in range(folds)]), t)  # noqa: E731
        args = (stack(v["params"]), stack(v["batch_stats"]), stack(batch))
        step = jax.vmap(step)
    else:
        args = (v["params"], v["batch_stats"], batch)
    compiled = jax.jit(step).lower(*args).compile()
    # blocked on here: the native kernels read their environment variables at each call (getenv), and monkeypatch
    # restoring them while this step still ran on XLA's threads crashed a worker once (glibc's setenv frees the
    # environment array that a concurrent getenv is reading)
    return jax.block_until_ready(compiled(*args)), compiled.as_text()


@needs_native
@pytest.mark.slow
@pytest.mark.parametrize("folds", [None, 2])
def test_sonnet_step_with_the_fused_batch_norm_matches_xla(monkeypatch, folds):
    """exec.conv_impl = winograd_native: the training step runs the fused batch norm (the compiled step
    calls it) and gives XLA's batch norm's loss, gradients and running statistics, vmapped over folds too."""
    _needs_winograd()
    runs = {
        "conv stats": _sonnet_step("winograd_native", monkeypatch, True, folds),
        "bn pass": _sonnet_step("winograd_native", monkeypatch, True, folds, conv_stats=False),
    }
    (plain, text_plain) = _sonnet_step("winograd_native", monkeypatch, False, folds)
    text = runs["conv stats"][1]
    # the nine full-resolution blocks: the first (one input channel) gets its statistics from the native first
    # conv, the other eight from the Winograd forward
    assert "sonnet_bnrelu_fwd" not in text
    assert text.count('custom_call_target="sonnet_conv1_fwd_stats"') == 1
    assert text.count('custom_call_target="sonnet_conv1_bwd"') == 1
    assert text.count('custom_call_target="sonnet_winograd_fwd_stats"') == 8
    assert text.count('custom_call_target="sonnet_bnrelu_apply"') == 9
    assert text.count('custom_call_target="sonnet_bnrelu_bwd"') == 9
    # the block sums read inside the Winograd calls, forward and backward: a2, a3 alone, b2, b3, c2, c3 two
    # addends, b1 and c1 three (the 1-channel b0, c0 broadcast)
    assert sorted(re.findall(r"addends = (\d)", text)) == ["1"] * 4 + ["2"] * 8 + ["3"] * 4
    # each block's output one array per use, their gradients summed in its backward: a1, a2, b1, b2 two uses,
    # a3 (b1, b3, conv_ar) and b3 (the pool, c1, c3) three, c1-c3 one
    assert sorted(re.findall(r"cotangents = (\d)", text)) == ["1"] * 3 + ["2"] * 4 + ["3"] * 2
    text = runs["bn pass"][1]
    assert text.count('custom_call_target="sonnet_bnrelu_fwd"') == 9 and "sonnet_winograd_fwd_stats" not in text
    assert "sonnet_conv1" not in text  # the first conv is oneDNN's
    assert "sonnet_bnrelu" not in text_plain and "sonnet_conv1" not in text_plain
    (loss0, stats0), grads0 = plain
    flat = lambda t: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(t)])  # noqa: E731
    for (loss, stats), grads in (r[0] for r in runs.values()):
        _close(loss, loss0, rtol=1e-4, atol=1e-6)  # the native Winograd convs' own error is about 1e-5
        for a, b in zip(jax.tree_util.tree_leaves(stats), jax.tree_util.tree_leaves(stats0)):
            _close(a, b, rtol=1e-4, atol=1e-5)
        # the gradients of a 9-block BN net move by ~1e-3 per ulp of the forward (as the Winograd convs'
        # against lax's do), so as one vector: relative distance 1e-2
        g, g0 = flat(grads), flat(grads0)
        assert np.linalg.norm(g - g0) < 1e-2 * np.linalg.norm(g0)


@needs_native
@pytest.mark.slow
def test_couplet_step_with_the_fused_batch_norm_matches_xla(monkeypatch):
    """The Couplet (branches 1 and 2 only: b1-b3 each read once) with the fused batch norm: XLA's batch norm's loss,
    gradients and running statistics; a1, a2 two uses, a3 three, b1-b3 one."""
    _needs_winograd()
    ((loss, stats), grads), text = _sonnet_step("winograd_native", monkeypatch, True, triplet=False)
    ((loss0, stats0), grads0), _ = _sonnet_step("winograd_native", monkeypatch, False, triplet=False)
    assert sorted(re.findall(r"cotangents = (\d)", text)) == ["1"] * 3 + ["2"] * 2 + ["3"]
    _close(loss, loss0, rtol=1e-4, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(stats), jax.tree_util.tree_leaves(stats0)):
        _close(a, b, rtol=1e-4, atol=1e-5)
    g, g0 = (np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(t)]) for t in (grads, grads0))
    assert np.linalg.norm(g - g0) < 1e-2 * np.linalg.norm(g0)


@needs_native
@pytest.mark.slow
def test_sonnet_step_keeps_xla_batch_norm_without_native_convs(monkeypatch):
    """conv_impl = lax: the native fused batch norm is not used."""
    _, text = _sonnet_step("lax", monkeypatch, True)
    assert "sonnet_bnrelu" not in text


@needs_native
@pytest.mark.slow
def test_the_remat_modes_keep_xla_batch_norm(monkeypatch):
    """exec.remat = conv: the blocks keep XLA's batch norm (the fused one raised the planned memory of
    that mode: docs/models.md), with the native convs."""
    _needs_winograd()
    _, text = _sonnet_step("winograd_native", monkeypatch, True, remat="conv")
    assert "sonnet_bnrelu" not in text and 'custom_call_target="sonnet_winograd_fwd"' in text


@needs_native
@pytest.mark.slow
def test_bench_rows_with_and_without_the_fused_batch_norm():
    """bench_winograd's step row ``winograd_native-xlabn`` compiles the paper step with XLA's batch norm,
    ``winograd_native`` with the fused one (the statistics from the Winograd forward, the shared outputs one per
    use), ``winograd_native-bnpass`` with the fused one's own statistics pass, ``winograd_native-xlasum`` with one
    output per block, ``winograd_native-xlabarrier`` without the pools' opaque barriers, ``winograd_native-dnnconv1``
    with oneDNN's first conv; they count their page faults and CPU time per step."""
    from benchmarks import bench_winograd as BW
    from sonnet_jax.models.registry import model_config
    from sonnet_jax.spec import FeatureSpec

    _needs_winograd()
    cfg = model_config("triplet-sonnet", "paper", w=1.0)
    texts = {}
    labels = ("winograd_native", "winograd_native-avx2-xlabn", "winograd_native-bnpass", "winograd_native-xlasum")
    for label in labels + ("winograd_native-xlabarrier", "winograd_native-dnnconv1"):
        impl, env = BW._impl_of(label)
        _, _, compiled = BW._with_env(lambda impl=impl: BW.prepare_step(cfg, FeatureSpec(), 1, impl), env)()
        texts[label] = compiled.as_text()
    assert "sonnet_bnrelu_fwd" not in texts["winograd_native"]  # the first block's statistics: the native conv's
    assert texts["winograd_native"].count('custom_call_target="sonnet_conv1_fwd_stats"') == 1
    assert texts["winograd_native"].count('custom_call_target="sonnet_winograd_fwd_stats"') == 8
    assert texts["winograd_native-bnpass"].count('custom_call_target="sonnet_bnrelu_fwd"') == 8
    assert texts["winograd_native-dnnconv1"].count('custom_call_target="sonnet_bnrelu_fwd"') == 1
    assert "sonnet_conv1" not in texts["winograd_native-dnnconv1"]
    assert 'custom_call_target="sonnet_onednn_conv_fwd"' in texts["winograd_native-dnnconv1"]
    assert "sonnet_winograd_fwd_stats" not in texts["winograd_native-bnpass"]
    uses = lambda text: sorted(re.findall(r"cotangents = (\d)", text))  # noqa: E731
    assert uses(texts["winograd_native"]) == ["1"] * 3 + ["2"] * 4 + ["3"] * 2
    assert uses(texts["winograd_native-xlasum"]) == ["1"] * 9  # one output per block: XLA sums the gradients
    # the pools of >= 16 channels (conv_ar's, b3's, conv_cr's and bn_cr1's at w = 1) store their indices once
    assert texts["winograd_native"].count('custom_call_target="sonnet_opaque"') == 4
    assert "sonnet_opaque" not in texts["winograd_native-xlabarrier"]
    assert "sonnet_bnrelu" not in texts["winograd_native-avx2-xlabn"]
    assert 'custom_call_target="sonnet_winograd_fwd"' in texts["winograd_native-avx2-xlabn"]
    faults = {}
    BW._interleaved({"a": lambda: np.ones(16 << 20, np.float32)}, 2, faults=faults)  # 64 MiB of fresh pages
    assert len(faults["a"]) == 2 and all(n >= 16 and c >= 0 for n, c in faults["a"])  # >= 16 even in 2 MiB pages
