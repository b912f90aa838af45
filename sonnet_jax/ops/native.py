"""The native convolution library: its build, its cache and loading it (``sonnet-jax env --build``).

Translation units of XLA FFI handlers (``UNITS``): ``_onednn_conv.cc`` (oneDNN's convolutions, with the
backward passes as per-tap GEMMs of ``_conv_gemm.h`` where those are faster), ``_winograd_ffi.cc`` (the
native Winograd kernels of ``_winograd.h`` / ``_winograd_simd.h``), ``_bn_relu.cc`` (the fused batch norm,
sonnet_jax/ops/bnrelu.py) and ``_opaque.cc`` (the opaque identity, sonnet_jax/ops/opaque.py), the last three
needing no oneDNN; ``_native_common.h`` holds what they share: the FFI geometry, the exception guard,
the scratch allocation and the OpenMP thread budget. All are compiled into one library against
jaxlib's FFI headers and the oneDNN wheel (``pip install 'sonnet-jax[onednn]'``: ``onednn-cpu-gomp``
+ ``onednn-devel-cpu-gomp``); where oneDNN's headers and library are not found, the library holds
the other units alone (:func:`loaded` without :func:`available`). It is built when asked
(:func:`ensure_built`: a training command does it on first use, ``sonnet-jax env --build``
explicitly; never at import, trace or test collection) and cached under ``$SONNET_JAX_CACHE/ext``
(default ``~/.cache/sonnet_jax/ext``) by a hash of its sources, jaxlib, oneDNN (location and version
header), the compiler's ``--version`` and the flags; a record of its size and sha256 sits next to it
and is checked before every load (a damaged library is never mapped). :func:`available` says
whether oneDNN's convolutions are loaded here (and :func:`unavailable_reason` why not);
``SONNET_JAX_ONEDNN=0`` turns the library off. The FFI ops that call it are in :mod:`.onednn`.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from pathlib import Path

import jax

_HERE = Path(__file__).parent
# the translation units: oneDNN's convolutions; the native Winograd kernels, the fused batch norm and the opaque
# identity (which need no oneDNN)
UNITS = (_HERE / "_onednn_conv.cc", _HERE / "_winograd_ffi.cc", _HERE / "_bn_relu.cc", _HERE / "_opaque.cc")
WINOGRAD_UNIT = UNITS[1]
NO_ONEDNN_UNITS = UNITS[1:]  # all that is built where oneDNN's headers and library are not found
HEADERS = (
    "_native_common.h",
    "_per_isa.h",
    "_conv_gemm.h",
    "_winograd.h",
    "_winograd_simd.h",
    "_strided.h",
    "_strided_simd.h",
    "_bn_relu_simd.h",
)
SOURCES = UNITS + tuple(_HERE / h for h in HEADERS)  # hashed
TARGETS = {
    "fwd": "sonnet_onednn_conv_fwd",
    "bwd_data": "sonnet_onednn_conv_bwd_data",
    "bwd_weights": "sonnet_onednn_conv_bwd_weights",
    "wino_fwd": "sonnet_winograd_fwd",
    "wino_bwd_data": "sonnet_winograd_bwd_data",
    "wino_bwd_weights": "sonnet_winograd_bwd_weights",
    "wino_bwd": "sonnet_winograd_bwd",
    "wino_fwd_stats": "sonnet_winograd_fwd_stats",
    "bnrelu_fwd": "sonnet_bnrelu_fwd",
    "bnrelu_apply": "sonnet_bnrelu_apply",
    "bnrelu_bwd": "sonnet_bnrelu_bwd",
    "bnrelu_conv1_fwd": "sonnet_conv1_fwd_stats",
    "bnrelu_conv1_bwd": "sonnet_conv1_bwd",
    "opaque": "sonnet_opaque",
}
_SYMBOLS = {
    "fwd": "SonnetConvFwd",
    "bwd_data": "SonnetConvBwdData",
    "bwd_weights": "SonnetConvBwdWeights",
    "wino_fwd": "SonnetWinoFwd",
    "wino_bwd_data": "SonnetWinoBwdData",
    "wino_bwd_weights": "SonnetWinoBwdWeights",
    "wino_bwd": "SonnetWinoBwd",
    "wino_fwd_stats": "SonnetWinoFwdStats",
    "bnrelu_fwd": "SonnetBnReluFwd",
    "bnrelu_apply": "SonnetBnReluApply",
    "bnrelu_bwd": "SonnetBnReluBwd",
    "bnrelu_conv1_fwd": "SonnetConv1FwdStats",
    "bnrelu_conv1_bwd": "SonnetConv1Bwd",
    "opaque": "SonnetOpaque",
}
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


def _units(root: Path | None) -> tuple[Path, ...]:
    """The translation units built: both with oneDNN, the Winograd kernels alone without it."""
    return UNITS if root is not None else NO_ONEDNN_UNITS


def library_path() -> Path:
    """The cached shared library for these sources, jaxlib, oneDNN (its location and version, or its
    absence: then a library of the Winograd kernels alone), the compiler (its ``--version``) and its
    flags (it may not exist yet)."""
    root = _dnnl_root()
    h = hashlib.sha256(b"".join(p.read_bytes() for p in SOURCES))
    units = ",".join(u.name for u in _units(root))
    h.update(f"{jax.__version__}|{root}|{units}|{sys.platform}|{' '.join(CXXFLAGS)}".encode())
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
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        os.close(self.fd)  # releases the lock


def build(force: bool = False, verbose: bool = False) -> Path:
    """Compile the FFI library (:func:`_compile_and_link`) unless a verified cached one exists
    (:func:`library_problem`); return its path. The library's size and sha256 go into a record next to it.

    Without oneDNN's headers and library (under $SONNET_JAX_DNNL_ROOT, the Python prefix or /usr) the
    library holds the native Winograd kernels alone. Raises RuntimeError saying what is missing (a
    compiler) or why the compiler failed (also recorded next to the library, for ``sonnet-jax
    env``); OSError where the cache directory cannot be written; ValueError for a bad
    ``SONNET_JAX_BUILD_JOBS`` (:func:`build_jobs`)."""
    root, jobs = _dnnl_root(), build_jobs()  # (a bad SONNET_JAX_BUILD_JOBS fails here, before any file is made)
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
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)  # atomic: concurrent loaders never see half a file
        os.close(fd)
        with tempfile.TemporaryDirectory(dir=out.parent) as objs:
            proc, cmd = _compile_and_link(cxx, root, _units(root), Path(objs), tmp, jobs)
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


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    try:
        return subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:  # $CXX is not an executable
        return subprocess.CompletedProcess(cmd, 127, "", f"cannot run {cmd[0]}: {e.strerror or e}")


BUILD_JOBS_ENV = "SONNET_JAX_BUILD_JOBS"


def build_jobs() -> int:
    """How many translation units :func:`build` compiles at once: ``SONNET_JAX_BUILD_JOBS`` (a positive integer),
    else one per core this process may run on. ValueError for a value that is not a positive integer."""
    env = os.environ.get(BUILD_JOBS_ENV, "").strip()
    if env:
        if not env.isdigit() or int(env) < 1:
            raise ValueError(f"{BUILD_JOBS_ENV} must be a positive integer (units compiled at once); got {env!r}")
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _compile_and_link(cxx: str, root: Path | None, units, objs: Path, out: str, jobs: int):
    """Compile ``units`` into objects under ``objs``, ``jobs`` at a time (:func:`build_jobs`; the units build apart: the
    library's build takes about the time of its longest units' share instead of their sum), then link them into
    ``out``. (the completed process, its command): the first compile that failed, or the link."""
    inc = [f"-I{jax.ffi.include_dir()}"] + ([f"-I{root / 'include'}"] if root is not None else [])
    flags = [f for f in CXXFLAGS if f != "-shared"]
    objects = [str(objs / f"{u.stem}.o") for u in units]
    cmds = [[cxx, *flags, "-c", str(u), "-o", o, *inc] for u, o in zip(units, objects)]
    failed: list = []  # in UNITS' order, the longest first; after a failed compile no other starts

    def compile_one(cmd):
        if failed:
            return None
        proc = _run(cmd)
        if proc.returncode != 0:
            failed.append(proc)
        return proc

    with ThreadPoolExecutor(max_workers=min(jobs, len(cmds))) as pool:
        list(pool.map(compile_one, cmds))
    if failed:
        return failed[0], failed[0].args
    cmd = [cxx, *CXXFLAGS, *objects, "-o", out]
    if root is not None:
        lib = _dnnl_lib(root)
        cmd += [f"-L{lib}", "-ldnnl", f"-Wl,-rpath,{lib}"]
    return _run(cmd), cmd


def last_build_error(lib: Path | None = None) -> str | None:
    """Why the last build of this library failed (recorded by :func:`build`), or None."""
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
            has_onednn = hasattr(lib, "sonnet_onednn_version")  # else the Winograd kernels alone
            for key, sym in _SYMBOLS.items():
                if has_onednn or key.startswith(("wino_", "bnrelu_", "opaque")):
                    jax.ffi.register_ffi_target(TARGETS[key], jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu")
            lib.sonnet_winograd_isa_calls.restype = ctypes.c_long
            lib.sonnet_fma_peak_gflops.restype = ctypes.c_double
            lib.sonnet_native_set_threads.restype = ctypes.c_int
            lib.sonnet_native_last_team.restype = ctypes.c_int
            lib.sonnet_native_peak_threads.restype = ctypes.c_int
            lib.sonnet_native_team_waits.restype = ctypes.c_long
            _state["lib"] = lib
            if has_onednn:
                lib.sonnet_onednn_wgrad_gemm_calls.restype = ctypes.c_long
                lib.sonnet_onednn_dgrad_gemm_calls.restype = ctypes.c_long
                lib.sonnet_strided_calls.restype = ctypes.c_long
                v = lib.sonnet_onednn_version()
                _state["version"] = f"{v // 10000}.{v // 100 % 100}.{v % 100}"
            else:
                _state["onednn_error"] = f"built without oneDNN, whose headers/library were not found: {INSTALL_HINT}"
        except (RuntimeError, OSError, AttributeError) as e:
            _state["error"] = str(e)
        return _state


def _build_problem() -> str | None:
    if _compiler() is None:
        return f"no C++ compiler (g++/c++ or $CXX): {INSTALL_HINT}"
    return None


_said: list = []


def _say_fallback(why: str) -> None:
    """One line on stderr, once per process: the library did not build, and what runs instead."""
    if _said:
        return
    _said.append(why)
    first = why.splitlines()[0] if why else "no reason recorded"
    first = first if len(first) <= 240 else first[:237] + "..."
    print(
        f"sonnet-jax: the native convolution library did not build ({first}); the pure-XLA convolutions "
        "are used (`sonnet-jax env --build` tries again and shows the compiler's output)",
        file=sys.stderr,
        flush=True,
    )


def ensure_built(verbose: bool = False) -> bool:
    """Build the library when it can be built and no intact one is cached (a damaged one is rebuilt),
    then load it. Returns whether oneDNN convolutions are available. Called by the CLI on first use;
    quiet when there is nothing to build with (``sonnet-jax env`` says why); one line on stderr, once
    per process, when the build fails or the cache directory cannot be written (the pure-XLA
    convolutions are used). A library whose last build failed (the same sources, compiler and flags:
    its cache key) is not rebuilt by every command, only by ``verbose`` (``sonnet-jax env --build``)."""
    if os.environ.get("SONNET_JAX_ONEDNN", "1").lower() in ("0", "false", "no", "off"):
        return False
    with _lock:
        loaded_now = "lib" in _state
    if loaded_now:
        return available()
    if library_problem(library_path()) is not None and _build_problem() is None:
        failed = None if verbose else last_build_error(library_path())
        if failed is not None:  # these sources, compiler and flags failed before: not again on every command
            with _lock:
                _state["error"] = failed
            _say_fallback(failed)
            return False
        try:
            build(verbose=verbose)
        except RuntimeError as e:
            with _lock:
                _state["error"] = str(e)
            _say_fallback(str(e))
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
    """True when the built library is loaded with oneDNN's convolutions (does not build it)."""
    st = _load()
    return "lib" in st and "onednn_error" not in st


def loaded() -> bool:
    """True when the built library is loaded, with or without oneDNN: the native Winograd kernels."""
    return "lib" in _load()


def unavailable_reason() -> str | None:
    """Why oneDNN's convolutions are not available here (None where they are)."""
    st = _load()
    return st.get("error") or st.get("onednn_error")


def library_reason() -> str | None:
    """Why the native library is not loaded here (None where it is)."""
    return _load().get("error")


def version() -> str | None:
    return _load().get("version")


def lib(onednn: bool = True):
    """The loaded library (ctypes); OneDNNUnavailable saying why where it is not loaded, or (``onednn``)
    where it was built without oneDNN."""
    st = _load()
    if "lib" not in st or (onednn and not available()):
        raise unavailable_error()
    return st["lib"]


class OneDNNUnavailable(ValueError, RuntimeError):
    """conv impl 'onednn' asked for where the library is not loaded (a setting error: ValueError,
    so the CLI reports it in one line; also a RuntimeError, as before)."""


def unavailable_error() -> OneDNNUnavailable:
    return OneDNNUnavailable(
        f"exec.conv_impl=onednn: conv impl 'onednn' is unavailable: {unavailable_reason()} "
        "(`sonnet-jax env` says more; exec.conv_impl=auto uses oneDNN only where it is available)"
    )
