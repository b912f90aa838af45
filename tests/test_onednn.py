"""The oneDNN convolution (``conv_impl="onednn"``): equal to lax.conv forward, backward, under vmap
and inside a scan; clear errors when it cannot be used. Skipped where it cannot be built (no
compiler or no oneDNN wheel): the pure-XLA impls cover those machines."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.ops import conv, native, onednn
from tests.marks import needs_native_bf16, needs_onednn

TCN_NARROW = (3, 1, 8, 16)  # a quick-preset-like TCN kernel: float32 "auto" gives it im2col

CASES = [  # B, H, W, Cin, Cout, k, stride, padding, dilation
    (2, 9, 11, 3, 5, 3, 1, "same", 1),
    (2, 9, 11, 4, 6, 3, 2, "valid", 1),
    (3, 10, 7, 1, 8, 3, 1, "same", 1),  # the SoNNET's 1-channel first conv
    (2, 12, 9, 5, 4, 1, 2, "valid", 1),  # the strided 1x1 reduction
    (2, 13, 9, 5, 4, 3, 1, "same", 2),
    (2, 8, 8, 4, 4, 3, 2, "same", 1),  # "same" with an odd total pad
    (2, 7, 6, 3, 2, (3, 1), (2, 1), "valid", 1),
]


def _arrays(case, seed=0):
    B, H, W, ci, co, k, *_ = case
    kh, kw = (k, k) if isinstance(k, int) else k
    rng = np.random.default_rng(seed)
    return (
        jnp.asarray(rng.normal(size=(B, H, W, ci)), jnp.float32),
        jnp.asarray(rng.normal(size=(kh, kw, ci, co)), jnp.float32),
    )


def _loss(impl, case):
    *_, s, p, d = case

    def f(x, k):
        return jnp.sum(jnp.sin(conv.conv2d(x, k, stride=s, padding=p, dilation=d, impl=impl)))

    return f


@needs_onednn
@pytest.mark.parametrize("case", CASES)
def test_onednn_matches_lax_forward_and_gradients(case):
    x, k = _arrays(case)
    *_, s, p, d = case
    y0 = conv.conv2d(x, k, stride=s, padding=p, dilation=d, impl="lax")
    y1 = jax.jit(lambda x, k: conv.conv2d(x, k, stride=s, padding=p, dilation=d, impl="onednn"))(x, k)
    assert y1.shape == y0.shape
    np.testing.assert_allclose(y1, y0, rtol=1e-5, atol=1e-4)
    g0 = jax.grad(_loss("lax", case), (0, 1))(x, k)
    g1 = jax.jit(jax.grad(_loss("onednn", case), (0, 1)))(x, k)
    for a, b in zip(g1, g0):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


@pytest.mark.slow
@needs_onednn
@pytest.mark.parametrize("case", [CASES[0], CASES[1], CASES[4]])
def test_onednn_under_vmap_over_folds(case):
    x, k = _arrays(case)
    X = jnp.stack([x, 2 * x, x - 1])
    K = jnp.stack([k, 0.5 * k, -k])
    want = jax.vmap(jax.grad(_loss("lax", case), (0, 1)))(X, K)  # per-fold weights
    got = jax.jit(jax.vmap(jax.grad(_loss("onednn", case), (0, 1))))(X, K)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
    *_, s, p, d = case
    f = lambda impl: jax.vmap(lambda x: conv.conv2d(x, k, stride=s, padding=p, dilation=d, impl=impl))  # shared weights
    np.testing.assert_allclose(jax.jit(f("onednn"))(X), f("lax")(X), rtol=1e-5, atol=1e-4)
    # grad of a vmapped loss (the other nesting order) and a nested vmap (two leading group axes)
    gk = jax.jit(jax.grad(lambda K: jnp.sum(jax.vmap(_loss("onednn", case))(X, K))))(K)
    np.testing.assert_allclose(gk, want[1], rtol=1e-5, atol=1e-4)
    XX, KK = jnp.stack([X, X[::-1]]), jnp.stack([K, K[::-1]])
    nested = jax.jit(jax.vmap(jax.vmap(_loss("onednn", case))))(XX, KK)
    np.testing.assert_allclose(nested, jax.vmap(jax.vmap(_loss("lax", case)))(XX, KK), rtol=1e-5, atol=1e-3)


@needs_onednn
def test_onednn_inside_a_scan_matches_lax():
    """The trainer's epoch is a lax.scan; the custom calls run in its body like any op."""
    case = CASES[0]
    x, k = _arrays(case)

    def run(impl):
        def body(k, xs):
            l, gk = jax.value_and_grad(lambda k: _loss(impl, case)(xs, k))(k)
            return k - 0.01 * gk, l

        return jax.jit(lambda k: jax.lax.scan(body, k, jnp.stack([x, -x, 0.5 * x])))(k)

    (k0, l0), (k1, l1) = run("lax"), run("onednn")
    np.testing.assert_allclose(l1, l0, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(k1, k0, rtol=1e-5, atol=1e-5)


@needs_onednn
def test_onednn_zero_gradient_and_empty_batch():
    x, k = _arrays(CASES[0])
    gk = jax.grad(lambda k: jnp.sum(0.0 * conv.conv2d(x, k, impl="onednn")))(k)
    assert not np.any(np.asarray(gk))
    y = conv.conv2d(x[:0], k, impl="onednn")
    assert y.shape == (0,) + x.shape[1:3] + (k.shape[-1],)


@needs_onednn
def test_onednn_rejects_non_fp32():
    x, k = _arrays(CASES[0])
    with pytest.raises(TypeError, match="fp32"):
        conv.conv2d(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16), impl="onednn")


def test_unavailable_onednn_raises_a_clear_error(monkeypatch):
    monkeypatch.setattr(native, "_state", {"error": "no C++ compiler (test)"})
    x, k = _arrays(CASES[0])
    with pytest.raises(RuntimeError, match="unavailable: no C\\+\\+ compiler"):
        conv.conv2d(x, k, impl="onednn")
    assert conv.resolve_impl("auto", (3, 3, 64, 64), 1) != "onednn"


def test_build_reports_what_is_missing(monkeypatch, tmp_path):
    """No compiler: nothing to build with, said by name (without oneDNN the Winograd kernels are
    built alone: tests/test_native_build.py)."""
    monkeypatch.setattr(native, "_dnnl_root", lambda: tmp_path)
    monkeypatch.setattr(native, "_compiler", lambda: None)
    with pytest.raises(RuntimeError, match="no C\\+\\+ compiler"):
        native.build()


def _bf(a):
    return a.astype(jnp.bfloat16).astype(jnp.float32)


@pytest.mark.slow
@needs_native_bf16
@pytest.mark.parametrize("case", [CASES[0], CASES[1], CASES[2], CASES[6]])
def test_onednn_bfloat16_is_the_fp32_conv_of_rounded_operands(case):
    """Mixed precision: a product of two bfloat16 numbers is exact in fp32, so the bf16 conv equals
    the fp32 conv of the rounded operands up to summation order, forward and both gradients (the
    backward pass rounds the incoming gradient too)."""
    x, k = _arrays(case)
    *_, s, p, d = case

    def f(impl, prec):
        return lambda x, k: conv.conv2d(x, k, stride=s, padding=p, dilation=d, impl=impl, precision=prec)

    y, pull = jax.vjp(jax.jit(f("onednn", "bfloat16")), x, k)
    y_ref, pull_ref = jax.vjp(f("lax", "float32"), _bf(x), _bf(k))
    np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-4)
    assert np.abs(np.asarray(y) - np.asarray(f("lax", "float32")(x, k))).max() > 1e-3  # really rounded
    g = jax.random.normal(jax.random.PRNGKey(5), y.shape)
    for got, want in zip(pull(g), pull_ref(_bf(g))):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)


@pytest.mark.slow
@needs_native_bf16
def test_bfloat16_under_vmap_and_in_a_model():
    from sonnet_jax.models.registry import get_model, model_config
    from sonnet_jax.ops.conv import ConvSpec
    from sonnet_jax.spec import FeatureSpec

    case = CASES[0]
    x, k = _arrays(case)
    X, K = jnp.stack([x, -x]), jnp.stack([k, 2 * k])
    got = jax.jit(jax.vmap(lambda x, k: conv.conv2d(x, k, impl="onednn", precision="bfloat16")))(X, K)
    want = jax.vmap(lambda x, k: conv.conv2d(x, k, impl="lax"))(_bf(X), _bf(K))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    spec = FeatureSpec.from_drop(("speaking", "face"), fps=2.5)
    for name in ("triplet-sonnet", "triplet-tcn"):
        cfg = model_config(name, "tiny")
        convs = [ConvSpec("onednn", p) for p in ("float32", "bfloat16")]
        m = get_model(name)
        v = m.init(jax.random.PRNGKey(0), cfg, spec, conv=convs[0])
        rng = np.random.default_rng(1)
        batch = {
            n: jnp.asarray(rng.normal(size=(4, spec.frames, spec.width)), jnp.float32)
            for n in ("target", "left", "right")
        }
        batch["bite"] = jnp.asarray(rng.uniform(0, 3, size=(4, 2)), jnp.float32)
        (l32, _), (l16, _) = [m.apply(v, batch, cfg=cfg, spec=spec, train=False, conv=c) for c in convs]
        assert np.all(np.isfinite(l16)) and not np.array_equal(l16, l32)
        np.testing.assert_allclose(l16, l32, rtol=0.05, atol=0.05)


@needs_onednn
def test_bfloat16_auto_puts_every_conv_on_onednn():
    """In float32 "auto" runs the TCN's narrow k x 1 convs as im2col; bfloat16 exists only on
    oneDNN, so "auto" with bfloat16 sends those convs there too instead of refusing the model."""
    assert conv.resolve_impl("auto", TCN_NARROW) == "im2col"
    assert conv.resolve_impl("auto", TCN_NARROW, 1, "bfloat16") == "onednn"


@needs_native_bf16
def test_bfloat16_auto_runs_the_tcn_conv():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 12, 1, TCN_NARROW[2])), jnp.float32)
    k = jnp.asarray(rng.normal(size=TCN_NARROW), jnp.float32)
    got = conv.conv2d(x, k, impl="auto", precision="bfloat16")
    np.testing.assert_allclose(got, conv.conv2d(_bf(x), _bf(k), impl="lax"), rtol=1e-5, atol=1e-4)


def test_bfloat16_needs_onednn_and_a_known_precision(monkeypatch):
    from sonnet_jax.config import ConfigError, ExecConfig

    x, k = _arrays(CASES[0])
    monkeypatch.setattr(onednn, "native_bf16", lambda: (True, "test"))
    with pytest.raises(ValueError, match="bfloat16' needs conv impl 'onednn'"):
        conv.conv2d(x, k, impl="im2col", precision="bfloat16")
    with pytest.raises(ValueError, match="precision"):
        conv.conv2d(x, k, impl="lax", precision="float16")
    with pytest.raises(ConfigError, match="conv_precision"):
        ExecConfig(conv_precision="half")


def test_bfloat16_refused_without_native_support(monkeypatch):
    """A CPU without AMX-BF16 / AVX512-BF16 would emulate bf16 several times slower than fp32:
    the bf16 precision is refused there with the reason, never run silently."""
    x, k = _arrays(CASES[0])
    monkeypatch.setattr(onednn, "native_bf16", lambda: (False, "the CPU has neither amx_bf16 nor avx512_bf16"))
    with pytest.raises(ValueError, match="needs a CPU with native bf16: the CPU has neither"):
        conv.conv2d(x, k, impl="onednn", precision="bfloat16")


def test_bfloat16_follows_the_cpu_flags_it_reads(monkeypatch, tmp_path):
    """conv2d's bf16 decision comes from the CPU flags native_bf16 reads: a CPU that reports
    AVX512-BF16 is let through to oneDNN, one that reports only AVX-512F is refused by name."""
    real = onednn.native_bf16
    x, k = _arrays(CASES[0])
    info = tmp_path / "cpuinfo"
    monkeypatch.setattr(onednn, "native_bf16", lambda: real(str(info)))
    info.write_text("processor\t: 0\nflags\t: fpu avx2 avx512f\n")
    with pytest.raises(ValueError, match="native bf16: the CPU has neither amx_bf16 nor avx512_bf16"):
        conv.conv2d(x, k, impl="onednn", precision="bfloat16")
    info.write_text("processor\t: 0\nflags\t: fpu avx2 avx512f avx512_bf16\n")
    monkeypatch.setattr(native, "_state", {"error": "not built (test)"})  # past the bf16 check: oneDNN itself
    with pytest.raises(RuntimeError, match="conv impl 'onednn' is unavailable: not built \\(test\\)"):
        conv.conv2d(x, k, impl="onednn", precision="bfloat16")


def test_native_bf16_reads_the_cpu_flags(tmp_path):
    for text, want in (
        ("flags\t: fpu avx512f amx_bf16 amx_tile\n", True),
        ("flags\t: fpu avx2 avx512f\n", False),
        ("flags\t: avx512_bf16 avx512f\n", True),
    ):
        f = tmp_path / "cpuinfo"
        f.write_text("processor\t: 0\n" + text)
        assert onednn.native_bf16(str(f))[0] is want
    assert onednn.native_bf16(str(tmp_path / "missing")) == (False, f"CPU flags unreadable ({tmp_path / 'missing'})")


@needs_onednn
def test_fma_peak_uses_the_widest_isa_the_cpu_reports():
    """The FMA-peak probe runs AVX-512 chains where the CPU has AVX-512F, AVX2 chains otherwise, on
    the convolutions' OpenMP threads; it refuses a non-positive duration."""
    from sonnet_jax.hostenv import cpu_flags

    flags = cpu_flags() or set()
    want = "avx512" if "avx512f" in flags else "avx2" if {"avx2", "fma"} <= flags else None
    if want is None:
        with pytest.raises(RuntimeError, match="neither AVX-512F nor AVX2"):
            onednn.fma_peak(0.05)
        return
    pk = onednn.fma_peak(0.05)
    assert pk["isa"] == want and pk["threads"] >= 1 and pk["gflops"] > 0
    with pytest.raises(ValueError, match="seconds must be > 0"):
        onednn.fma_peak(0)


def test_nothing_builds_the_library_but_an_explicit_call(monkeypatch, tmp_path):
    """available() (import, tracing, 'auto', test collection) only loads a cached library; only
    ensure_built() / build() compile it (the CLI's first use, `sonnet-jax env --build`)."""
    built = []
    monkeypatch.delenv("SONNET_JAX_ONEDNN", raising=False)  # the off switch would give another reason
    monkeypatch.setattr(native, "_state", {})
    monkeypatch.setattr(native, "library_path", lambda: tmp_path / "libsonnet_onednn-test.so")
    monkeypatch.setattr(native, "build", lambda **kw: built.append(kw) or (_ for _ in ()).throw(RuntimeError("x")))
    assert not native.available() and "not built" in native.unavailable_reason()
    assert conv.resolve_impl("auto", (3, 3, 64, 64)) != "onednn" and built == []
    monkeypatch.setattr(native, "_build_problem", lambda: None)
    assert native.ensure_built() is False and len(built) == 1  # an explicit call tries to build


# ----------------------------------------------------------------- the extension cache (a temporary one)


def _fake_dnnl(root):
    """A oneDNN install the build finds (headers and library files; the fake compilers never read them)."""
    (root / "include").mkdir(parents=True)
    (root / "include" / "dnnl.hpp").write_text("")
    (root / "lib").mkdir()
    (root / "lib" / "libdnnl.so").write_text("")
    return root


def _sh_compiler(path, body):
    """A $CXX, the shell script ``body``, that answers ``--version`` as this machine's compiler does (so it names
    the same cached library)."""
    real = native._compiler() or "false"
    path.write_text(f'#!/bin/sh\n[ "$1" = "--version" ] && exec "{real}" --version\n{body}')
    path.chmod(0o755)
    return path


def _fake_compiler(path, copy_from=None):
    """A $CXX that writes ``copy_from`` where the build asks for its output (or fails, saying so)."""
    act = f'cp "{copy_from}" "$2"; exit 0' if copy_from else 'echo "fake-cxx: error: no space for the test" >&2; exit 3'
    return _sh_compiler(path, f'while [ $# -gt 0 ]; do [ "$1" = "-o" ] && {{ {act}; }}; shift; done\nexit 1\n')


def _cache_env(tmp_path, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("SONNET_JAX_ONEDNN", "CXX")}
    return {**env, "SONNET_JAX_CACHE": str(tmp_path / "cache"), **extra}


def _python(code, env):
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@needs_onednn
def test_a_damaged_cached_library_is_never_mapped_and_is_rebuilt(tmp_path):
    """A truncated or edited library in the cache is refused before it is loaded (mapping a truncated
    shared library kills the process with SIGBUS) and the next command's build replaces it."""
    good = native.library_path()  # this process's (intact, loaded) library
    env = _cache_env(tmp_path)
    name = _python("from sonnet_jax.ops import native; print(native.library_path())", env).stdout.strip()
    lib = Path(name)
    assert lib.name == good.name and lib.parent == tmp_path / "cache" / "ext"
    lib.parent.mkdir(parents=True)
    for damage in ("truncate", "flip"):
        shutil.copy(good, lib)
        shutil.copy(native.build_record_path(good), native.build_record_path(lib))
        data = bytearray(lib.read_bytes())
        if damage == "truncate":
            lib.write_bytes(data[: len(data) // 2])
        else:
            data[len(data) // 2] ^= 0xFF
            lib.write_bytes(bytes(data))
        r = _python(
            "from sonnet_jax.ops import native; print(native.available()); print(native.unavailable_reason())", env
        )
        assert r.returncode == 0, (damage, r.returncode, r.stderr[-2000:])
        assert r.stdout.splitlines()[0] == "False"
        assert "is not loaded" in r.stdout and ("truncated" if damage == "truncate" else "sha256 differs") in r.stdout
    # every command's ensure_built rebuilds it (here with a "compiler" that writes the intact library)
    cxx = _fake_compiler(tmp_path / "cxx", copy_from=good)
    r = _python(
        "from sonnet_jax.ops import native; print(native.ensure_built(), native.version())", {**env, "CXX": str(cxx)}
    )
    assert r.returncode == 0 and r.stdout.split()[0] == "True", r.stderr[-2000:]
    assert lib.read_bytes() == good.read_bytes() and native.library_problem(lib) is None


def test_the_library_key_covers_the_compiler_and_onednns_version(tmp_path, monkeypatch):
    """Another compiler (its --version) or another oneDNN version header names another cached library,
    so neither loads a library that the other built; the same compiler named by $CXX keeps the name."""
    monkeypatch.delenv("CXX", raising=False)
    base = native.library_path()
    real = shutil.which("g++") or shutil.which("c++")
    if real is not None and native._compiler() == real:
        monkeypatch.setenv("CXX", real)
        assert native.library_path() == base
    fake = tmp_path / "fake-c++"
    fake.write_text('#!/bin/sh\necho "fake-c++ (sonnet-jax test) 99.0"\n')
    fake.chmod(0o755)
    monkeypatch.setenv("CXX", str(fake))
    other_cxx = native.library_path()
    assert other_cxx != base and other_cxx.parent == base.parent
    monkeypatch.delenv("CXX")
    root = native._dnnl_root()
    if root is None:
        pytest.skip("oneDNN not installed: no version header to vary")
    fake_root = tmp_path / "dnnl"
    (fake_root / "include" / "oneapi" / "dnnl").mkdir(parents=True)
    shutil.copy(root / "include" / "dnnl.hpp", fake_root / "include" / "dnnl.hpp")
    (fake_root / "lib").symlink_to(native._dnnl_lib(root))
    header = fake_root / "include" / "oneapi" / "dnnl" / "dnnl_version.h"
    header.write_bytes(native._dnnl_version(root))
    monkeypatch.setenv("SONNET_JAX_DNNL_ROOT", str(fake_root))
    same_version = native.library_path()  # another location of the same version: its own name too
    header.write_bytes(native._dnnl_version(root) + b"\n#define DNNL_VERSION_PATCH_SONNET_TEST 1\n")
    assert native.library_path() not in (base, same_version, other_cxx)


@pytest.mark.slow
def test_a_failed_build_is_what_env_reports(tmp_path, monkeypatch):
    """After a build that failed (in another process), `sonnet-jax env` says how it failed, not
    "run env --build"."""
    root = _fake_dnnl(tmp_path / "dnnl")
    cxx = _fake_compiler(tmp_path / "cxx")
    env = _cache_env(tmp_path, SONNET_JAX_DNNL_ROOT=str(root), CXX=str(cxx))
    r = _python("from sonnet_jax.ops import native; print(native.ensure_built())", env)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "sonnet_jax.cli", "env"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(x for x in r.stdout.splitlines() if x.startswith("oneDNN convolution:"))
    assert "exited with status 3" in line and "env --build" not in line, line
    assert "fake-cxx: error: no space for the test" in r.stdout


def _logging_compiler(path, log):
    """A $CXX that appends "start|end <its -c unit or link> <time>" to ``log`` around a 0.3 s sleep and writes an
    empty file where it is asked for its output."""
    return _sh_compiler(
        path,
        'what=link; out=""; prev=""\n'
        'for a in "$@"; do [ "$prev" = "-c" ] && what="$a"; [ "$prev" = "-o" ] && out="$a"; prev="$a"; done\n'
        f'echo "start $what $(date +%s.%N)" >> "{log}"; sleep 0.3; : > "$out"\n'
        f'echo "end $what $(date +%s.%N)" >> "{log}"\n',
    )


@pytest.mark.parametrize("jobs", [1, 2])
def test_the_build_compiles_its_units_apart_as_many_at_once_as_its_jobs(tmp_path, monkeypatch, jobs):
    """native.build compiles each translation unit to its own object, SONNET_JAX_BUILD_JOBS of them at once (2:
    compiles overlap in time; 1: none do), then links every object once they are all done."""
    log = tmp_path / "log"
    root = _fake_dnnl(tmp_path / "dnnl")
    monkeypatch.setenv("SONNET_JAX_DNNL_ROOT", str(root))
    monkeypatch.setenv("SONNET_JAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CXX", str(_logging_compiler(tmp_path / "cxx", log)))
    monkeypatch.setenv(native.BUILD_JOBS_ENV, str(jobs))
    native.build(force=True)
    rows = [ln.split() for ln in log.read_text().splitlines()]
    spans = {}
    for kind, what, t in rows:
        spans.setdefault(what, {})[kind] = float(t)
    units = sorted(str(u) for u in native.UNITS)
    assert sorted(w for w in spans if w != "link") == units and "link" in spans
    compiles = sorted((v["start"], v["end"]) for w, v in spans.items() if w != "link")
    overlaps = sum(b[0] < a[1] for a, b in zip(compiles, compiles[1:]))
    assert (overlaps > 0) == (jobs > 1), compiles
    assert spans["link"]["start"] >= max(e for _, e in compiles)


def test_a_bad_build_jobs_setting_is_refused(tmp_path, monkeypatch):
    """A bad SONNET_JAX_BUILD_JOBS fails the build with its name before any file is made in the cache."""
    monkeypatch.setenv("SONNET_JAX_CACHE", str(tmp_path / "cache"))
    for bad in ("0", "-1", "two"):
        monkeypatch.setenv(native.BUILD_JOBS_ENV, bad)
        with pytest.raises(ValueError, match="SONNET_JAX_BUILD_JOBS must be a positive integer"):
            native.build(force=True)
    assert not (tmp_path / "cache").exists()
    monkeypatch.setenv(native.BUILD_JOBS_ENV, "3")
    assert native.build_jobs() == 3


def test_an_unwritable_cache_falls_back_with_one_message(tmp_path, monkeypatch, capsys):
    """ensure_built (every training command's first step) on a cache it cannot write: False, one line
    naming the directory and SONNET_JAX_CACHE, the pure-XLA convs (no traceback)."""
    root = _fake_dnnl(tmp_path / "dnnl")
    monkeypatch.setenv("SONNET_JAX_DNNL_ROOT", str(root))
    monkeypatch.setenv("CXX", str(_fake_compiler(tmp_path / "cxx", copy_from=tmp_path / "nothing")))
    monkeypatch.delenv("SONNET_JAX_ONEDNN", raising=False)
    (tmp_path / "file").write_text("")
    places = [tmp_path / "file" / "cache"]  # a cache path under a regular file: no directory can be made
    if os.geteuid() != 0:  # root writes into read-only directories
        (tmp_path / "ro").mkdir(mode=0o555)
        places.append(tmp_path / "ro")
    for place in places:
        monkeypatch.setenv("SONNET_JAX_CACHE", str(place))
        monkeypatch.setattr(native, "_state", {})
        assert native.ensure_built() is False
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "cannot be written" in err[0] and "SONNET_JAX_CACHE" in err[0], err
        assert str(place) in err[0] and "cannot be written" in native.unavailable_reason()
        assert conv.resolve_impl("auto", (3, 3, 64, 64)) != "onednn"


# ----------------------------------------------------------------- the kernel gradient as GEMMs
WGRAD_CASES = [  # B, H, W, Cin, Cout, k, stride, padding, dilation: every stride-1 shape class the models use
    (2, 18, 173, 16, 16, 3, 1, "same", 1),  # the paper window's odd width, 16 channels
    (3, 9, 11, 3, 5, 3, 1, "same", 1),
    (2, 10, 7, 1, 8, 3, 1, "same", 1),  # the SoNNET's 1-channel first conv
    (2, 9, 11, 16, 16, 3, 1, "valid", 1),
    (2, 6, 5, 4, 6, 1, 1, "valid", 1),  # 1x1
    (2, 7, 6, 3, 2, (3, 1), 1, "valid", 1),  # the TCN's temporal kernel
    (2, 23, 9, 4, 3, 3, 1, "same", 1),  # more output rows than one band (8), the last one short
]


@needs_onednn
@pytest.mark.parametrize("case", WGRAD_CASES)
def test_gemm_kernel_gradient_matches_lax(case, monkeypatch):
    """SONNET_JAX_ONEDNN_WGRAD=gemm computes every stride-1 kernel gradient by the GEMMs (the call
    counter moves), =conv by oneDNN's convolution (it does not); both equal lax's gradient."""
    x, k = _arrays(case)
    g0 = jax.grad(_loss("lax", case), (0, 1))(x, k)
    f = jax.jit(jax.grad(_loss("onednn", case), (0, 1)))
    for mode, moves in (("gemm", 1), ("conv", 0)):
        monkeypatch.setenv(onednn.WGRAD_ENV, mode)
        n0 = onednn.wgrad_gemm_calls()
        g1 = f(x, k)
        jax.block_until_ready(g1)
        assert onednn.wgrad_gemm_calls() - n0 == moves, mode
        for a, b in zip(g1, g0):  # fp32 sums over every pixel: the tolerance scales with the largest entry
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(np.abs(b).max()))


@needs_onednn
def test_gemm_kernel_gradient_under_vmap_and_where_it_does_not_fit(monkeypatch):
    """Per-fold weights: one GEMM kernel gradient per fold; strided convs take the GEMMs too
    (tests/test_strided_gemm.py), dilated convs keep oneDNN's convolution even when they are asked for."""
    monkeypatch.setenv(onednn.WGRAD_ENV, "gemm")
    case = WGRAD_CASES[1]
    x, k = _arrays(case)
    X, K = jnp.stack([x, 2 * x, x - 1]), jnp.stack([k, 0.5 * k, -k])
    want = jax.vmap(jax.grad(_loss("lax", case), (0, 1)))(X, K)
    n0 = onednn.wgrad_gemm_calls()
    got = jax.block_until_ready(jax.jit(jax.vmap(jax.grad(_loss("onednn", case), (0, 1))))(X, K))
    assert onednn.wgrad_gemm_calls() - n0 == 3
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
    for case, moves in ((CASES[1], 1), (CASES[4], 0)):  # stride 2, dilation 2
        x, k = _arrays(case)
        n0 = onednn.wgrad_gemm_calls()
        jax.block_until_ready(jax.jit(jax.grad(_loss("onednn", case), (0, 1)))(x, k))
        assert onednn.wgrad_gemm_calls() - n0 == moves, case


@needs_onednn
def test_auto_kernel_gradient_follows_onednns_kernel_choice(monkeypatch):
    """auto: GEMMs for wide stride-1 convs exactly where oneDNN's backward-weights convolution is not a
    brgemm kernel (what `sonnet-jax env` reports); narrow convs keep oneDNN's."""
    monkeypatch.delenv(onednn.WGRAD_ENV, raising=False)
    case = WGRAD_CASES[0]
    gemm, impl = onednn.wgrad_plan(case[1:3], 16, 16, batch=case[0])
    assert impl and gemm == ("brg" not in impl)
    x, k = _arrays(case)
    n0 = onednn.wgrad_gemm_calls()
    jax.block_until_ready(jax.jit(jax.grad(_loss("onednn", case), (0, 1)))(x, k))
    assert onednn.wgrad_gemm_calls() - n0 == int(gemm)
    assert onednn.wgrad_plan((10, 7), 1, 8)[0] is False  # the 1-channel first conv
    monkeypatch.setenv(onednn.WGRAD_ENV, "fast")
    with pytest.raises(ValueError, match="SONNET_JAX_ONEDNN_WGRAD='fast'"):
        jax.grad(_loss("onednn", case), (0, 1))(x, k)


@pytest.mark.slow
def test_a_failed_build_is_said_once_and_not_retried_by_every_command(tmp_path):
    """A build that fails: the command that falls back says so in one line on stderr (however often it
    asks), the next command does not run the compiler again but says the same, and `env --build`
    tries again."""
    root = _fake_dnnl(tmp_path / "dnnl")
    log = tmp_path / "cxx.log"
    cxx = _sh_compiler(
        tmp_path / "cxx", f'echo build >> "{log}"; echo "fake-cxx: error: no space for the test" >&2; exit 3\n'
    )
    env = _cache_env(tmp_path, SONNET_JAX_DNNL_ROOT=str(root), CXX=str(cxx))
    code = "from sonnet_jax.ops import native; print(native.ensure_built(), native.ensure_built())"
    runs = []  # the compiler's runs so far (a build runs it once per unit it starts, some at once)
    for _ in (1, 2):
        r = _python(code, env)
        assert r.returncode == 0 and r.stdout.split() == ["False", "False"], r.stderr[-2000:]
        said = [x for x in r.stderr.splitlines() if "did not build" in x]
        assert len(said) == 1 and "status 3" in said[0] and "pure-XLA" in said[0], r.stderr
        runs.append(log.read_text().count("build"))
    assert runs[0] >= 1 and runs[1] == runs[0]  # the second command compiled nothing
    r = subprocess.run(
        [sys.executable, "-m", "sonnet_jax.cli", "env", "--build"], env=env, capture_output=True, text=True
    )
    assert log.read_text().count("build") > runs[1], r.stderr[-2000:]
