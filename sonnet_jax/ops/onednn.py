"""The native convolutions as XLA FFI custom calls: oneDNN's (``exec.conv_impl="onednn"``) and the
native Winograd F(6x6, 3x3) kernels (``"winograd_native"``).

XLA CPU hands convolutions to YNNPACK, which runs the SoNNET's wide 3x3 convs well below the
matmul roofline inside a training step and differentiates them through a much slower kernel
gradient. oneDNN's brgemm convolutions (what TensorFlow and so the Keras reference use) are faster
at both (the CI benchmark report compares them). The library of FFI handlers (forward, input
gradient, kernel gradient of each) is built, cached and loaded by :mod:`.native`.

The backward passes of an fp32 conv (any stride, no dilation) can run as per-tap GEMMs over bands of
rows (oneDNN's sgemm, one band per OpenMP thread at a time; ``_conv_gemm.h``). By default (``auto``)
the kernel gradient does where oneDNN's own kernel for it is not a brgemm one (channels >= 16 at
stride 1, >= 32 strided): on AVX2-only CPUs with oneDNN 3.2, whose older direct kernel takes about 3x
the forward's time there, and for strided convs, whose kernel gradient oneDNN runs with its older
direct kernel on AVX-512 too; the input gradient keeps oneDNN's kernels, faster where measured,
except for a one-channel input with >= 32 output channels (docs/models.md). ``SONNET_JAX_ONEDNN_WGRAD``
(kernel gradient) and ``SONNET_JAX_ONEDNN_DGRAD`` (input gradient) = ``auto`` (default) | ``gemm``
(wherever the GEMMs fit) | ``conv`` (oneDNN's convolution always), read at each call;
:func:`wgrad_plan` and :func:`dgrad_plan` say what a shape gets here.

The SoNNET's strided 3x3 convs (stride 2, VALID, channels in multiples of 16) run their forward and kernel
gradient on native kernels instead (``_strided.h``) on CPUs with AVX-512F, where those measured faster than
oneDNN's older direct kernels: ``SONNET_JAX_NATIVE_STRIDED`` (:data:`NATIVE_STRIDED_ENV`), read at each call;
:func:`strided_plan` says what a shape gets here, :func:`strided_calls` counts what ran.

Under ``jax.vmap`` (the trainer's fold axis) the custom calls get the fold axis as a leading
dimension (``vmap_method="broadcast_all"``) and run one dense convolution per fold, so per-fold
weights never become a grouped convolution. The VJP is a ``jax.custom_vjp`` whose backward pass
calls the two gradient handlers.
"""

from __future__ import annotations

import ctypes
import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.hostenv import CPUINFO, cpu_flags

from .native import TARGETS, lib, library_reason, loaded

WINOGRAD_CHANNELS = 16  # the native Winograd kernels take channel counts in multiples of this
# conv impl "winograd_native" runs F(6x6, 3x3): 64 multiplications per 36 outputs against F(4x4)'s 36 per
# 16, at about 1e-5 relative fp32 error (F(4x4) about 5e-6, F(2x2) 1e-7). Measured on a 2-core Zen 5 EPYC
# (family 26 model 2), B = 32 at the paper window, 64 -> 64 channels: the forward 0.87x and the kernel
# gradient 0.90x the time of F(4x4); the w = 2 training step 0.96x (docs/models.md). F(4x4) was 1.6x
# faster than F(2x2) (a 2-core Zen 3 EPYC).
NATIVE_TILE = 6
NATIVE_TILES = (2, 4, 6)
# The native Winograd output tile m, read when a conv is traced (the tile is part of the compiled call):
# 2, 4 or 6; unset, NATIVE_TILE. A value outside NATIVE_TILES fails the trace with a ValueError naming it.
WINOGRAD_TILE_ENV = "SONNET_JAX_WINOGRAD_TILE"


def native_tile() -> int:
    """The output tile of a native Winograd conv traced now (WINOGRAD_TILE_ENV, else NATIVE_TILE)."""
    v = os.environ.get(WINOGRAD_TILE_ENV, "").strip()
    if not v:
        return NATIVE_TILE
    if v not in tuple(str(t) for t in NATIVE_TILES):
        raise ValueError(f"{WINOGRAD_TILE_ENV} must be one of {', '.join(map(str, NATIVE_TILES))}; got {v!r}")
    return int(v)


# The backward pass of a native Winograd conv, read when it is traced: "1" (default) one call computes the input
# and the kernel gradient in one sweep over the tile blocks (dL/dy read from memory once; docs/models.md gives the
# measured step time); "0" two calls, one per gradient (the same values, bit for bit).
WINOGRAD_FUSED_BWD_ENV = "SONNET_JAX_WINOGRAD_FUSED_BWD"


def winograd_fused_bwd() -> bool:
    """Whether a native Winograd conv traced now runs its backward pass as one call (WINOGRAD_FUSED_BWD_ENV)."""
    v = os.environ.get(WINOGRAD_FUSED_BWD_ENV, "1").strip()
    if v not in ("0", "1"):
        raise ValueError(f"{WINOGRAD_FUSED_BWD_ENV} must be 0 or 1; got {v!r}")
    return v == "1"


def native_bf16(cpuinfo: str = CPUINFO) -> tuple[bool, str]:
    """Whether this CPU computes bfloat16 natively (AMX-BF16 or AVX512-BF16), and the evidence.
    oneDNN runs bf16 convolutions on other CPUs too, emulated and several times slower than fp32."""
    flags = cpu_flags(cpuinfo)
    if flags is None:
        return False, f"CPU flags unreadable ({cpuinfo})"
    have = sorted(flags & {"amx_bf16", "avx512_bf16"})
    if have:
        return True, "CPU flags " + ", ".join(have)
    return False, "the CPU has neither amx_bf16 nor avx512_bf16 (bf16 would be emulated: slower than fp32)"


WGRAD_ENV = "SONNET_JAX_ONEDNN_WGRAD"
DGRAD_ENV = "SONNET_JAX_ONEDNN_DGRAD"
GEMM_MODES = ("auto", "gemm", "conv")


def _gemm_modes() -> tuple[str, str]:
    """SONNET_JAX_ONEDNN_WGRAD and SONNET_JAX_ONEDNN_DGRAD as set now; ValueError naming a bad one."""
    modes = []
    for env in (WGRAD_ENV, DGRAD_ENV):
        mode = os.environ.get(env, "auto")
        if mode not in GEMM_MODES:
            raise ValueError(f"{env}={mode!r}: choose one of {list(GEMM_MODES)}")
        modes.append(mode)
    return modes[0], modes[1]


def _gemm_plan(op: int, hw, cin, cout, kernel, stride, pads, batch) -> tuple[bool, str]:
    _gemm_modes()
    lb = lib()
    buf = ctypes.create_string_buffer(256)
    i64 = ctypes.c_int64
    (pt, pb), (pl, pr) = pads
    dims = (batch, hw[0], hw[1], cin, cout, kernel[0], kernel[1], stride[0], stride[1], pt, pl, pb, pr)
    r = lb.sonnet_onednn_gemm_plan(ctypes.c_int(op), *(i64(int(v)) for v in dims), buf, ctypes.c_int(len(buf)))
    if r < 0:
        what = ("backward-data", "backward-weights")[op - 1]
        raise RuntimeError(f"oneDNN refused a {what} convolution of {dims}")
    return bool(r), buf.value.decode()


def wgrad_plan(
    hw, cin: int, cout: int, kernel=(3, 3), pads=((1, 1), (1, 1)), batch: int = 8, stride=(1, 1)
) -> tuple[bool, str]:
    """How the kernel gradient of a (batch, *hw, cin) x (*kernel, cin, cout) conv with ``stride`` and
    ``pads`` ((top, bottom), (left, right)) runs on this machine now: (True when by GEMMs, oneDNN's
    backward-weights convolution implementation here, e.g. "jit:avx2" or "brgconv_bwd_w:avx512_core")."""
    return _gemm_plan(2, hw, cin, cout, kernel, stride, pads, batch)


def dgrad_plan(
    hw, cin: int, cout: int, kernel=(3, 3), pads=((0, 0), (0, 0)), batch: int = 8, stride=(2, 2)
) -> tuple[bool, str]:
    """How the input gradient of a (batch, *hw, cin) x (*kernel, cin, cout) conv with ``stride`` and
    ``pads`` runs on this machine now: (True when by GEMMs, oneDNN's backward-data convolution
    implementation here, e.g. "jit:avx512_core")."""
    return _gemm_plan(1, hw, cin, cout, kernel, stride, pads, batch)


# The native strided kernels (_strided.h: 3x3, stride 2, VALID, fp32, channels in multiples of 16; the SoNNET's
# conv_ar / conv_cr) in place of oneDNN's convolution, per pass, read at each call by the handlers: "auto" (default:
# the forward and the kernel gradient on CPUs with AVX-512F, where they measured faster than oneDNN's; the input
# gradient stays oneDNN's) | "1" (all three passes, AVX2 + FMA CPUs too) | "0" (never). A backward pass whose
# DGRAD_ENV / WGRAD_ENV is gemm or conv runs as that says.
NATIVE_STRIDED_ENV = "SONNET_JAX_NATIVE_STRIDED"
NATIVE_STRIDED_MODES = ("auto", "1", "0")
STRIDED_PASSES = ("fwd", "bwd_data", "bwd_weights")


def _native_strided_mode() -> str:
    mode = os.environ.get(NATIVE_STRIDED_ENV, "auto") or "auto"
    if mode not in NATIVE_STRIDED_MODES:
        raise ValueError(f"{NATIVE_STRIDED_ENV}={mode!r}: choose one of {list(NATIVE_STRIDED_MODES)}")
    return mode


def strided_plan(
    pass_: str, hw, cin: int, cout: int, kernel=(3, 3), pads=((0, 0), (0, 0)), batch: int = 8, stride=(2, 2)
) -> str | None:
    """Which native strided kernels (``"avx512"`` / ``"avx2"``) run pass ``pass_`` (one of
    :data:`STRIDED_PASSES`) of a (batch, *hw, cin) x (*kernel, cin, cout) conv with ``stride`` and ``pads`` on
    this machine with the switches as set now; None where oneDNN's convolution (or the GEMMs) do."""
    if pass_ not in STRIDED_PASSES:
        raise ValueError(f"pass {pass_!r}: choose one of {list(STRIDED_PASSES)}")
    _native_strided_mode()
    (pt, pb), (pl, pr) = pads
    dims = (batch, hw[0], hw[1], cin, cout, kernel[0], kernel[1], stride[0], stride[1], pt, pl, pb, pr)
    r = lib().sonnet_strided_plan(ctypes.c_int(STRIDED_PASSES.index(pass_)), *(ctypes.c_int64(int(v)) for v in dims))
    return {512: "avx512", 256: "avx2"}.get(r)


def strided_calls(isa: str | None = None) -> dict:
    """Passes (one per vmapped group) the native strided kernels have run in this process, per pass: those of
    ``isa`` ("avx512" / "avx2"), else of both."""
    isas = (isa,) if isa else ("avx2", "avx512")
    return {
        p: sum(int(lib().sonnet_strided_calls(i, int(s == "avx512"))) for s in isas)
        for i, p in enumerate(STRIDED_PASSES)
    }


def wgrad_gemm_calls() -> int:
    """Kernel gradients (one per vmapped group) the GEMM path has computed in this process."""
    return int(lib().sonnet_onednn_wgrad_gemm_calls())


def dgrad_gemm_calls() -> int:
    """Input gradients (one per vmapped group) the GEMM path has computed in this process."""
    return int(lib().sonnet_onednn_dgrad_gemm_calls())


def fma_peak(seconds: float = 0.5) -> dict:
    """This CPU's fp32 FMA peak, measured: {"gflops", "isa" ("avx512" / "avx2"), "threads"}.

    Every OpenMP thread (as many as the convolutions use) runs independent chains of vector FMAs
    for about ``seconds``, with the widest vector ISA the CPU reports (AVX-512F, else AVX2 + FMA),
    so the figure includes the clock the CPU holds under that load. The ceiling of any direct
    convolution: "effective GFLOP/s" above it needs fewer multiplications. RuntimeError on a CPU
    with neither ISA (nothing is emulated)."""
    lb = lib(onednn=False)
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    isa, threads = ctypes.c_int(0), ctypes.c_int(0)
    g = lb.sonnet_fma_peak_gflops(ctypes.c_double(seconds), ctypes.byref(isa), ctypes.byref(threads))
    if isa.value == 0:
        raise RuntimeError("this CPU reports neither AVX-512F nor AVX2 + FMA: no FMA peak measured")
    return {"gflops": float(g), "isa": {512: "avx512", 256: "avx2"}[isa.value], "threads": int(threads.value)}


def _call(which, out_shape, a, b, geom):
    """One FFI call; ``geom`` = (stride, pad_lo, pad_hi, dilation, bf16, tile): tile 0 for oneDNN's
    direct convolution, else the output tile m of the native Winograd F(m x m, 3 x 3)."""
    target = TARGETS[("wino_" if geom[-1] else "") + which]
    return jax.ffi.ffi_call(target, jax.ShapeDtypeStruct(out_shape, jnp.float32), vmap_method="broadcast_all")(
        a, b, **_attrs(geom)
    )


def _attrs(geom) -> dict:
    """The FFI attributes of ``geom``: the conv geometry, and the Winograd tile or oneDNN's bf16 flag."""
    stride, pad_lo, pad_hi, dilation, bf16, tile = geom
    return {
        "stride": np.asarray(stride, np.int64),
        "pad_lo": np.asarray(pad_lo, np.int64),
        "pad_hi": np.asarray(pad_hi, np.int64),
        "dilation": np.asarray(dilation, np.int64),
        **({"tile": np.int64(tile)} if tile else {"bf16": np.int64(bf16)}),
    }


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x, k, geom, out_hw):
    return _call("fwd", x.shape[:-3] + out_hw + k.shape[-1:], x, k, geom)


def _conv_fwd(x, k, geom, out_hw):
    return _conv(x, k, geom, out_hw), (x, k)


def _conv_bwd(geom, out_hw, res, g):
    return conv_grads(*res, g, geom)


def conv_grads(x, k, g, geom, x2=None, xb=None):
    """(dL/dx, dL/dk) of the conv of ``x`` and ``k`` with geometry ``geom`` (:func:`winograd_geom`, or
    oneDNN's) from ``g`` = dL/dy: its custom VJP's backward pass. ``x2`` (and ``xb``, one channel; a native
    Winograd conv only): the conv's input is x + x2 (or (xb + x) + x2, as :func:`winograd_fwd_stats`) and dL/dx
    the gradient of that sum, one call reading the addends where the fused backward is on
    (:func:`winograd_fused_bwd`), else the two calls on the sum."""
    _gemm_modes()  # a mistyped SONNET_JAX_ONEDNN_WGRAD / _DGRAD fails here, not silently in C++
    _native_strided_mode()
    if geom[-1] and winograd_fused_bwd():
        return _fused_bwd(x, k, g, geom, x2, xb)
    if x2 is not None:
        x = (x if xb is None else xb + x) + x2
    return _call("bwd_data", x.shape, g, k, geom), _call("bwd_weights", k.shape, x, g, geom)


def _addends(x2, xb):
    """The FFI operands and attribute of a Winograd conv's input given as addends (``_winograd_ffi.cc``,
    addends_refusal): (x2, xb, count), an unused one as a one-element placeholder."""
    none = jnp.zeros((1,), jnp.float32)
    if xb is not None and x2 is None:
        raise ValueError("a broadcast addend comes with a second full one: (xb + x) + x2")
    count = 1 if x2 is None else 2 if xb is None else 3
    return (none if x2 is None else x2), (none if xb is None else xb), np.int64(count)


def _fused_bwd(x, k, g, geom, x2=None, xb=None):
    """(dL/dx, dL/dk) of a native Winograd conv in one FFI call (``_winograd_ffi.cc``, WinoBwdImpl); with ``x2``
    (and ``xb``) the conv's input is x + x2 (or (xb + x) + x2, as :func:`winograd_fwd_stats`) and dL/dx the
    gradient of that sum."""
    out = (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct(k.shape, jnp.float32))
    x2, xb, count = _addends(x2, xb)
    return jax.ffi.ffi_call(TARGETS["wino_bwd"], out, vmap_method="broadcast_all")(
        x, x2, xb, k, g, **_attrs(geom), addends=count
    )


def channel_sum(g):
    """``g`` (..., C) summed over its channels, (..., 1): the gradient of a 1-channel input broadcast over C, as
    a matrix-vector product with ones (faster than XLA CPU's reduction over the minor axis)."""
    c = g.shape[-1]
    return jnp.dot(g.reshape(-1, c), jnp.ones((c,), g.dtype)).reshape(g.shape[:-1] + (1,))


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv(x, kernel, stride, pads, dilation, out_hw, bf16=False):
    """NHWC x HWIO -> NHWC convolution through oneDNN. ``pads`` ((top, bottom), (left, right)) and
    the output size ``out_hw`` come from the caller's padding rules (``conv.py``: Keras "same" /
    "valid"). fp32 arrays; ``bf16``: round x, the kernel and (backward) the incoming gradient to
    bfloat16 inside oneDNN, accumulate in fp32 (mixed precision: ``conv_precision="bfloat16"``)."""
    lib()
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32:
        raise TypeError(f"conv impl 'onednn' is fp32 only; got {x.dtype} x {kernel.dtype}")
    _native_strided_mode()  # a mistyped SONNET_JAX_NATIVE_STRIDED fails here, not in C++
    (plh, phh), (plw, phw) = pads
    geom = (
        (int(stride[0]), int(stride[1])),
        (int(plh), int(plw)),
        (int(phh), int(phw)),
        (int(dilation[0]), int(dilation[1])),
        int(bool(bf16)),
        0,
    )
    return _conv(x, kernel, geom, tuple(int(v) for v in out_hw))


# Set to anything but "" or "0", this tells the native library (and this module) that the CPU lacks
# AVX2 + FMA: the Winograd handlers then refuse every call, as they do on such a CPU (read at each call).
NO_AVX2_ENV = "SONNET_JAX_CPU_NO_AVX2"


def no_avx2_said() -> bool:
    return os.environ.get(NO_AVX2_ENV, "") not in ("", "0")


WINOGRAD_ISA_ENV = "SONNET_JAX_WINOGRAD_ISA"
WINOGRAD_ISAS = ("auto", "avx512", "avx2")


def winograd_native_isa(cpuinfo: str = CPUINFO) -> tuple[str | None, str]:
    """Which kernels the native Winograd convolution runs on this CPU: ("avx512" (AVX-512F, 16 lanes),
    "avx2" (AVX2 + FMA, 8 lanes) or None, and the evidence), from the CPU's flags and
    ``SONNET_JAX_WINOGRAD_ISA`` = auto (default: AVX-512F where the CPU has it) | avx512 | avx2, which
    the library also reads at each call. ValueError on another value."""
    mode = os.environ.get(WINOGRAD_ISA_ENV, "auto") or "auto"
    if mode not in WINOGRAD_ISAS:
        raise ValueError(f"{WINOGRAD_ISA_ENV}={mode!r}: choose one of {list(WINOGRAD_ISAS)}")
    if no_avx2_said():
        return None, f"the CPU lacks AVX2 + FMA, which the native Winograd kernels use ({NO_AVX2_ENV} says so)"
    flags = cpu_flags(cpuinfo)
    if flags is None:
        return None, f"CPU flags unreadable ({cpuinfo})"
    has512, has2 = "avx512f" in flags, {"avx2", "fma"} <= flags
    how = f"{WINOGRAD_ISA_ENV}={mode}" if mode != "auto" else "the widest the CPU reports"
    if mode in ("auto", "avx512") and has512:
        return "avx512", f"AVX-512F kernels: {how}"
    if mode == "avx512":
        return None, f"{WINOGRAD_ISA_ENV}=avx512 but the CPU lacks AVX-512F"
    if has2:
        return "avx2", f"AVX2 + FMA kernels: {how}{'' if has512 or mode != 'auto' else ' (no avx512f)'}"
    return None, "the CPU lacks AVX2 + FMA, which the native Winograd kernels use"


def winograd_isa_calls() -> dict:
    """Native Winograd calls (forward, input gradient, kernel gradient or both gradients in one, per vmapped
    group) run in this process, per kernel ISA: {"avx512": n, "avx2": n}."""
    lb = lib(onednn=False)
    return {"avx512": int(lb.sonnet_winograd_isa_calls(1)), "avx2": int(lb.sonnet_winograd_isa_calls(0))}


# The native Winograd kernels' tiles per block, read by the library at each call: a positive multiple of the
# GEMM register block (12 rows on the AVX-512 kernels, 6 on the AVX2 ones), at most 240; unset, the measured
# default (36 for F(6x6) and F(2x2); for F(4x4) 36 on the AVX-512 kernels' 64 -> 64 and 32 -> 32 channel
# convs, 24 for the others).
# A value the library refuses fails the call with an error that names it.
WINOGRAD_TB_ENV = "SONNET_JAX_WINOGRAD_TB"


def winograd_last_tile_block() -> int:
    """The tiles per block the last native Winograd pass in this process ran with (0: none ran yet)."""
    return int(lib(onednn=False).sonnet_winograd_last_tile_block())


# Whether the native Winograd transforms prefetch the next tile's input into L1, read by the library at each
# call: "1" (or unset) on, "0" off (the same results; only the timing differs). Another value fails the call
# with an error that names it.
WINOGRAD_PREFETCH_ENV = "SONNET_JAX_WINOGRAD_PREFETCH"


def winograd_last_prefetch() -> bool | None:
    """Whether the last native Winograd pass in this process prefetched its tiles' input (None: none ran yet)."""
    v = int(lib(onednn=False).sonnet_winograd_last_prefetch())
    return None if v < 0 else bool(v)


def winograd_native_support(cpuinfo: str = CPUINFO) -> tuple[bool, str]:
    """Whether the native Winograd convolution (conv impl "winograd_native") runs here, and why (not):
    it needs the built library and a CPU reporting AVX-512F or AVX2 + FMA (:func:`winograd_native_isa`:
    its kernels use them; nothing is emulated)."""
    isa, why = winograd_native_isa(cpuinfo)
    if isa is None:
        return False, why
    if not loaded():
        return False, f"the native convolution library is not loaded: {library_reason()}"
    return True, why


def winograd_native_fits(kernel_shape, stride, dilation) -> bool:
    """Whether a conv has the shape the native Winograd kernels take: 3x3, stride 1, no
    dilation, input and output channels in multiples of WINOGRAD_CHANNELS."""
    kh, kw, cin, cout = kernel_shape
    return (
        (kh, kw) == (3, 3)
        and tuple(stride) == (1, 1)
        and tuple(dilation) == (1, 1)
        and cin % WINOGRAD_CHANNELS == 0
        and cout % WINOGRAD_CHANNELS == 0
    )


def winograd_geom(x, kernel, pads, tile: int | None = None) -> tuple:
    """The geometry (``geom``) of the native Winograd conv of ``x`` and ``kernel`` with ``pads``, checked: see
    :func:`winograd_conv`."""
    tile = native_tile() if tile is None else tile
    if tile not in NATIVE_TILES:
        raise ValueError(f"native Winograd tile must be 2, 4 or 6, got {tile!r}")
    ok, why = winograd_native_support()
    if not ok:
        raise ValueError(f"conv impl 'winograd_native' cannot run here: {why}")
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32:
        raise TypeError(f"conv impl 'winograd_native' is fp32 only; got {x.dtype} x {kernel.dtype}")
    if not winograd_native_fits(kernel.shape, (1, 1), (1, 1)):
        raise ValueError(
            f"conv impl 'winograd_native' takes 3x3 kernels with channels in multiples of {WINOGRAD_CHANNELS}; "
            f"got {kernel.shape}"
        )
    (plh, phh), (plw, phw) = pads
    if not all(0 <= int(p) <= 2 for p in (plh, phh, plw, phw)):
        raise ValueError(f"conv impl 'winograd_native' takes pads 0..2; got {pads}")
    return ((1, 1), (int(plh), int(plw)), (int(phh), int(phw)), (1, 1), 0, int(tile))


def winograd_conv(x, kernel, pads, out_hw, tile: int | None = None):
    """NHWC x HWIO (3x3, stride 1) -> NHWC convolution by native Winograd F(m x m, 3 x 3), m = ``tile``
    (``_winograd.h``): 5.06x (m = 6), 4x (m = 4) or 2.25x (m = 2) fewer multiplications than direct convolution
    in the forward, the input gradient and the kernel gradient. ``pads`` ((top, bottom), (left,
    right)) each 0..2, e.g. Keras "same" (1, 1) and "valid" (0, 0). ValueError where the CPU or the
    shape does not fit (:func:`winograd_native_support`, :func:`winograd_native_fits`). ``tile`` None:
    :func:`native_tile`."""
    return _conv(x, kernel, winograd_geom(x, kernel, pads, tile), tuple(int(v) for v in out_hw))


def winograd_fwd_stats(x, kernel, h, geom, out_hw, x2=None, xb=None):
    """``(y, mean, var)``: the native Winograd conv ``y`` (without a bias) of ``x`` and ``kernel`` (``geom``:
    :func:`winograd_geom`), and the batch norm's biased batch statistics of ``max(y + h, 0)`` per channel (``h``:
    the conv's bias, (Cout,)), summed where the kernel writes ``y`` (``_winograd_ffi.cc``, WinoFwdStatsImpl). With
    ``x2`` (x's shape) the input is x + x2, with ``xb`` too (x's shape with one channel) (xb + x) + x2: summed where
    the kernel reads its input, in that order, as XLA sums them. Not differentiable by itself:
    sonnet_jax/ops/bnrelu.py :func:`~sonnet_jax.ops.bnrelu.conv_bn_relu` is."""
    y = jax.ShapeDtypeStruct(x.shape[:-3] + tuple(out_hw) + kernel.shape[-1:], jnp.float32)
    p = jax.ShapeDtypeStruct(h.shape, jnp.float32)
    x2, xb, count = _addends(x2, xb)
    return jax.ffi.ffi_call(TARGETS["wino_fwd_stats"], (y, p, p), vmap_method="broadcast_all")(
        x, x2, xb, kernel, h, **_attrs(geom), addends=count
    )
