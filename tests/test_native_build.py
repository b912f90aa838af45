"""The native library's C++ (sonnet_jax/ops/_*.cc, _*.h): the Winograd translation unit builds without
oneDNN and without its x86-64 code; a handler that cannot allocate returns an error Python sees as an
exception (the process lives on); the OpenMP team size follows the process's thread budget."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.ops import native, onednn
from tests.marks import needs_onednn

CXX = native._compiler()
needs_cxx = pytest.mark.skipif(CXX is None, reason="no C++ compiler (g++/c++ or $CXX)")
WINO_UNIT = next(u for u in native.UNITS if u.name == "_winograd_ffi.cc")
_NATIVE_OK, _NATIVE_WHY = onednn.winograd_native_support()
needs_native = pytest.mark.skipif(not _NATIVE_OK, reason=f"native Winograd conv unavailable: {_NATIVE_WHY}")


def _build_winograd_unit(tmp_path, *defines) -> str:
    """Compile _winograd_ffi.cc alone (the build's flags at -O0), with jaxlib's FFI headers only: no
    oneDNN include path, no -ldnnl. Returns the library's path."""
    out = str(tmp_path / "libwino.so")
    cmd = [CXX, *native.CXXFLAGS, "-O0", str(WINO_UNIT), "-o", out, f"-I{jax.ffi.include_dir()}", *defines]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def _symbols(lib: str, *flags) -> str:
    return subprocess.run(["nm", "-D", *flags, lib], capture_output=True, text=True, check=True).stdout


@pytest.mark.slow
@needs_cxx
@pytest.mark.skipif(shutil.which("nm") is None, reason="no nm (binutils)")
def test_the_winograd_unit_builds_without_onednn(tmp_path):
    lib = _build_winograd_unit(tmp_path)
    defined = _symbols(lib, "--defined-only")
    for sym in ("SonnetWinoFwd", "SonnetWinoBwdData", "SonnetWinoBwdWeights", "sonnet_fma_peak_gflops"):
        assert sym in defined, sym
    assert "dnnl" not in _symbols(lib, "--undefined-only").lower()  # nothing of oneDNN is needed


_CALL_WITHOUT_X86 = """
import ctypes, sys
import jax, jax.numpy as jnp, numpy as np
lib = ctypes.CDLL(sys.argv[1])
jax.ffi.register_ffi_target("test_wino_fwd", jax.ffi.pycapsule(lib.SonnetWinoFwd), platform="cpu")
isa, threads = ctypes.c_int(-1), ctypes.c_int(0)
lib.sonnet_fma_peak_gflops.restype = ctypes.c_double
print("peak", lib.sonnet_fma_peak_gflops(ctypes.c_double(0.01), ctypes.byref(isa), ctypes.byref(threads)), isa.value)
x, k = jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16))
a = lambda v: np.asarray(v, np.int64)
call = jax.ffi.ffi_call("test_wino_fwd", jax.ShapeDtypeStruct((1, 5, 5, 16), jnp.float32))
try:
    geom = dict(stride=a((1, 1)), pad_lo=a((1, 1)), pad_hi=a((1, 1)), dilation=a((1, 1)), tile=np.int64(4))
    jax.block_until_ready(call(x, k, **geom))
    print("ran")
except Exception as e:
    print("refused:", e)
"""


@pytest.mark.slow
@needs_cxx
def test_without_the_x86_code_the_winograd_unit_builds_and_refuses_by_name(tmp_path):
    """SONNET_NO_X86 compiles the unit as for another CPU: no AVX code in it (where objdump can say),
    and its handlers load and return an error naming the reason, which Python raises."""
    lib = _build_winograd_unit(tmp_path, "-DSONNET_NO_X86")
    if shutil.which("objdump"):
        asm = subprocess.run(["objdump", "-d", lib], capture_output=True, text=True, check=True).stdout
        assert "ymm" not in asm and "zmm" not in asm
    proc = subprocess.run([sys.executable, "-c", _CALL_WITHOUT_X86, lib], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "peak 0.0 0" in proc.stdout  # nothing measured: no x86 vector ISA compiled in
    assert "refused:" in proc.stdout and "the native Winograd kernels need an x86-64 CPU" in proc.stdout


_OUT_OF_SCRATCH = """
import os
import jax, jax.numpy as jnp, numpy as np
from sonnet_jax.ops import conv
from sonnet_jax.ops import native

assert native.available(), native.unavailable_reason()
x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 12, 13, 16)), jnp.float32)
k = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3, 16, 16)), jnp.float32)
want = conv.conv2d(x, k, impl="lax")
def run(impl):
    return jax.jit(jax.value_and_grad(lambda x, k: jnp.sum(conv.conv2d(x, k, impl=impl)), (0, 1)))
runs = {"winograd_native": run("winograd_native"), "onednn": run("onednn")}
os.environ["SONNET_JAX_ONEDNN_WGRAD"] = "gemm"  # the GEMM backward passes and their buffers
os.environ["SONNET_JAX_ONEDNN_DGRAD"] = "gemm"
for name, f in runs.items():
    os.environ["SONNET_JAX_NATIVE_SCRATCH_MB"] = "0.001"  # 1 KB: no call fits
    try:
        jax.block_until_ready(f(x, k))
        print(name, "ran")
    except Exception as e:
        print(name, "raised", type(e).__name__, str(e).splitlines()[0][:300])
    os.environ.pop("SONNET_JAX_NATIVE_SCRATCH_MB")
    v, _ = f(x, k)
    print(name, "then", bool(np.isclose(float(v), float(jnp.sum(want)), rtol=1e-4)))
print("alive")
"""


@needs_onednn
@pytest.mark.skipif(not _NATIVE_OK, reason=f"native Winograd conv unavailable: {_NATIVE_WHY}")
def test_a_failed_allocation_is_an_exception_and_the_process_lives_on():
    """SONNET_JAX_NATIVE_SCRATCH_MB caps one call's scratch: over it the allocation fails with
    std::bad_alloc inside the handler, which returns an error instead (a C++ exception through the FFI
    boundary would end the process); Python raises it, and the next call, uncapped, runs."""
    env = {**os.environ, "SONNET_JAX_CONV_CALIBRATE": "0"}
    proc = subprocess.run([sys.executable, "-c", _OUT_OF_SCRATCH], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout
    for name in ("winograd_native", "onednn"):
        line = next(s for s in out.splitlines() if s.startswith(f"{name} raised"))
        assert "out of memory for its scratch buffers (std::bad_alloc)" in line, out
        assert f"{name} then True" in out, out
    assert out.rstrip().endswith("alive")


@needs_native
def test_the_team_size_follows_the_thread_budget(monkeypatch):
    """SONNET_JAX_NATIVE_THREADS (read at each call), else sonnet_native_set_threads, else
    OMP_NUM_THREADS / the cores: the OpenMP team a native conv runs with (never more than its work)."""
    lib = native.lib()
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 24, 40, 16)), jnp.float32)
    k = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3, 16, 16)), jnp.float32)
    runs = {
        "winograd": jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (24, 40))),
        "onednn": jax.jit(lambda x, k: onednn.conv(x, k, (1, 1), ((1, 1), (1, 1)), (1, 1), (24, 40))),
    }

    def team(f):
        jax.block_until_ready(f(x, k))
        return lib.sonnet_native_last_team()

    try:
        for name, f in runs.items():
            monkeypatch.setenv("SONNET_JAX_NATIVE_THREADS", "1")
            assert team(f) == 1, name
            monkeypatch.delenv("SONNET_JAX_NATIVE_THREADS")
            assert lib.sonnet_native_set_threads(1) == 1
            assert team(f) == 1, name
            assert lib.sonnet_native_set_threads(0) >= 1  # back to OMP_NUM_THREADS / the cores
            if (os.cpu_count() or 1) >= 2:
                monkeypatch.setenv("SONNET_JAX_NATIVE_THREADS", "2")
                assert team(f) == 2, name
                monkeypatch.delenv("SONNET_JAX_NATIVE_THREADS")
    finally:
        lib.sonnet_native_set_threads(0)


@needs_onednn
@needs_native
def test_native_calls_at_the_same_time_wait_for_threads_instead_of_oversubscribing():
    """Two native convs called at once (as XLA runs independent custom calls on two of its threads):
    together they never hold more threads than the budget; the later one waits for the earlier one's
    threads (two OpenMP teams on the same cores made a 40 ms oneDNN pass take 260 ms), and both results
    are right."""
    import threading

    lib = native.lib()
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(8, 64, 96, 32)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 32, 32)) / 17, jnp.float32)
    runs = {
        "onednn": jax.jit(lambda x, k: onednn.conv(x, k, (1, 1), ((1, 1), (1, 1)), (1, 1), (64, 96))),
        "winograd": jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (64, 96))),
    }
    want = {name: np.asarray(f(x, k)) for name, f in runs.items()}
    out, errors = {}, []

    def hammer(name):
        try:
            for _ in range(12):
                out[name] = np.asarray(jax.block_until_ready(runs[name](x, k)))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    try:
        assert lib.sonnet_native_set_threads(2) == 2
        waits, _ = lib.sonnet_native_team_waits(), lib.sonnet_native_peak_threads(1)
        threads = [threading.Thread(target=hammer, args=(name,)) for name in runs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors, errors
        assert lib.sonnet_native_peak_threads(0) == 2  # one call's whole team at a time, never 2 + 1
        assert lib.sonnet_native_team_waits() > waits  # the calls did meet, and one waited
        for name in runs:
            np.testing.assert_array_equal(out[name], want[name])
    finally:
        lib.sonnet_native_set_threads(0)


_BUDGET_AFTER_A_SMALL_TEAM = """
import jax, jax.numpy as jnp, numpy as np
from sonnet_jax.ops import native, onednn

lib = native.lib()
x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 24, 40, 16)), jnp.float32)
k = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3, 16, 16)), jnp.float32)
dnn = jax.jit(lambda x, k: onednn.conv(x, k, (1, 1), ((1, 1), (1, 1)), (1, 1), (24, 40)))
wino = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (24, 40)))
teams = []
for budget in (1, 0, 1, 0):  # 0: back to the process's own budget (OMP_NUM_THREADS)
    lib.sonnet_native_set_threads(budget)
    for f in (dnn, wino):
        jax.block_until_ready(f(x, k))
        teams.append(lib.sonnet_native_last_team())
print(*teams)
"""


@needs_onednn
@needs_native
def test_a_small_onednn_team_does_not_shrink_the_budget_of_later_calls():
    """A oneDNN call sets its XLA thread's OpenMP team to its share; once the budget is back, every
    later call on that thread (oneDNN's or Winograd's) gets the whole budget again, not that share."""
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    env.pop("SONNET_JAX_NATIVE_THREADS", None)
    proc = subprocess.run(
        [sys.executable, "-c", _BUDGET_AFTER_A_SMALL_TEAM], env=env, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["1", "1", "2", "2", "1", "1", "2", "2"]


_WITHOUT_ONEDNN = """
import jax, jax.numpy as jnp, numpy as np
from sonnet_jax.ops import conv, native, onednn

native._dnnl_root = lambda: None  # as on a machine without the [onednn] extra
assert native.ensure_built() is False  # no oneDNN convolutions ...
assert native.loaded(), native.library_reason()  # ... but the library, with the Winograd kernels
print("reason:", native.unavailable_reason())
x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 9, 13, 16)), jnp.float32)
k = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3, 16, 32)) / 12, jnp.float32)
g = jnp.asarray(np.random.default_rng(2).normal(size=(2, 9, 13, 32)), jnp.float32)
for impl in ("winograd_native", "lax"):
    v, (dx, dk) = jax.value_and_grad(lambda x, k: jnp.vdot(conv.conv2d(x, k, impl=impl), g), (0, 1))(x, k)
    print(impl, float(v), float(jnp.sum(dx * dx)), float(jnp.sum(dk * dk)))
print("isa calls", sum(onednn.winograd_isa_calls().values()))
print("auto", conv.resolve_impl("auto", (3, 3, 64, 64), 1))
try:
    conv.conv2d(x, k, impl="onednn")
except ValueError as e:
    print("onednn refused:", e)
"""


@pytest.mark.slow
@needs_cxx
@pytest.mark.skipif(not _NATIVE_OK, reason=f"native Winograd conv unavailable: {_NATIVE_WHY}")
def test_without_onednn_the_library_holds_the_winograd_kernels(tmp_path):
    """Where oneDNN's headers and library are not found, the build compiles the Winograd unit alone:
    conv_impl="winograd_native" runs (and matches lax, both gradients too), "onednn" is refused
    saying why, "auto" uses im2col where no calibration chose Winograd."""
    env = {**os.environ, "SONNET_JAX_CACHE": str(tmp_path / "cache"), "SONNET_JAX_CONV_CALIBRATE": "0"}
    proc = subprocess.run([sys.executable, "-c", _WITHOUT_ONEDNN], capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = {line.split()[0]: line.split()[1:] for line in proc.stdout.splitlines()}
    np.testing.assert_allclose(np.array(rows["winograd_native"], float), np.array(rows["lax"], float), rtol=1e-4)
    assert int(rows["isa"][-1]) == 2  # forward and backward (input and kernel gradient, one call) ran natively
    assert rows["auto"] == ["im2col"]
    assert "built without oneDNN" in proc.stdout and "onednn refused:" in proc.stdout
    built = list((tmp_path / "cache" / "ext").glob("*.so"))
    assert len(built) == 1 and "dnnl" not in _symbols(str(built[0]), "--undefined-only").lower()


BN_UNIT = next(u for u in native.UNITS if u.name == "_bn_relu.cc")

_BN_WITHOUT_X86 = """
import ctypes, sys
import jax, jax.numpy as jnp, numpy as np
lib = ctypes.CDLL(sys.argv[1])
jax.ffi.register_ffi_target("test_bn_fwd", jax.ffi.pycapsule(lib.SonnetBnReluFwd), platform="cpu")
y = np.random.default_rng(0).normal(size=(4, 6, 32)).astype(np.float32)
g, b = np.full(32, 1.5, np.float32), np.full(32, 0.25, np.float32)
h = np.linspace(-0.5, 0.5, 32).astype(np.float32)  # the conv bias, added before the ReLU
p = jax.ShapeDtypeStruct((32,), jnp.float32)
out, mean, var = jax.ffi.ffi_call("test_bn_fwd", (jax.ShapeDtypeStruct(y.shape, jnp.float32), p, p))(
    y, h, g, b, eps=np.float32(1e-5))
z = np.maximum(y + h, 0).reshape(-1, 32)
want = (z - z.mean(0)) / np.sqrt(z.var(0) + 1e-5) * g + b
print("err", float(np.abs(np.asarray(out).reshape(-1, 32) - want).max()), lib.sonnet_bnrelu_isa_calls(0))
"""


@pytest.mark.slow
@needs_cxx
def test_the_fused_batch_norm_unit_builds_without_onednn_and_x86_and_runs_its_plain_kernels(tmp_path):
    """_bn_relu.cc alone with SONNET_NO_X86, as another CPU gets it: no AVX code, no oneDNN, and the
    plain kernels give batch norm of ReLU (numpy's) on their one call."""
    out = str(tmp_path / "libbn.so")
    cmd = [CXX, *native.CXXFLAGS, "-O0", str(BN_UNIT), "-o", out, f"-I{jax.ffi.include_dir()}", "-DSONNET_NO_X86"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    if shutil.which("objdump"):
        asm = subprocess.run(["objdump", "-d", out], capture_output=True, text=True, check=True).stdout
        assert "ymm" not in asm and "zmm" not in asm
    if shutil.which("nm"):
        assert "dnnl" not in _symbols(out, "--undefined-only").lower()
    proc = subprocess.run([sys.executable, "-c", _BN_WITHOUT_X86, out], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    err, plain_calls = proc.stdout.split()[1:3]
    assert float(err) < 1e-4 and int(plain_calls) == 1
