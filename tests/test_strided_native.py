"""The native strided convs (``_strided.h``: 3x3, stride 2, VALID, fp32, channels in multiples of 16; the SoNNET's
``conv_ar`` / ``conv_cr``), which the oneDNN conv handlers run in place of oneDNN's convolution where they fit
(SONNET_JAX_NATIVE_STRIDED): forward, input and kernel gradient equal lax's for each ISA's kernels, they run exactly
where they fit and the switches let them, per vmapped fold, and the kernel gradient has the same bits at any thread
count. Skipped where the oneDNN library cannot be built; the AVX-512 cases where the CPU lacks AVX-512F."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.hostenv import cpu_flags
from sonnet_jax.ops import conv, native, onednn
from tests.marks import needs_onednn

_FLAGS = cpu_flags() or set()
ISAS = [
    pytest.param("avx2", marks=pytest.mark.skipif("avx2" not in _FLAGS, reason="the CPU lacks AVX2")),
    pytest.param(
        "avx512",
        marks=pytest.mark.skipif(
            "avx512f" not in _FLAGS, reason="the CPU lacks AVX-512F: the AVX-512 strided kernels cannot run here"
        ),
    ),
]

CASES = [  # B, H, W, Cin, Cout
    (2, 19, 23, 64, 32),  # the SoNNET's w = 2 channels, odd extents: every row and column reached
    (3, 12, 14, 32, 16),  # w = 1 channels, even extents: VALID leaves the last row and column to no tap
    (2, 11, 13, 16, 48),  # output channels in two-vector and one-vector strips
    (1, 7, 7, 48, 16),  # input channels in a two-vector and a one-vector strip, a 3 x 3 output
    (2, 90, 37, 32, 16),  # the paper window's height: output rows in runs per image
]


def _arrays(case, seed=0):
    B, H, W, ci, co = case
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(B, H, W, ci)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, ci, co)) / np.sqrt(9 * ci), jnp.float32)
    return x, k


def _passes(impl, stride=2, padding="valid"):
    """(y, dL/dx, dL/dk) of a loss of the conv, jitted: one forward, one input and one kernel gradient pass."""

    @jax.jit
    def run(x, k):
        y, vjp = jax.vjp(lambda x, k: conv.conv2d(x, k, stride=stride, padding=padding, impl=impl), x, k)
        return (y, *vjp(jnp.sin(y)))

    return run


def _close(got, want):
    for a, b in zip(got, want):  # fp32 sums over pixels and taps: the tolerance scales with the largest entry
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-5 * float(np.abs(b).max()))


def _moved(f, *args, isa=None):
    """(f(*args), how far each native strided counter (fwd, bwd_data, bwd_weights) moved during the call)."""
    before = onednn.strided_calls(isa)
    got = jax.block_until_ready(f(*args))
    after = onednn.strided_calls(isa)
    return got, tuple(after[p] - before[p] for p in onednn.STRIDED_PASSES)


def _use(monkeypatch, isa):
    """The native strided kernels of ``isa`` (mode 1 takes them on any ISA; auto only AVX-512's)."""
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "1")
    monkeypatch.setenv("SONNET_JAX_WINOGRAD_ISA", isa)
    for env in (onednn.DGRAD_ENV, onednn.WGRAD_ENV):
        monkeypatch.delenv(env, raising=False)


@needs_onednn
@pytest.mark.parametrize("isa", ISAS)
@pytest.mark.parametrize("case", CASES)
def test_native_strided_passes_match_lax(case, isa, monkeypatch):
    """Each pass equals lax's and runs on the native kernels of the chosen ISA, one call per pass."""
    _use(monkeypatch, isa)
    x, k = _arrays(case)
    want = _passes("lax")(x, k)
    got, moved = _moved(_passes("onednn"), x, k, isa=isa)
    assert moved == (1, 1, 1)
    _close(got, want)
    assert all(onednn.strided_plan(p, case[1:3], case[3], case[4], batch=case[0]) == isa for p in onednn.STRIDED_PASSES)


@needs_onednn
def test_switches_put_the_passes_back_on_onednn(monkeypatch):
    """SONNET_JAX_NATIVE_STRIDED=0 runs every pass on oneDNN; auto takes the native forward and kernel gradient on
    AVX-512 CPUs only (the input gradient stays oneDNN's, which measured as fast);
    a pass whose own switch (SONNET_JAX_ONEDNN_DGRAD / _WGRAD) says gemm or conv runs as that says; the values
    stay lax's; a mistyped value is a ValueError naming the switch."""
    case = CASES[1]
    x, k = _arrays(case)
    want = _passes("lax")(x, k)
    f = _passes("onednn")
    for env in (onednn.DGRAD_ENV, onednn.WGRAD_ENV, "SONNET_JAX_WINOGRAD_ISA"):
        monkeypatch.delenv(env, raising=False)
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "0")
    got, moved = _moved(f, x, k)
    assert moved == (0, 0, 0)
    _close(got, want)
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "auto")
    got, moved = _moved(f, x, k)
    assert moved == ((1, 0, 1) if "avx512f" in _FLAGS else (0, 0, 0))
    assert onednn.strided_plan("bwd_data", case[1:3], case[3], case[4]) is None
    _close(got, want)
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "1")
    g0 = onednn.dgrad_gemm_calls()
    monkeypatch.setenv(onednn.DGRAD_ENV, "gemm")
    monkeypatch.setenv(onednn.WGRAD_ENV, "conv")
    got, moved = _moved(f, x, k)
    assert moved == (1, 0, 0) and onednn.dgrad_gemm_calls() == g0 + 1
    assert onednn.strided_plan("bwd_data", case[1:3], case[3], case[4]) is None
    assert onednn.dgrad_plan(case[1:3], case[3], case[4])[0] is True
    _close(got, want)
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "yes")
    with pytest.raises(ValueError, match=onednn.NATIVE_STRIDED_ENV):
        jax.jit(lambda x, k: conv.conv2d(x, k, stride=2, padding="valid", impl="onednn"))(x, k)


@needs_onednn
@pytest.mark.parametrize(
    "shape, stride, padding",
    [
        ((2, 12, 14, 32, 16), 2, "same"),  # pads
        ((2, 12, 14, 32, 16), 1, "valid"),  # stride 1
        ((2, 12, 14, 8, 16), 2, "valid"),  # input channels not a multiple of 16
        ((2, 12, 14, 32, 24), 2, "valid"),  # output channels not a multiple of 16
    ],
)
def test_what_does_not_fit_stays_on_onednn(shape, stride, padding, monkeypatch):
    """Pads, another stride or channel counts off the vectors keep oneDNN's convolution, with lax's values."""
    monkeypatch.setenv(onednn.NATIVE_STRIDED_ENV, "1")
    x, k = _arrays(shape)
    want = _passes("lax", stride, padding)(x, k)
    got, moved = _moved(_passes("onednn", stride, padding), x, k)
    assert moved == (0, 0, 0)
    _close(got, want)


@needs_onednn
@pytest.mark.parametrize("isa", ISAS)
def test_native_strided_passes_under_vmap_over_folds(isa, monkeypatch):
    """Per-fold weights (the trainer's fold axis, 3 folds): one native pass per fold each, each fold lax's."""
    _use(monkeypatch, isa)
    x, k = _arrays(CASES[0])
    X, K = jnp.stack([x, 0.5 - x, 0.3 * x[::-1]]), jnp.stack([k, -2 * k, k[::-1]])
    want = jax.vmap(_passes("lax"))(X, K)
    got, moved = _moved(jax.vmap(_passes("onednn")), X, K, isa=isa)
    assert moved == (3, 3, 3)
    _close(got, want)


@needs_onednn
@pytest.mark.parametrize("isa", ISAS)
def test_kernel_gradient_has_the_same_bits_at_any_thread_count(isa, monkeypatch):
    """The kernel gradient sums its rows in fixed runs, added in run order: the same bits on 1 and 2 threads and
    at every call (the forward and input gradient write each output once: the same bits too)."""
    _use(monkeypatch, isa)
    x, k = _arrays(CASES[4], seed=3)
    f = _passes("onednn")
    lib = native.lib(onednn=False)
    runs = []
    try:
        for threads in (1, 2, 2, 1):
            lib.sonnet_native_set_threads(threads)
            runs.append([np.asarray(a) for a in f(x, k)])
    finally:
        lib.sonnet_native_set_threads(0)
    for later in runs[1:]:
        for a, b in zip(runs[0], later):
            np.testing.assert_array_equal(a, b)


@needs_onednn
def test_bench_label_dnnstrided_puts_the_strided_convs_on_onednn(monkeypatch):
    """bench_winograd's step suffix ``-dnnstrided``: what runs under the row's environment is oneDNN's strided conv
    (no native strided pass), the row without it the native forward and kernel gradient where auto takes them."""
    from benchmarks import bench_winograd as BW

    monkeypatch.delenv(onednn.NATIVE_STRIDED_ENV, raising=False)
    monkeypatch.delenv("SONNET_JAX_WINOGRAD_ISA", raising=False)
    x, k = _arrays(CASES[1])
    f = _passes("onednn")
    moved = {}
    for label in ("winograd_native", "winograd_native-dnnstrided"):
        impl, env = BW._impl_of(label)
        assert impl == "winograd_native"
        _, moved[label] = _moved(BW._with_env(lambda: f(x, k), env))
    assert moved["winograd_native-dnnstrided"] == (0, 0, 0)
    assert moved["winograd_native"] == ((1, 0, 1) if "avx512f" in _FLAGS else (0, 0, 0))
