"""2-D convolution in three formulations, numerically equal to ``lax.conv_general_dilated``.

Layout: inputs NHWC ``(B, H, W, Cin)``, kernels HWIO ``(kh, kw, Cin, Cout)``, bias ``(Cout,)``.
Padding follows Keras/TF: ``"same"`` (``pad_total = max((out-1)*s + k - n, 0)``, the extra
row/column after) or ``"valid"``.

Why not just ``lax.conv``: under ``jax.vmap`` over per-fold weights, ``lax.conv`` becomes a grouped
convolution that XLA's CPU backend runs several times slower than the dense one, and XLA CPU runs its
own convolution kernel gradient far slower inside a ``lax.scan`` body (the trainer's epoch) than
outside one (docs/models.md).

Implementations (``impl``, :data:`sonnet_jax.ops.IMPLS`):

- ``"lax"``: ``lax.conv_general_dilated`` (the oracle; the default on GPU/TPU).
- ``"im2col"``: the pure-XLA CPU formulation: patches from kh*kw shifted strided slices
  concatenated on the channel axis, then one matmul with the ``(kh*kw*Cin, Cout)`` kernel (under
  vmap a batched matmul, so per-fold weights stay dense; its gradients are matmuls too). The patches
  are recomputed in the backward pass (``jax.checkpoint``) instead of being kept for it.
- the native kernels, XLA FFI custom calls (:mod:`.onednn`; the library is built explicitly:
  ``sonnet-jax env --build``, or a training command's first use):
  ``"onednn"``: oneDNN's convolutions (forward, input and kernel gradient; one dense conv per fold
  under vmap); ``"winograd_native"``: Winograd F(6x6, 3x3) in native AVX2 / AVX-512 code for 3x3
  stride-1 undilated convs with channels in multiples of 16 (any other conv falls back to what
  "auto" picks for it without Winograd); refused on a CPU without AVX2 + FMA.
- ``"auto"``: per backend and shape (:func:`resolve_impl`): off CPU ``"lax"``; on CPU
  ``"winograd_native"`` where this machine's calibration of the shape chose it
  (:mod:`.calibration`, only read here: ``sonnet-jax env --calibrate`` or ``plan`` / ``loso``
  measure), else ``"onednn"`` where the library is loaded (``"im2col"`` for the TCN's narrow
  ``k x 1`` convs, where oneDNN's per-call overhead dominates), else ``"im2col"``.

:func:`recording` collects the formulation each conv call resolved to while a program is traced
(:mod:`.record` writes them into a run directory).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from sonnet_jax.arch import conv_axis

from . import IMPLS, PRECISIONS, bnrelu, calibration, native, onednn

WIDE_CHANNELS = 32  # "auto" looks for a calibrated Winograd choice at 3x3 convs this wide (in and out)
NARROW_TEMPORAL = "im2col"  # "auto" for the TCN's narrow k x 1 convs, also where oneDNN is loaded
_RECORDERS: list = []  # the open recording() lists


def resolve_impl(impl: str, kernel_shape=None, stride=1, precision: str = "float32", x_shape=None, dilation=1) -> str:
    """Map "auto" to a concrete implementation for the current default backend (and conv shape);
    ValueError naming the valid ones for an unknown ``impl``.

    With the input shape ``x_shape`` (NHWC) too, a float32 3x3 stride-1 undilated conv with at least
    WIDE_CHANNELS input and output channels goes to "winograd_native" when this machine's
    calibration of that shape chose it (:func:`auto_choice` says why); without ``x_shape`` it never does.

    On CPU: "onednn" whenever the native library is loaded (:func:`native.available`), except
    temporal ``k x 1`` kernels (``k > 1``, the TCN's) with fewer than WIDE_CHANNELS output channels
    in float32 (bfloat16 runs only on oneDNN, so with that precision every conv goes there), which
    go to "im2col"; without the library, "im2col"."""
    if impl == "auto":
        if jax.default_backend() != "cpu":
            return "lax"
        if x_shape is not None:
            choice = auto_choice(kernel_shape, stride, precision, x_shape, dilation)[0]
            if choice is not None:
                return choice
        if not native.available():
            return "im2col"
        if precision == "bfloat16":
            return "onednn"
        narrow_temporal = (
            kernel_shape is not None
            and kernel_shape[0] > 1
            and kernel_shape[1] == 1
            and kernel_shape[3] < WIDE_CHANNELS
        )
        return NARROW_TEMPORAL if narrow_temporal else "onednn"
    if impl not in IMPLS:
        raise ValueError(f"unknown conv impl {impl!r}; choose one of {['auto', *IMPLS]}")
    return impl


def auto_choice(kernel_shape, stride, precision, x_shape, dilation=1) -> tuple[str | None, str]:
    """("winograd_native" or None, why) for a conv of input ``x_shape`` under "auto" on CPU: only for
    float32 3x3 stride-1 undilated convs with >= WIDE_CHANNELS channels each way (in multiples of
    16) whose calibration on this machine measured the native Winograd kernels at under
    calibration.MARGIN of oneDNN's fwd+bwd time. Reads the calibration file; never times anything."""
    if precision != "float32" or kernel_shape is None or x_shape is None:
        return None, "not a float32 conv of known shape"
    if not onednn.winograd_native_fits(kernel_shape, _pair(stride), _pair(dilation)):
        return None, "not a 3x3 stride-1 undilated kernel with channels in multiples of 16"
    cin, cout = kernel_shape[2], kernel_shape[3]
    if min(cin, cout) < WIDE_CHANNELS:
        return None, f"fewer than {WIDE_CHANNELS} channels"
    rec = calibration.load_calibration().get(calibration.shape_key(x_shape[1:3], cin, cout))
    if rec is None:
        return None, "not calibrated on this machine (sonnet-jax env --calibrate)"
    t = rec.get("times", {})
    why = ", ".join(f"{k} {v:.3f} s" for k, v in t.items()) + f" fwd+bwd at B={rec.get('batch')} ({rec.get('when')})"
    choice = rec.get("choice")
    if choice == "winograd_native" and not onednn.winograd_native_support()[0]:
        return None, f"calibrated to winograd_native, which cannot run here ({why})"
    return (choice if choice in calibration.FAST else None), why


@contextlib.contextmanager
def recording():
    """Inside, every conv2d call (at trace time) appends {"shape", "impl", "resolved", "args"} to the
    list this yields: ``shape`` names the input's H x W x Cin, the kernel, stride, dilation and
    precision (:func:`shape_name`); ``args`` = (x shape, kernel shape, stride, dilation, precision)."""
    seen: list = []
    _RECORDERS.append(seen)
    try:
        yield seen
    finally:
        _RECORDERS.remove(seen)


def shape_name(x_shape, kernel_shape, stride, dilation, precision) -> str:
    """A conv's shape as a record key, e.g. ``90x173x32 * 3x3->32 s1x1 d1x1 float32`` (no batch size)."""
    (sh, sw), (dh, dw) = _pair(stride), _pair(dilation)
    kh, kw, _, cout = kernel_shape
    h, w, c = x_shape[1:]
    return f"{h}x{w}x{c} * {kh}x{kw}->{cout} s{sh}x{sw} d{dh}x{dw} {precision}"


def _pair(v) -> tuple[int, int]:
    if isinstance(v, int):
        return (v, v)
    v = tuple(int(a) for a in v)
    if len(v) != 2:
        raise ValueError(f"expected an int or a pair, got {v!r}")
    return v


def _check(x, kernel, stride, padding, dilation=(1, 1)):
    if x.ndim != 4 or kernel.ndim != 4:
        raise ValueError(f"conv2d wants x (B,H,W,C) and kernel (kh,kw,Cin,Cout); got {x.shape}, {kernel.shape}")
    if x.shape[-1] != kernel.shape[2]:
        raise ValueError(f"conv2d channel mismatch: x has {x.shape[-1]}, kernel expects {kernel.shape[2]}")
    kh, kw = kernel.shape[:2]
    sh, sw = stride
    ho, _ = conv_axis(x.shape[1], kh, sh, padding, dilation[0])
    wo, _ = conv_axis(x.shape[2], kw, sw, padding, dilation[1])
    if ho <= 0 or wo <= 0:
        raise ValueError(
            f"conv2d: input {x.shape[1]}x{x.shape[2]} too small for kernel {kh}x{kw} "
            f"(dilation {dilation}), stride {stride}, padding {padding!r}"
        )
    return kh, kw, sh, sw, ho, wo


def _conv_pads(x_shape, kh, kw, sh, sw, padding, dilation=(1, 1)):
    """((top, bottom), (left, right)) zero padding of an NHWC input (sonnet_jax.arch.conv_axis)."""
    _, ph = conv_axis(x_shape[1], kh, sh, padding, dilation[0])
    _, pw = conv_axis(x_shape[2], kw, sw, padding, dilation[1])
    return ph, pw


def _padded(x, kh, kw, sh, sw, padding, dilation=(1, 1)):
    ph, pw = _conv_pads(x.shape, kh, kw, sh, sw, padding, dilation)
    if ph == (0, 0) and pw == (0, 0):
        return x
    return jnp.pad(x, ((0, 0), ph, pw, (0, 0)))


def _tap(xp, i, j, sh, sw, ho, wo):
    """The input pixels that kernel tap (i, j) multiplies, for every output position."""
    return lax.slice(
        xp, (0, i, j, 0), (xp.shape[0], i + sh * (ho - 1) + 1, j + sw * (wo - 1) + 1, xp.shape[3]), (1, sh, sw, 1)
    )


def _mm(a, b):
    # (..., K) x (K, N) -> (..., N) as one dot_general; under vmap the fold axis becomes a batch dim.
    return lax.dot_general(a, b, (((a.ndim - 1,), (0,)), ((), ())))


def _conv_lax(x, kernel, stride, padding, dilation=(1, 1)):
    return lax.conv_general_dilated(
        x,
        kernel,
        window_strides=stride,
        padding=padding.upper(),
        rhs_dilation=dilation,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )


@partial(jax.checkpoint, static_argnums=(2, 3, 4))
def _conv_im2col(x, kernel, stride, padding, dilation=(1, 1)):
    kh, kw, sh, sw, ho, wo = _check(x, kernel, stride, padding, dilation)
    dh, dw = dilation
    xp = _padded(x, kh, kw, sh, sw, padding, dilation)
    if kh == 1 and kw == 1:
        cols = _tap(xp, 0, 0, sh, sw, ho, wo)
    else:
        cols = jnp.concatenate(
            [_tap(xp, i * dh, j * dw, sh, sw, ho, wo) for i in range(kh) for j in range(kw)], axis=-1
        )
    return _mm(cols, kernel.reshape(kh * kw * kernel.shape[2], kernel.shape[3]))


def _conv_onednn(x, kernel, stride, padding, dilation=(1, 1), bf16=False):
    kh, kw, sh, sw, ho, wo = _check(x, kernel, stride, padding, dilation)
    pads = _conv_pads(x.shape, kh, kw, sh, sw, padding, dilation)
    if x.shape[2] == 1 and kw == 1 and wo == 1:
        # a 1-D conv along H (the TCN's): oneDNN's brgemm kernels tile the output width, so hand it
        # the same bytes as a 1 x H image (NHWC with W = 1 is laid out like H = 1): measured 3x
        # faster for the TCN's 519 -> 50 input conv and its dilated 50 -> 50 convs at paper shapes
        b, h, _, c = x.shape
        y = onednn.conv(
            x.reshape(b, 1, h, c),
            kernel.reshape(1, kh, *kernel.shape[2:]),
            (1, sh),
            ((0, 0), pads[0]),
            (1, dilation[0]),
            (1, ho),
            bf16,
        )
        return y.reshape(b, ho, 1, y.shape[-1])
    return onednn.conv(x, kernel, stride, pads, dilation, (ho, wo), bf16)


def _conv_winograd_native(x, kernel, stride, padding, dilation=(1, 1)):
    if not onednn.winograd_native_fits(kernel.shape, stride, dilation):
        # strided, dilated, non-3x3 or odd-channel convs: what "auto" picks for them without Winograd
        return _IMPL_FN[resolve_impl("auto", kernel.shape, stride)](x, kernel, stride, padding, dilation)
    kh, kw, sh, sw, ho, wo = _check(x, kernel, stride, padding, dilation)
    return onednn.winograd_conv(x, kernel, _conv_pads(x.shape, kh, kw, sh, sw, padding, dilation), (ho, wo))


_IMPL_FN = {
    "lax": _conv_lax,
    "im2col": _conv_im2col,
    "onednn": _conv_onednn,
    "winograd_native": _conv_winograd_native,
}


def _record(impl: str, resolved: str, args) -> None:
    """A traced conv, for the open recording() lists; ``args`` = (x shape, kernel shape, stride, dilation,
    precision)."""
    for seen in _RECORDERS:
        seen.append({"shape": shape_name(*args), "impl": impl, "resolved": resolved, "args": args})


def conv2d(x, kernel, bias=None, *, stride=1, padding="same", dilation=1, impl="auto", precision="float32"):
    """2-D convolution, NHWC x HWIO -> NHWC, plus bias.

    ``stride``/``dilation`` an int or pair; ``padding`` "same" or "valid" (Keras semantics);
    ``impl`` one of "auto", "lax", "im2col", "onednn", "winograd_native" ("auto" picks per backend
    and shape: :func:`resolve_impl`). ``precision``: "float32", or "bfloat16" (mixed precision:
    operands rounded to bfloat16, fp32 accumulation and output; oneDNN only, where it runs on the
    CPU's AMX/AVX-512-BF16 units). Raises ValueError when the output would be empty or the
    precision is not available with the impl.
    """
    stride, dilation = _pair(stride), _pair(dilation)
    padding = padding.lower()
    _check(x, kernel, stride, padding, dilation)
    if precision not in PRECISIONS:
        raise ValueError(f"conv precision must be one of {PRECISIONS}, got {precision!r}")
    name = resolve_impl(impl, kernel.shape, stride, precision, x_shape=x.shape, dilation=dilation)
    _record(impl, name, (x.shape, kernel.shape, stride, dilation, precision))
    if precision == "bfloat16":
        ok, why = onednn.native_bf16()
        if not ok:
            raise ValueError(f"conv precision 'bfloat16' needs a CPU with native bf16: {why}; use float32")
        if name != "onednn":
            raise ValueError(
                f"conv precision 'bfloat16' needs conv impl 'onednn' (here {impl!r} -> {name!r}"
                + (f"; oneDNN: {native.unavailable_reason()}" if not native.available() else "")
                + ")"
            )
        y = _conv_onednn(x, kernel, stride, padding, dilation, bf16=True)
    else:
        y = _IMPL_FN[name](x, kernel, stride, padding, dilation)
    if bias is not None:
        y = y + bias
    return y


def conv_bn_relu_applies(x_shape, kernel_shape, impl="auto", precision="float32") -> bool:
    """Whether :func:`conv2d_bn_relu` takes this conv: a 3x3 "same" conv that :func:`conv2d` would run as a native
    Winograd one (``impl``, ``precision``, the shapes: :func:`resolve_impl`), with the fused batch norm's library
    loaded and ``SONNET_JAX_FUSED_CONV_BN`` not 0 (bnrelu.conv_bn_relu_enabled; read when a step is traced); or,
    one input channel, fp32, the native first conv (bnrelu.conv1_applies: ``SONNET_JAX_NATIVE_CONV1`` not 0)."""
    if x_shape[-1] == 1 and precision == "float32":
        return bnrelu.conv1_applies(x_shape, kernel_shape)
    if not (bnrelu.conv_bn_relu_enabled() and bnrelu.support()[0]):
        return False
    if tuple(kernel_shape[:2]) != (3, 3) or not onednn.winograd_native_fits(kernel_shape, (1, 1), (1, 1)):
        return False
    return resolve_impl(impl, kernel_shape, 1, precision, x_shape=x_shape) == "winograd_native"


def conv2d_bn_relu(
    x, kernel, bias, gamma, beta, eps: float, *, impl="auto", precision="float32", x2=None, xb=None, uses: int = 1
):
    """``(out, mean, var)`` of batch norm in training mode (batch statistics) of ``relu(conv2d(x, kernel, bias,
    padding="same"))``, the SoNNET's full-resolution block, where that conv runs as a native Winograd one
    (:func:`conv_bn_relu_applies`): the Winograd forward sums the batch statistics as it writes the conv's output
    (sonnet_jax/ops/bnrelu.py :func:`~sonnet_jax.ops.bnrelu.conv_bn_relu`; ``x2``, ``xb``: the input as the addends
    x + x2 or (xb + x) + x2, summed where the kernels read it; ``uses``: out as that many arrays, one per consumer,
    as :func:`~sonnet_jax.ops.bnrelu.bn_relu`'s). A one-channel x (a branch's first block) runs as the native
    first conv instead (:func:`~sonnet_jax.ops.bnrelu.conv1_bn_relu`, no addends). ValueError elsewhere."""
    if not conv_bn_relu_applies(x.shape, kernel.shape, impl, precision):
        raise ValueError(
            f"conv2d_bn_relu takes 3x3 'same' convs that run as native Winograd ones; not {x.shape} * "
            f"{kernel.shape} with impl {impl!r}, precision {precision!r} here"
        )
    _check(x, kernel, (1, 1), "same", (1, 1))
    if x.shape[-1] == 1:
        if x2 is not None or xb is not None:
            raise ValueError("conv2d_bn_relu of a one-channel input (the native first conv) takes no addends")
        return bnrelu.conv1_bn_relu(x, kernel, bias, gamma, beta, eps, uses=uses)
    _record(impl, "winograd_native", (x.shape, kernel.shape, (1, 1), (1, 1), precision))
    pads = _conv_pads(x.shape, 3, 3, 1, 1, "same")
    return bnrelu.conv_bn_relu(x, kernel, bias, gamma, beta, eps, pads, x.shape[-3:-1], x2=x2, xb=xb, uses=uses)


@dataclass(frozen=True)
class ConvSpec:
    """How a model's convolutions run (ExecConfig.conv_impl / conv_precision): not part of a run's
    identity, every implementation computes the same function."""

    impl: str = "auto"
    precision: str = "float32"

    def general_dilated(self):
        """A ``lax.conv_general_dilated``-compatible function (flax ``nn.Conv(conv_general_dilated=...)``)
        that runs :func:`conv2d` with this implementation. NHWC x HWIO, "SAME"/"VALID" padding."""
        return partial(_general_dilated, impl=self.impl, conv_precision=self.precision)


def _general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count=1,
    precision=None,
    *,
    impl,
    conv_precision,
):
    if feature_group_count != 1 or (lhs_dilation is not None and tuple(lhs_dilation) != (1,) * len(lhs_dilation)):
        raise ValueError("sonnet_jax convolutions support feature_group_count 1 and no input dilation only")
    if not isinstance(padding, str) or padding.upper() not in ("SAME", "VALID"):
        raise ValueError(f"sonnet_jax convolutions take 'SAME' or 'VALID' padding, got {padding!r}")
    if lhs.ndim != 4:
        raise ValueError(f"sonnet_jax convolutions are 2-D (NHWC), got input shape {lhs.shape}")
    return conv2d(
        lhs,
        rhs,
        None,
        stride=tuple(window_strides),
        padding=padding.lower(),
        dilation=tuple(rhs_dilation) if rhs_dilation is not None else 1,
        impl=impl,
        precision=conv_precision,
    )
