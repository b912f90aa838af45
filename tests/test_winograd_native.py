"""Native Winograd F(2x2, 3x3) convolutions (sonnet_jax/ops/_winograd_f2.h, conv_impl="winograd_native")
against lax.conv_general_dilated: forward, input and kernel gradients for the shapes the models use, under
vmap over folds (the Keras parity check: tests/test_parity_keras.py); what falls back, what is refused, and the "auto" choice."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.ops import conv as C
from sonnet_jax.ops import onednn
from sonnet_jax.ops import winograd as W
from tests.test_winograd import PAPER, _close, _model_convs, _parity, _plant, _ref

_OK, _WHY = onednn.winograd_native_support()
# a CPU without AVX2 + FMA may skip; a missing oneDNN extension (the reason then names it) fails CI
pytestmark = pytest.mark.skipif(not _OK, reason=f"native Winograd conv unavailable: {_WHY}")

TARGET = 'custom_call_target="sonnet_winograd_f2_'


def _compiled(fn, *args) -> str:
    return jax.jit(fn).lower(*args).compile().as_text()


def _native_parts(fn, *args) -> set:
    text = _compiled(fn, *args)
    return {p for p in ("fwd", "bwd_data", "bwd_weights") if f'{TARGET}{p}"' in text}


@pytest.mark.parametrize(
    "x_shape,cout,padding",
    [
        ((2, 9, 13, 16), 32, "same"),  # odd sizes: cropped tiles in both directions
        ((3, 10, 7, 32), 16, "valid"),
        ((2, 1, 1, 16), 16, "same"),  # one pixel: every tap but the centre reads padding
        ((2, 2, 3, 16), 16, "same"),
        ((1, 3, 3, 16), 48, "valid"),  # 1x1 output
        ((2, 15, 33, 32), 32, "same"),  # the quick window
    ],
)
def test_matches_lax_forward_and_both_gradients(x_shape, cout, padding):
    _parity(x_shape, (3, 3, x_shape[-1], cout), padding=padding, impl="winograd_native")


@pytest.mark.parametrize("w", [2.0, 1.0])
def test_paper_shape_convs_match_lax(w):
    """Every conv of the paper-size Triplet-SoNNET (T = 90, F = 173) under winograd_native; the wide
    3x3 ones run natively."""
    convs = _model_convs("triplet-sonnet", "paper", PAPER, w=w)
    wide = [c for c in convs if onednn.winograd_native_fits(c[1], c[2], c[4])]
    assert any(k[2] == k[3] == int(32 * w) for _, k, _, _, _ in wide)
    for i, (xs, ks, s, p, d) in enumerate(convs):
        _parity((1,) + tuple(xs[1:]), ks, s, p, d, seed=i, impl="winograd_native")


def test_all_three_passes_run_natively():
    x, k, g = jnp.ones((1, 6, 7, 16)), jnp.ones((3, 3, 16, 32)), jnp.ones((1, 6, 7, 32))
    assert _native_parts(W.fwd_bwd("winograd_native"), x, k, g) == {"fwd", "bwd_data", "bwd_weights"}
    assert " convolution(" not in _compiled(W.fwd_bwd("winograd_native"), x, k, g)


def test_vmap_over_folds_gives_each_fold_its_own_conv():
    F = 3
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(F, 3, 3, 16, 32)) / 12, jnp.float32)
    g = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 32)), jnp.float32)

    def loss(impl):
        return lambda x, k, g: jnp.vdot(C.conv2d(x, k, impl=impl), g)

    vy = jax.vmap(lambda x, k: C.conv2d(x, k, impl="winograd_native"))(x, k)
    vg = jax.jit(jax.vmap(jax.grad(loss("winograd_native"), (0, 1))))(x, k, g)
    for f in range(F):
        _close(vy[f], _ref(x[f], k[f], (1, 1), "same", (1, 1)), f"fold {f} forward")
        rx, rk = jax.grad(loss("lax"), (0, 1))(x[f], k[f], g[f])
        _close(vg[0][f], rx, f"fold {f} input gradient")
        _close(vg[1][f], rk, f"fold {f} kernel gradient")
    assert _native_parts(jax.vmap(jax.value_and_grad(loss("winograd_native"), (0, 1))), x, k, g) == {
        "fwd",
        "bwd_data",
        "bwd_weights",
    }
    sy = jax.vmap(lambda x: C.conv2d(x, k[0], impl="winograd_native"))(x)  # one kernel shared by the folds
    _close(sy[1], _ref(x[1], k[0], (1, 1), "same", (1, 1)), "shared kernel")


@pytest.mark.parametrize(
    "k_shape,stride,dilation",
    [((3, 3, 8, 16), 1, 1), ((3, 3, 16, 24), 1, 1), ((3, 3, 16, 16), 2, 1), ((3, 3, 16, 16), 1, 2), ((1, 1, 16, 16), 1, 1)],
)
def test_other_convs_fall_back(k_shape, stride, dilation):
    """Channels not in multiples of 16, strides, dilations and non-3x3 kernels go to another formulation."""
    x = jnp.ones((1, 9, 11, k_shape[2]))
    fn = lambda x, k: C.conv2d(x, k, stride=stride, dilation=dilation, impl="winograd_native")  # noqa: E731
    assert not _native_parts(fn, x, jnp.ones(k_shape))
    _parity((2, 9, 11, k_shape[2]), k_shape, (stride,) * 2, "same", (dilation,) * 2, impl="winograd_native")


def test_the_kernels_refuse_what_they_cannot_compute():
    """The FFI handlers check the geometry themselves (a caller that skips conv2d's checks gets an error,
    not a wrong result)."""
    x, k = jnp.ones((1, 5, 5, 8)), jnp.ones((3, 3, 8, 8))
    geom = ((1, 1), (1, 1), (1, 1), (1, 1), 0, "winograd")
    with pytest.raises(Exception, match="channels are not multiples of 16"):
        jax.block_until_ready(onednn._conv(x, k, geom, (5, 5)))
    x, k = jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16))
    with pytest.raises(Exception, match="output size does not match"):
        jax.block_until_ready(onednn._conv(x, k, geom, (4, 5)))
    with pytest.raises(ValueError, match="pads 0..2"):
        onednn.winograd_conv(x, k, ((3, 0), (1, 1)), (6, 5))


def test_a_cpu_without_avx2_is_refused_by_name(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Old CPU\nflags\t\t: fpu sse sse2 avx\n")
    ok, why = onednn.winograd_native_support(str(info))
    assert not ok and "AVX2" in why
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (False, why))
    with pytest.raises(ValueError, match="cannot run here: the CPU lacks AVX2"):
        C.conv2d(jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16)), impl="winograd_native")


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the calibrated choice is for CPU")
def test_auto_follows_a_calibration_that_chose_it(tmp_path, monkeypatch):
    x, k = jnp.zeros((2, 10, 12, 32)), jnp.zeros((3, 3, 32, 32))
    times = {"onednn": 2.0, "winograd": 1.5, "winograd_native": 1.0}
    rec = {"choice": W.decide(times, "onednn"), "baseline": "onednn", "times": times, "batch": 8}
    assert rec["choice"] == "winograd_native"
    _plant(tmp_path, monkeypatch, {W.shape_key((10, 12), 32, 32): rec})
    auto = lambda x, k: C.conv2d(x, k, impl="auto")  # noqa: E731
    assert _native_parts(auto, x, k) == {"fwd"}
    assert C.auto_choice(k.shape, 1, "float32", x.shape)[0] == "winograd_native"
    # where it cannot run, the record is not followed
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (False, "no AVX2"))
    choice, why = C.auto_choice(k.shape, 1, "float32", x.shape)
    assert choice is None and "cannot run here" in why
    assert not _native_parts(lambda x, k: C.conv2d(x, k, impl="auto"), x, k)  # a new function: traced anew


def test_decide_takes_the_fastest_winograd_below_the_margin():
    assert W.decide({"onednn": 1.0, "winograd": 0.8, "winograd_native": 0.6}, "onednn") == "winograd_native"
    assert W.decide({"onednn": 1.0, "winograd": 0.6, "winograd_native": 0.8}, "onednn") == "winograd"
    assert W.decide({"onednn": 1.0, "winograd": 0.95, "winograd_native": 0.93}, "onednn") == "onednn"


@pytest.mark.slow
def test_calibrate_times_the_native_formulation(tmp_path, monkeypatch):
    _plant(tmp_path, monkeypatch, {})
    rec = W.calibrate((6, 7), 32, 32, batch=1, rounds=1)
    assert set(rec["times"]) == {rec["baseline"], "winograd", "winograd_native"}
    assert rec["choice"] == W.decide(rec["times"], rec["baseline"])
