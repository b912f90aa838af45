"""2-D convolution in several formulations, numerically equal to ``lax.conv_general_dilated``.

Layout: inputs NHWC ``(B, H, W, Cin)``, kernels HWIO ``(kh, kw, Cin, Cout)``, bias ``(Cout,)``.
Padding follows Keras/TF: ``"same"`` (``pad_total = max((out-1)*s + k - n, 0)``, the extra
row/column after) or ``"valid"``.

Why not just ``lax.conv``: under ``jax.vmap`` over per-fold weights, ``lax.conv`` becomes a grouped
convolution that XLA's CPU backend runs several times slower than the dense one
(docs/models.md). The formulations here are written with slices,
concatenations and ``dot_general`` only, so ``vmap`` turns the fold axis into a batch dimension of
the matmul instead of a feature group.

Implementations (``impl``):

- ``"lax"``: ``lax.conv_general_dilated`` (the oracle; the default on GPU/TPU). Under vmap over
  per-fold weights it becomes a grouped conv (slow on CPU).
- ``"lax_loop"``: the same dense ``lax.conv`` with a custom vmap rule (``jax.custom_batching``) and
  a custom VJP: under vmap with per-fold weights it runs one dense conv per fold (unrolled, the
  fold count is static); with shared weights the fold axis merges into the conv batch. Without
  vmap it is exactly "lax".
- ``"im2col"``: patches from kh*kw shifted strided slices concatenated on the channel axis, then one
  matmul with the ``(kh*kw*Cin, Cout)`` kernel.  The patches are recomputed in the backward pass
  (``jax.checkpoint``) instead of being kept for it: at paper size one layer's patches are
  ~4.6 GB.
- ``"lax_dw"``: ``lax_loop`` (XLA's dense conv forward and input gradient, one dense conv per fold
  under vmap) with the kernel gradient of stride-1 convs computed as cache-sized patch matmuls
  (:func:`_kernel_grad_blocked`) instead of XLA CPU's backward-filter convolution, which runs at
  about a third of the forward's speed. For the wide paper-size convs.
- ``"onednn"``: oneDNN's convolutions as XLA FFI custom calls (:mod:`.onednn`: forward, input
  gradient and kernel gradient; one dense conv per fold under vmap). Needs the ``[onednn]`` extra
  and a C++ compiler; the library is built explicitly (``sonnet-jax env --build``, or a training
  command's first use). The fastest formulation on the CPUs measured (the CI benchmark report,
  ``python3 tasks.py bench``, and ``python -m benchmarks.bench_models``).
- ``"winograd"``: Winograd F(4x4, 3x3) (:mod:`.winograd`): input transform, one batched GEMM per
  transform point, output transform, as pure XLA ops (4x fewer multiplications than direct
  convolution; autodiff and vmap as for the others). For 3x3 kernels at stride 1 without dilation;
  any other conv falls back to what "auto" picks without Winograd.
- ``"winograd_native"``: Winograd F(4x4, 3x3) in native AVX2 + FMA code (``_winograd.h``, built
  into the oneDNN extension library: :func:`onednn.winograd_conv`): forward, input and kernel
  gradient with 4x fewer multiplications, the transforms fused with the GEMMs per cache-sized block
  of tiles. For 3x3 stride-1 undilated convs with channels in multiples of 16 (others fall back as
  for ``"winograd"``); refused on a CPU without AVX2 + FMA.
- ``"auto"``: per backend and shape: on CPU, for float32 3x3 stride-1 convs with at least
  :data:`WIDE_CHANNELS` input and output channels, ``"winograd_native"`` or ``"winograd"`` where a
  calibration on this machine measured it faster for that shape (:func:`winograd.calibrated_choice`,
  which times a paper-size shape on first use; ``sonnet-jax env --calibrate``); otherwise
  ``"onednn"`` when it is available (but :data:`CPU_DEFAULT` for temporal ``k x 1`` kernels with
  fewer than :data:`WIDE_CHANNELS` filters); otherwise
  ``"lax_dw"`` for stride-1 2-D kernels (both sides > 1) with at least :data:`WIDE_CHANNELS`
  input and output channels (the SoNNET's main convs at w >= 1), else :data:`CPU_DEFAULT`
  (docs/models.md); other backends -> lax.

XLA CPU runs its own convolution kernel gradient (what ``"lax"``, ``"lax_loop"`` and a strided
``"lax_dw"`` differentiate to) far slower inside a ``lax.scan`` / while-loop body than outside
one (``git log -- docs/history.md`` has the measurements). The trainer's default epoch driver is such a scan, so
"auto" keeps those paths out of it on CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from sonnet_jax.arch import conv_axis, out_size

from . import IMPLS, PRECISIONS, onednn, winograd

# Chosen from benchmarks/bench_models.py on the 2-core CPU box (docs/models.md): im2col is fastest
# for the narrow convs of the small presets (vmapped over folds); for wide 2-D convs XLA's dense conv
# wins once its slow kernel gradient is replaced by the blocked one (lax_dw).
CPU_DEFAULT = "im2col"
CPU_WIDE = "lax_dw"  # 2-D convs with at least WIDE_CHANNELS input and output channels, on CPU
WIDE_CHANNELS = 32
DW_BLOCK_ROWS = 1024  # output positions per patch block of the blocked kernel gradient


def resolve_impl(impl: str, kernel_shape=None, stride=1, precision: str = "float32", x_shape=None, dilation=1) -> str:
    """Map "auto" to a concrete implementation for the current default backend (and conv shape).

    With the input shape ``x_shape`` (NHWC) too, a float32 3x3 stride-1 undilated conv with at least
    WIDE_CHANNELS input and output channels goes to "winograd" or "winograd_native" when this
    machine's calibration of that shape chose it (:func:`auto_choice` says why); without ``x_shape``
    Winograd is never picked.

    On CPU: "onednn" whenever the oneDNN library is available (:func:`onednn.available`), except
    temporal ``k x 1`` kernels (``k > 1``, the TCN's) with fewer than WIDE_CHANNELS output channels
    in float32 (bfloat16 runs only on oneDNN, so with that precision every conv goes there). Without
    it, only stride-1 convs go to CPU_WIDE: lax_dw's blocked kernel gradient is for stride 1, a
    strided conv would fall back to XLA's own kernel gradient, which XLA CPU runs far slower inside
    a ``lax.scan`` body (the trainer's epoch) than outside one."""
    if impl == "auto":
        if jax.default_backend() != "cpu":
            return "lax"
        if x_shape is not None:
            choice = auto_choice(kernel_shape, stride, precision, x_shape, dilation)[0]
            if choice is not None:
                return choice
        if onednn.available():
            if precision == "bfloat16":
                return "onednn"
            # narrow temporal convs (the small presets' TCN: k x 1 kernels on T x 1 maps, < WIDE_CHANNELS
            # filters) run faster as im2col matmuls than through oneDNN's per-call overhead (docs/models.md)
            if (
                kernel_shape is not None
                and kernel_shape[0] > 1
                and kernel_shape[1] == 1
                and kernel_shape[3] < WIDE_CHANNELS
            ):
                return CPU_DEFAULT
            return "onednn"
        if (
            kernel_shape is not None
            and min(kernel_shape[0], kernel_shape[1]) > 1
            and min(kernel_shape[2], kernel_shape[3]) >= WIDE_CHANNELS
            and _pair(stride) == (1, 1)
        ):
            return CPU_WIDE
        return CPU_DEFAULT
    if impl not in IMPLS:
        raise ValueError(f"unknown conv impl {impl!r}; choose from {('auto',) + IMPLS}")
    return impl


def auto_choice(kernel_shape, stride, precision, x_shape, dilation=1) -> tuple[str | None, str]:
    """("winograd", "winograd_native" or None, why) for a conv of input ``x_shape`` under "auto" on
    CPU: a Winograd formulation only for float32 3x3 stride-1 undilated convs with >= WIDE_CHANNELS
    channels each way whose calibration on this machine measured it at under winograd.MARGIN of the
    other formulation's fwd+bwd time (the fastest of them: winograd.decide)."""
    if precision != "float32" or kernel_shape is None or x_shape is None:
        return None, "not a float32 conv of known shape"
    if not winograd.applicable(kernel_shape, _pair(stride), _pair(dilation)):
        return None, "not a 3x3 stride-1 undilated kernel"
    cin, cout = kernel_shape[2], kernel_shape[3]
    if min(cin, cout) < WIDE_CHANNELS:
        return None, f"fewer than {WIDE_CHANNELS} channels"
    rec = winograd.calibrated_choice(x_shape[1:3], cin, cout)
    if rec is None:
        return None, "not calibrated on this machine (sonnet-jax env --calibrate)"
    t = rec.get("times", {})
    why = ", ".join(f"{k} {v:.3f} s" for k, v in t.items()) + f" fwd+bwd at B={rec.get('batch')} ({rec.get('when')})"
    choice = rec.get("choice")
    if choice == "winograd_native" and not (
        onednn.winograd_native_support()[0] and onednn.winograd_native_fits(kernel_shape, (1, 1), (1, 1))
    ):
        return None, f"calibrated to winograd_native, which cannot run here ({why})"
    return (choice if choice in winograd.FAST else None), why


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


# ---------------------------------------------------------------------------------------------
# "lax_loop": dense lax.conv, with a custom vmap rule that never produces a grouped conv.
#
# Under vmap over the fold axis:
#   - weights not batched (only x): the fold axis is merged into the conv's batch dimension;
#   - weights batched: one dense lax.conv per fold (unrolled; the fold count is static).
# The backward pass is a custom_vjp whose residual computation is itself custom-vmapped the same
# way, so vmap(grad(...)) and grad(vmap(...)) both stay dense.


def _bcast(a, batched, n):
    return a if batched else jnp.broadcast_to(a, (n,) + a.shape)


def _per_fold(fn, axis_size, in_batched, args, merge_ok):
    """Apply ``fn`` (arrays -> array or tuple) once per fold, or once with folds merged into B."""
    x_b, rest_b = in_batched[0], in_batched[1:]
    if merge_ok and x_b and not any(rest_b):
        x = args[0]
        flat = x.reshape((-1,) + x.shape[2:])
        out = fn(flat, *args[1:])
        outs = out if isinstance(out, tuple) else (out,)
        return outs, x.shape[:2]
    args = [_bcast(a, b, axis_size) for a, b in zip(args, in_batched)]
    res = [fn(*[a[i] for a in args]) for i in range(axis_size)]
    if isinstance(res[0], tuple):
        return tuple(jnp.stack(r) for r in zip(*res)), None
    return (jnp.stack(res),), None


def _kernel_grad_blocked(x, g, kh, kw, padding, dilation, rows=DW_BLOCK_ROWS):
    """dK of a stride-1 conv, ``sum over positions of patch^T g``, in blocks of ``rows`` positions.

    On the flattened padded grid (``n = (b*Hp + h)*Wp + w``) kernel tap (i, j) pairs input row
    ``n + i*dh*Wp + j*dw`` with gradient row ``n``; the gradient is zero-padded onto the same grid
    (no output there), which keeps every tap inside its own image. Substituting ``m = n + j*dw``,
    ``dK[i, j] = sum_m X[m + i*dh*Wp]^T G[m - j*dw]``, so with the kh row-shifted copies of X side
    by side (``rows x kh*Cin``) and the kw shifted copies of G side by side (``rows x kw*Cout``) one
    matmul per block gives every tap at once: block (i, j) of the ``(kh*Cin, kw*Cout)`` product.
    Blocks stay in cache and are accumulated over a ``lax.scan``: this avoids both writing a whole
    patch matrix (memory-bound on the CPU box) and XLA CPU's backward-filter convolution, which runs
    at about a third of the forward's speed. Under vmap over folds the matmuls become batched.
    """
    dh, dw = dilation
    xp = _padded(x, kh, kw, 1, 1, padding, dilation)
    B, hp, wp, cin = xp.shape
    ho, wo, cout = g.shape[1], g.shape[2], g.shape[3]
    n = B * hp * wp
    front = (kw - 1) * dw  # G is read up to (kw-1)*dw rows before m
    m_total = n + front  # m = n + j*dw ranges over [0, n + front)
    nb = -(-m_total // rows)
    xoffs = [i * dh * wp for i in range(kh)]
    goffs = [front - j * dw for j in range(kw)]
    X = jnp.pad(xp.reshape(n, cin), ((0, nb * rows - n + xoffs[-1]), (0, 0)))
    gp = jnp.pad(g, ((0, 0), (0, hp - ho), (0, wp - wo), (0, 0))).reshape(n, cout)
    G = jnp.pad(gp, ((front, nb * rows - n), (0, 0)))  # G[k] = g[k - front]
    base = jnp.arange(rows)[:, None]
    xidx, gidx = base + jnp.asarray(xoffs)[None, :], base + jnp.asarray(goffs)[None, :]

    def block(acc, s):
        st = s * rows
        # the shifted copies side by side, as one gather each (measured faster than slices + concat
        # at 32 channels, equal at 64); every index is in bounds by construction
        xc = X.at[st + xidx].get(mode="promise_in_bounds").reshape(rows, kh * cin)
        gc = G.at[st + gidx].get(mode="promise_in_bounds").reshape(rows, kw * cout)
        return acc + lax.dot_general(xc, gc, (((0,), (0,)), ((), ()))), None

    acc, _ = lax.scan(block, jnp.zeros((kh * cin, kw * cout), jnp.float32), jnp.arange(nb))
    # acc[i*Cin + c, j*Cout + d] = dK[i, j, c, d]
    return acc.reshape(kh, cin, kw, cout).transpose(0, 2, 1, 3).astype(x.dtype)


def _input_grad_stride1(x_shape, k, g, padding, dilation):
    """dx of a stride-1 conv as the dense conv of g with the flipped, in/out-swapped kernel.

    What autodiff of lax.conv gives, written out so that the swapped kernel is a real HWIO array
    (the barrier stops XLA from folding the transpose into the conv's dimension numbers): inside
    a while-loop body XLA CPU runs an ``01oi``-kernel conv on its slow generic path (0.4 s vs
    0.05-0.1 s per 64-channel conv at paper shapes, B = 8), outside one it picks YNNPACK."""
    kh, kw = k.shape[:2]
    ekh, ekw = (kh - 1) * dilation[0] + 1, (kw - 1) * dilation[1] + 1
    ph, pw = _conv_pads(x_shape, kh, kw, 1, 1, padding, dilation)
    kt = lax.optimization_barrier(jnp.flip(k, (0, 1)).transpose(0, 1, 3, 2))
    return lax.conv_general_dilated(
        g,
        kt,
        (1, 1),
        [(ekh - 1 - ph[0], ekh - 1 - ph[1]), (ekw - 1 - pw[0], ekw - 1 - pw[1])],
        rhs_dilation=dilation,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )


def _make_lax_loop(stride, padding, dilation, blocked_dw=False):
    def dense(x, k):
        return _conv_lax(x, k, stride, padding, dilation)

    def dense_vjp(x, k, g):
        _, pull = jax.vjp(dense, x, k)
        return pull(g)

    @jax.custom_batching.custom_vmap
    def fwd_core(x, k):
        return dense(x, k)

    @fwd_core.def_vmap
    def _fwd_rule(axis_size, in_batched, x, k):
        (y,), lead = _per_fold(fwd_core, axis_size, in_batched, (x, k), merge_ok=True)
        if lead is not None:
            y = y.reshape(lead + y.shape[1:])
        return y, True

    @jax.custom_batching.custom_vmap
    def bwd_core(x, k, g):
        return dense_vjp(x, k, g)

    @bwd_core.def_vmap
    def _bwd_rule(axis_size, in_batched, x, k, g):
        # dk is needed per batched item, so no merging into the conv batch: one dense vjp per fold.
        outs, _ = _per_fold(bwd_core, axis_size, in_batched, (x, k, g), merge_ok=False)
        return outs, (True, True)

    @jax.custom_batching.custom_vmap
    def dx_core(x, k, g):  # used by the blocked-dw backward only, which is for stride 1
        return _input_grad_stride1(x.shape, k, g, padding, dilation)

    @dx_core.def_vmap
    def _dx_rule(axis_size, in_batched, x, k, g):
        (dx,), _ = _per_fold(dx_core, axis_size, in_batched, (x, k, g), merge_ok=False)
        return dx, True

    @jax.custom_vjp
    def conv(x, k):
        return fwd_core(x, k)

    def conv_fwd(x, k):
        return fwd_core(x, k), (x, k)

    def conv_bwd(res, g):
        x, k = res
        if blocked_dw and stride == (1, 1):
            return dx_core(x, k, g), _kernel_grad_blocked(x, g, k.shape[0], k.shape[1], padding, dilation)
        return bwd_core(x, k, g)

    conv.defvjp(conv_fwd, conv_bwd)
    return conv


_LAX_LOOP_CACHE: dict = {}


def _conv_lax_loop(x, kernel, stride, padding, dilation=(1, 1), blocked_dw=False):
    key = (stride, padding, dilation, blocked_dw)
    if key not in _LAX_LOOP_CACHE:
        _LAX_LOOP_CACHE[key] = _make_lax_loop(stride, padding, dilation, blocked_dw)
    return _LAX_LOOP_CACHE[key](x, kernel)


def _conv_lax_dw(x, kernel, stride, padding, dilation=(1, 1)):
    return _conv_lax_loop(x, kernel, stride, padding, dilation, blocked_dw=True)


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


def _conv_winograd(x, kernel, stride, padding, dilation=(1, 1)):
    if not winograd.applicable(kernel.shape, stride, dilation):
        # strided, dilated or non-3x3 convs: what "auto" picks for them without Winograd
        return _IMPL_FN[resolve_impl("auto", kernel.shape, stride)](x, kernel, stride, padding, dilation)
    return winograd.conv3x3(x, kernel, padding, winograd.DEFAULT_TILE, remat=False)


_IMPL_FN = {
    "lax": _conv_lax,
    "im2col": _conv_im2col,
    "lax_loop": _conv_lax_loop,
    "lax_dw": _conv_lax_dw,
    "onednn": _conv_onednn,
    "winograd": _conv_winograd,
    "winograd_native": _conv_winograd_native,
}


def conv2d(x, kernel, bias=None, *, stride=1, padding="same", dilation=1, impl="auto", precision="float32"):
    """2-D convolution, NHWC x HWIO -> NHWC, plus bias.

    ``stride``/``dilation`` an int or pair; ``padding`` "same" or "valid" (Keras semantics);
    ``impl`` one of "auto", "lax", "lax_loop", "lax_dw", "im2col", "onednn", "winograd",
    "winograd_native" ("auto" picks per backend and channel count: :func:`resolve_impl`). ``precision``: "float32",
    or "bfloat16" (mixed precision: operands rounded to bfloat16, fp32 accumulation and output;
    oneDNN only, where it runs on the CPU's AMX/AVX-512-BF16 units). Raises ValueError when the
    output would be empty or the precision is not available with the impl.
    """
    stride, dilation = _pair(stride), _pair(dilation)
    padding = padding.lower()
    _check(x, kernel, stride, padding, dilation)
    if precision not in PRECISIONS:
        raise ValueError(f"conv precision must be one of {PRECISIONS}, got {precision!r}")
    name = resolve_impl(impl, kernel.shape, stride, precision, x_shape=x.shape, dilation=dilation)
    if precision == "bfloat16":
        native, why = onednn.native_bf16()
        if not native:
            raise ValueError(f"conv precision 'bfloat16' needs a CPU with native bf16: {why}; use float32")
        if name != "onednn":
            raise ValueError(
                f"conv precision 'bfloat16' needs conv impl 'onednn' (here {impl!r} -> {name!r}"
                + (f"; oneDNN: {onednn.unavailable_reason()}" if not onednn.available() else "")
                + ")"
            )
        y = _conv_onednn(x, kernel, stride, padding, dilation, bf16=True)
    else:
        y = _IMPL_FN[name](x, kernel, stride, padding, dilation)
    if bias is not None:
        y = y + bias
    return y


def conv_flops(x_shape, kernel_shape, stride=1, padding="same") -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward conv."""
    sh, sw = _pair(stride)
    kh, kw, cin, cout = kernel_shape
    ho, wo = out_size(x_shape[1], kh, sh, padding), out_size(x_shape[2], kw, sw, padding)
    return 2 * x_shape[0] * ho * wo * kh * kw * cin * cout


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
