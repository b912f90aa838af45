"""oneDNN convolutions for XLA CPU, as FFI custom calls (``exec.conv_impl="onednn"``).

XLA CPU hands convolutions to YNNPACK, which runs the SoNNET's wide 3x3 convs well below the
matmul roofline inside a training step and differentiates them through a much slower kernel
gradient. oneDNN's brgemm convolutions (what TensorFlow and so the Keras reference use) are faster
at both (the CI benchmark report compares them; ``git log -- docs/history.md`` has the measurements that chose
them). This module compiles ``_onednn_conv.cc`` (three XLA FFI handlers: forward, input
gradient, kernel gradient) against jaxlib's FFI headers and the oneDNN wheel
(``pip install 'sonnet-jax[onednn]'``: ``onednn-cpu-gomp`` + ``onednn-devel-cpu-gomp``) when
asked (:func:`ensure_built`: a training command does it on first use, ``sonnet-jax env --build``
explicitly; never at import, trace or test collection), caches the shared library by a hash of its
inputs, and registers the targets when a cached library exists.

The kernel gradient of a stride-1 fp32 conv runs as kh x kw GEMMs over bands of output rows
(oneDNN's sgemm, one band per OpenMP thread at a time) where oneDNN has no brgemm
backward-weights convolution, i.e. on AVX2-only CPUs with oneDNN 3.2, whose older direct kernel
takes about 3x the forward's time there (docs/benchmarks.md). ``SONNET_JAX_ONEDNN_WGRAD`` =
``auto`` (default) | ``gemm`` (wherever the GEMMs fit) | ``conv`` (oneDNN's convolution always),
read at each call; :func:`wgrad_plan` says what a shape gets here.

Under ``jax.vmap`` (the trainer's fold axis) the custom calls get the fold axis as a leading
dimension (``vmap_method="broadcast_all"``) and run one dense oneDNN convolution per fold, so
per-fold weights never become a grouped convolution. The VJP is a ``jax.custom_vjp`` whose
backward pass calls the two gradient handlers.

``available()`` says whether the built library is loaded here (and why not);
``SONNET_JAX_ONEDNN=0`` turns it off, which makes ``conv_impl="auto"`` fall back to the pure-XLA
formulations. Nothing else in the project needs it: without a compiler or the wheel every model
runs as before.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.hostenv import CPUINFO, cpu_flags

SOURCE = Path(__file__).with_name("_onednn_conv.cc")
SOURCES = (SOURCE, Path(__file__).with_name("_winograd.h"), Path(__file__).with_name("_winograd_simd.h"))  # built from
SOURCES += (Path(__file__).with_name("_bn_relu.cc"), Path(__file__).with_name("_bn_relu_simd.h"))  # ops/bnrelu.py
TARGETS = {
    "fwd": "sonnet_onednn_conv_fwd",
    "bwd_data": "sonnet_onednn_conv_bwd_data",
    "bwd_weights": "sonnet_onednn_conv_bwd_weights",
    "wino_fwd": "sonnet_winograd_fwd",
    "wino_bwd_data": "sonnet_winograd_bwd_data",
    "wino_bwd_weights": "sonnet_winograd_bwd_weights",
    "bnrelu_fwd": "sonnet_bnrelu_fwd",
    "bnrelu_bwd": "sonnet_bnrelu_bwd",
}
_SYMBOLS = {
    "fwd": "SonnetConvFwd",
    "bwd_data": "SonnetConvBwdData",
    "bwd_weights": "SonnetConvBwdWeights",
    "wino_fwd": "SonnetWinoFwd",
    "wino_bwd_data": "SonnetWinoBwdData",
    "wino_bwd_weights": "SonnetWinoBwdWeights",
    "bnrelu_fwd": "SonnetBnReluFwd",
    "bnrelu_bwd": "SonnetBnReluBwd",
}
WINOGRAD_CHANNELS = 16  # the native Winograd kernels take channel counts in multiples of this
# conv impl "winograd_native" runs F(4x4, 3x3): measured 1.6x faster than F(2x2, 3x3) per conv at the
# paper window (2-core Zen 3 EPYC), at about 1e-5 relative fp32 error instead of 1e-6
NATIVE_TILE = 4
INSTALL_HINT = (
    "pip install 'sonnet-jax[onednn]' (the onednn-cpu-gomp and onednn-devel-cpu-gomp wheels) and a C++ compiler (g++)"
)

_lock = threading.Lock()
_state: dict = {}


def _dnnl_root() -> Path | None:
    """Where the oneDNN wheel put ``include/dnnl.hpp`` and ``lib/libdnnl.so``: $SONNET_JAX_DNNL_ROOT or sys.prefix."""
    for root in (os.environ.get("SONNET_JAX_DNNL_ROOT"), sys.prefix, sys.base_prefix, "/usr"):
        if root and (Path(root) / "include" / "dnnl.hpp").is_file() and _dnnl_lib(Path(root)) is not None:
            return Path(root)
    return None


def _dnnl_lib(root: Path) -> Path | None:
    for sub in ("lib", "lib64", "lib/x86_64-linux-gnu"):
        if (root / sub / "libdnnl.so").exists():
            return root / sub
    return None


def cache_dir() -> Path:
    base = os.environ.get("SONNET_JAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "sonnet_jax"
    )
    return Path(base) / "ext"


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


# The compiler flags of the build (beside the include and library paths): part of the cache key.
CXXFLAGS = (
    "-O3",  # the Winograd transforms: measured about 1.35x faster than at -O2
    "-std=c++17",
    "-fopenmp",
    "-shared",
    "-fPIC",
    "-w",
)


@lru_cache(maxsize=8)
def _compiler_identity(cxx: str | None) -> str:
    """What ``cxx --version`` says (its first line), or why it cannot be run: part of the cache key, so
    that another compiler or another version of it builds its own library."""
    if cxx is None:
        return "no compiler"
    try:
        proc = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as e:
        return f"{cxx}: {e}"
    said = (proc.stdout or proc.stderr).strip()
    return said.splitlines()[0] if said else f"{cxx}: exit {proc.returncode}"


def _dnnl_version(root: Path | None) -> bytes:
    """oneDNN's version header (``oneapi/dnnl/dnnl_version.h``) under ``root``: part of the cache key."""
    if root is None:
        return b"no oneDNN"
    for rel in ("include/oneapi/dnnl/dnnl_version.h", "include/dnnl_version.h"):
        f = root / rel
        if f.is_file():
            return f.read_bytes()
    return b"no version header"


def library_path() -> Path:
    """The cached shared library for these sources, jaxlib, oneDNN (its location and version), the
    compiler (its ``--version``) and its flags (it may not exist yet)."""
    root = _dnnl_root()
    h = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES))
    h.update(f"{jax.__version__}|{root}|{sys.platform}|{' '.join(CXXFLAGS)}".encode())
    h.update(_compiler_identity(_compiler()).encode())
    h.update(_dnnl_version(root))
    return cache_dir() / f"libsonnet_onednn-{h.hexdigest()[:16]}.so"


def build_record_path(lib: Path) -> Path:
    """The record written next to a built library: its size and sha256 (checked before every load)."""
    return lib.with_suffix(".sha256")


def build_error_path(lib: Path) -> Path:
    """The record of the last failed build of ``lib`` (why it failed, for ``sonnet-jax env``)."""
    return lib.with_suffix(".build-error")


def _digest(path: Path) -> dict:
    with open(path, "rb") as f:
        return {"bytes": os.fstat(f.fileno()).st_size, "sha256": hashlib.sha256(f.read()).hexdigest()}


def library_problem(path: Path) -> str | None:
    """Why the cached library ``path`` must not be loaded, or None: it must be a regular file of the
    size and sha256 recorded when it was built (a truncated or damaged shared library kills the
    process that maps it with SIGBUS, before any Python error could say so)."""
    import json

    if not path.is_file():
        return "not a regular file" if path.exists() else "missing"
    rec = build_record_path(path)
    try:
        want = json.loads(rec.read_text())
        want = {"bytes": int(want["bytes"]), "sha256": str(want["sha256"])}
    except FileNotFoundError:
        return f"no build record ({rec.name}: its size and sha256 when it was built)"
    except (OSError, ValueError, TypeError, KeyError) as e:
        return f"its build record {rec.name} is unreadable ({type(e).__name__})"
    try:
        got = _digest(path)
    except OSError as e:
        return f"unreadable ({e.strerror or e})"
    if got["bytes"] != want["bytes"]:
        return f"{got['bytes']} bytes, {want['bytes']} when it was built (truncated or damaged)"
    if got["sha256"] != want["sha256"]:
        return "its sha256 differs from the one recorded when it was built (damaged)"
    return None


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o644)  # readable by whoever may load the library
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


class _BuildLock:
    """An exclusive lock (flock) on ``LIB.lock`` around a build: concurrent builders build once."""

    def __init__(self, lib: Path):
        self.path = lib.with_suffix(".lock")

    def __enter__(self):
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            import fcntl

            fcntl.flock(self.fd, fcntl.LOCK_EX)
        except ImportError:  # not POSIX: no lock (the atomic renames still keep every file whole)
            pass
        return self

    def __exit__(self, *exc):
        os.close(self.fd)  # releases the lock


def build(force: bool = False, verbose: bool = False) -> Path:
    """Compile the FFI library (a few seconds) unless a verified cached one exists (:func:`library_problem`);
    return its path. The library's size and sha256 go into a record next to it.

    Raises RuntimeError saying what is missing (compiler, oneDNN headers or library) or why the
    compiler failed (also recorded next to the library, for ``sonnet-jax env``); OSError where the
    cache directory cannot be written."""
    import json

    root = _dnnl_root()
    if root is None:
        raise RuntimeError(
            f"oneDNN headers/library not found under $SONNET_JAX_DNNL_ROOT, {sys.prefix} or /usr: {INSTALL_HINT}"
        )
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError(f"no C++ compiler (g++/c++ or $CXX) to build the oneDNN convolution: {INSTALL_HINT}")
    out = library_path()
    if not force and library_problem(out) is None:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with _BuildLock(out):
        if not force and library_problem(out) is None:  # built by another process while this one waited
            return out
        lib = _dnnl_lib(root)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)  # atomic: concurrent loaders never see half a file
        os.close(fd)
        cmd = [
            cxx,
            *CXXFLAGS,
            *(str(p) for p in SOURCES if p.suffix == ".cc"),
            "-o",
            tmp,
            f"-I{jax.ffi.include_dir()}",
            f"-I{root / 'include'}",
            f"-L{lib}",
            "-ldnnl",
            f"-Wl,-rpath,{lib}",
        ]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:  # $CXX is not an executable
            proc = subprocess.CompletedProcess(cmd, 127, "", f"cannot run {cxx}: {e.strerror or e}")
        if proc.returncode != 0:
            os.unlink(tmp)
            said = proc.stderr.strip()[-4000:] or proc.stdout.strip()[-4000:] or "no output"
            msg = (
                f"building the oneDNN convolution failed: {cxx} exited with status {proc.returncode}: {said}\n"
                f"(the command: {' '.join(cmd)})"
            )
            when = time.strftime("%Y-%m-%d %H:%M:%S")
            _write_atomic(build_error_path(out), json.dumps({"when": when, "error": msg}))
            raise RuntimeError(msg)
        _write_atomic(build_record_path(out), json.dumps(_digest(Path(tmp))))
        os.replace(tmp, out)
        build_error_path(out).unlink(missing_ok=True)
    if verbose:
        print(f"built {out}", file=sys.stderr)
    return out


def last_build_error(lib: Path | None = None) -> str | None:
    """Why the last build of this library failed (recorded by :func:`build`), or None."""
    import json

    try:
        rec = json.loads(build_error_path(lib or library_path()).read_text())
        return f"the last build, at {rec['when']}, failed: {rec['error']}"
    except (OSError, ValueError, TypeError, KeyError):
        return None


def _load():
    """Load and register the cached library if it exists and is intact (never builds it)."""
    with _lock:
        if "lib" in _state or "error" in _state:
            return _state
        if os.environ.get("SONNET_JAX_ONEDNN", "1").lower() in ("0", "false", "no", "off"):
            _state["error"] = "turned off by SONNET_JAX_ONEDNN=0"
            return _state
        try:
            path = library_path()
            if not path.exists():
                why = last_build_error(path) or _build_problem() or "run `sonnet-jax env --build`"
                raise RuntimeError(f"not built ({why})")
            problem = library_problem(path)
            if problem is not None:
                failed = last_build_error(path)
                raise RuntimeError(
                    f"{path} is not loaded: {problem}"
                    + (f"; {failed}" if failed else " (`sonnet-jax env --build` rebuilds it)")
                )
            lib = ctypes.CDLL(str(path))
            for key, sym in _SYMBOLS.items():
                jax.ffi.register_ffi_target(TARGETS[key], jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu")
            lib.sonnet_onednn_wgrad_gemm_calls.restype = ctypes.c_long
            lib.sonnet_winograd_isa_calls.restype = ctypes.c_long
            lib.sonnet_fma_peak_gflops.restype = ctypes.c_double
            v = lib.sonnet_onednn_version()
            _state["lib"], _state["version"] = lib, f"{v // 10000}.{v // 100 % 100}.{v % 100}"
        except (RuntimeError, OSError, AttributeError) as e:
            _state["error"] = str(e)
        return _state


def _build_problem() -> str | None:
    if _dnnl_root() is None:
        return f"oneDNN headers/library not found: {INSTALL_HINT}"
    if _compiler() is None:
        return f"no C++ compiler (g++/c++ or $CXX): {INSTALL_HINT}"
    return None


def ensure_built(verbose: bool = False) -> bool:
    """Build the library when it can be built and no intact one is cached (a damaged one is rebuilt),
    then load it. Returns whether oneDNN convolutions are available. Called by the CLI on first use;
    quiet when there is nothing to build with (``sonnet-jax env`` says why); one line on stderr when
    the cache directory cannot be written (the pure-XLA convolutions are used)."""
    if os.environ.get("SONNET_JAX_ONEDNN", "1").lower() in ("0", "false", "no", "off"):
        return False
    with _lock:
        if "lib" in _state:
            return True
    if library_problem(library_path()) is not None and _build_problem() is None:
        try:
            build(verbose=verbose)
        except RuntimeError as e:
            with _lock:
                _state["error"] = str(e)
            return False
        except OSError as e:  # a read-only or full cache directory
            msg = (
                f"the oneDNN extension cache {cache_dir()} cannot be written ({e.strerror or e}): set "
                "SONNET_JAX_CACHE to a writable directory; the pure-XLA convolutions are used"
            )
            with _lock:
                _state["error"] = msg
            print(f"sonnet-jax: {msg}", file=sys.stderr, flush=True)
            return False
        with _lock:
            _state.pop("error", None)
    return available()


def available() -> bool:
    """True when the built oneDNN convolution is loaded and registered (does not build it)."""
    return "lib" in _load()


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


def unavailable_reason() -> str | None:
    return _load().get("error")


def version() -> str | None:
    return _load().get("version")


class OneDNNUnavailable(ValueError, RuntimeError):
    """conv impl 'onednn' asked for where the library is not loaded (a setting error: ValueError,
    so the CLI reports it in one line; also a RuntimeError, as before)."""


def unavailable_error() -> OneDNNUnavailable:
    return OneDNNUnavailable(
        f"exec.conv_impl=onednn: conv impl 'onednn' is unavailable: {_load().get('error')} "
        "(`sonnet-jax env` says more; exec.conv_impl=auto uses oneDNN only where it is available)"
    )


WGRAD_ENV = "SONNET_JAX_ONEDNN_WGRAD"
WGRAD_MODES = ("auto", "gemm", "conv")


def _wgrad_mode() -> str:
    mode = os.environ.get(WGRAD_ENV, "auto")
    if mode not in WGRAD_MODES:
        raise ValueError(f"{WGRAD_ENV}={mode!r}: choose one of {list(WGRAD_MODES)}")
    return mode


def wgrad_plan(hw, cin: int, cout: int, kernel=(3, 3), pads=((1, 1), (1, 1)), batch: int = 8) -> tuple[bool, str]:
    """How the kernel gradient of a stride-1 (batch, *hw, cin) x (*kernel, cin, cout) conv with
    ``pads`` ((top, bottom), (left, right)) runs on this machine now: (True when by GEMMs, oneDNN's
    backward-weights convolution implementation here, e.g. "jit:avx2" or "brgconv_bwd_w:avx512_core")."""
    _require()
    _wgrad_mode()
    lib = _load()["lib"]
    buf = ctypes.create_string_buffer(256)
    i64 = ctypes.c_int64
    (pt, pb), (pl, pr) = pads
    dims = (batch, hw[0], hw[1], cin, cout, kernel[0], kernel[1], pt, pl, pb, pr)
    r = lib.sonnet_onednn_wgrad_plan(*(i64(int(v)) for v in dims), buf, ctypes.c_int(len(buf)))
    if r < 0:
        raise RuntimeError(f"oneDNN refused a backward-weights convolution of {dims}")
    return bool(r), buf.value.decode()


def wgrad_gemm_calls() -> int:
    """Kernel gradients (one per vmapped group) the GEMM path has computed in this process."""
    _require()
    return int(_load()["lib"].sonnet_onednn_wgrad_gemm_calls())


def fma_peak(seconds: float = 0.5) -> dict:
    """This CPU's fp32 FMA peak, measured: {"gflops", "isa" ("avx512" / "avx2"), "threads"}.

    Every OpenMP thread (as many as the convolutions use) runs independent chains of vector FMAs
    for about ``seconds``, with the widest vector ISA the CPU reports (AVX-512F, else AVX2 + FMA),
    so the figure includes the clock the CPU holds under that load. The ceiling of any direct
    convolution: "effective GFLOP/s" above it needs fewer multiplications. RuntimeError on a CPU
    with neither ISA (nothing is emulated)."""
    _require()
    if not seconds > 0:
        raise ValueError(f"seconds must be > 0, got {seconds!r}")
    isa, threads = ctypes.c_int(0), ctypes.c_int(0)
    g = _load()["lib"].sonnet_fma_peak_gflops(ctypes.c_double(seconds), ctypes.byref(isa), ctypes.byref(threads))
    if isa.value == 0:
        raise RuntimeError("this CPU reports neither AVX-512F nor AVX2 + FMA: no FMA peak measured")
    return {"gflops": float(g), "isa": {512: "avx512", 256: "avx2"}[isa.value], "threads": int(threads.value)}


def _require():
    st = _load()
    if "lib" not in st:
        raise unavailable_error()


def _call(which, out_shape, a, b, geom):
    """One FFI call; ``geom`` = (stride, pad_lo, pad_hi, dilation, bf16, tile): tile 0 for oneDNN's
    direct convolution, else the output tile m of the native Winograd F(m x m, 3 x 3)."""
    stride, pad_lo, pad_hi, dilation, bf16, tile = geom
    extra = {"tile": np.int64(tile)} if tile else {"bf16": np.int64(bf16)}
    target = TARGETS[("wino_" if tile else "") + which]
    return jax.ffi.ffi_call(target, jax.ShapeDtypeStruct(out_shape, jnp.float32), vmap_method="broadcast_all")(
        a,
        b,
        stride=np.asarray(stride, np.int64),
        pad_lo=np.asarray(pad_lo, np.int64),
        pad_hi=np.asarray(pad_hi, np.int64),
        dilation=np.asarray(dilation, np.int64),
        **extra,
    )


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x, k, geom, out_hw):
    return _call("fwd", x.shape[:-3] + out_hw + k.shape[-1:], x, k, geom)


def _conv_fwd(x, k, geom, out_hw):
    return _conv(x, k, geom, out_hw), (x, k)


def _conv_bwd(geom, out_hw, res, g):
    _wgrad_mode()  # a mistyped SONNET_JAX_ONEDNN_WGRAD fails here, not silently in C++
    x, k = res
    return _call("bwd_data", x.shape, g, k, geom), _call("bwd_weights", k.shape, x, g, geom)


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv(x, kernel, stride, pads, dilation, out_hw, bf16=False):
    """NHWC x HWIO -> NHWC convolution through oneDNN. ``pads`` ((top, bottom), (left, right)) and
    the output size ``out_hw`` come from the caller's padding rules (``conv.py``: Keras "same" /
    "valid"). fp32 arrays; ``bf16``: round x, the kernel and (backward) the incoming gradient to
    bfloat16 inside oneDNN, accumulate in fp32 (mixed precision: ``conv_precision="bfloat16"``)."""
    _require()
    if x.dtype != jnp.float32 or kernel.dtype != jnp.float32:
        raise TypeError(f"conv impl 'onednn' is fp32 only; got {x.dtype} x {kernel.dtype}")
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
    """Native Winograd passes (forward, input or kernel gradient, per vmapped group) run in this process,
    per kernel ISA: {"avx512": n, "avx2": n}."""
    _require()
    lib = _load()["lib"]
    return {"avx512": int(lib.sonnet_winograd_isa_calls(1)), "avx2": int(lib.sonnet_winograd_isa_calls(0))}


def winograd_native_support(cpuinfo: str = CPUINFO) -> tuple[bool, str]:
    """Whether the native Winograd convolution (conv impl "winograd_native") runs here, and why (not):
    it needs the built library and a CPU reporting AVX-512F or AVX2 + FMA (:func:`winograd_native_isa`:
    its kernels use them; nothing is emulated)."""
    isa, why = winograd_native_isa(cpuinfo)
    if isa is None:
        return False, why
    if not available():
        return False, f"the oneDNN extension library is not loaded: {unavailable_reason()}"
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


def winograd_conv(x, kernel, pads, out_hw, tile: int = NATIVE_TILE):
    """NHWC x HWIO (3x3, stride 1) -> NHWC convolution by native Winograd F(m x m, 3 x 3), m = ``tile``
    (``_winograd.h``): 4x (m = 4) or 2.25x (m = 2) fewer multiplications than direct convolution
    in the forward, the input gradient and the kernel gradient. ``pads`` ((top, bottom), (left,
    right)) each 0..2, e.g. Keras "same" (1, 1) and "valid" (0, 0). ValueError where the CPU or the
    shape does not fit (:func:`winograd_native_support`, :func:`winograd_native_fits`)."""
    if tile not in (2, 4):
        raise ValueError(f"native Winograd tile must be 2 or 4, got {tile!r}")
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
    geom = ((1, 1), (int(plh), int(plw)), (int(phh), int(phw)), (1, 1), 0, int(tile))
    return _conv(x, kernel, geom, tuple(int(v) for v in out_hw))
