"""The CI guard of tests/conftest.py: with CI=true a skip of an ONNX, oneDNN, Keras or Ray test fails
the run with its reason; other skips, and every skip without CI, stay skips. And tasks.py shows the
oneDNN build's output when the build fails."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import stat
import sys
from pathlib import Path

import pytest

pytest_plugins = ("pytester",)

ROOT = Path(__file__).resolve().parents[1]

TESTS = {
    "test_runtime_skips.py": """
import pytest

def test_passes():
    pass

def test_onednn_missing():
    pytest.skip("oneDNN conv unavailable: no C++ compiler")

@pytest.mark.skipif(True, reason="could not import 'onnxruntime': No module named 'onnxruntime'")
def test_onnx_missing():
    pass

def test_keras_missing():
    pytest.importorskip("keras_not_installed_here", reason="keras is not installed")

def test_bf16_cpu():
    pytest.skip("bf16 needs oneDNN and a CPU with native bf16 (no avx512_bf16 flag)")

def test_other_skip():
    pytest.skip("needs a GPU")
""",
    "test_module_skip.py": """
import pytest
pytest.skip("could not import 'ray': No module named 'ray'", allow_module_level=True)

def test_never_runs():
    pass
""",
}


def _run(pytester, monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    pytester.makepyfile(**{k[:-3]: v for k, v in TESTS.items()})
    return pytester.runpytest("-p", "tests.conftest", "-p", "no:cacheprovider", "-p", "no:xdist", "-rfEs")


@pytest.mark.parametrize("ci", ["true", "1"])
def test_ci_turns_required_skips_into_failures(pytester, monkeypatch, ci):
    r = _run(pytester, monkeypatch, ci)
    assert r.ret == pytest.ExitCode.TESTS_FAILED
    # a skip in the test body fails it; a skipif mark (setup) errors it; bf16-on-this-CPU, the GPU
    # skip and the module's own SKIPPED line stay skips (the module fails the session below)
    r.assert_outcomes(passed=1, failed=2, errors=1, skipped=3)
    out = r.stdout.str()
    for kind, name, reason in (
        ("FAILED", "test_onednn_missing", "oneDNN conv unavailable: no C++ compiler"),
        ("ERROR", "test_onnx_missing", "could not import 'onnxruntime'"),
        ("FAILED", "test_keras_missing", "keras is not installed"),
    ):
        assert f"{kind} test_runtime_skips.py::{name} - CI=true: skipped ({reason}" in out
    assert "FAILED test_module_skip.py - CI=true: skipped (could not import 'ray'" in out
    assert "needs a GPU" in out and "native bf16" in out


@pytest.mark.parametrize("ci", [None, "", "false"])
def test_without_ci_skips_stay_skips(pytester, monkeypatch, ci):
    r = _run(pytester, monkeypatch, ci)
    assert r.ret == pytest.ExitCode.OK
    r.assert_outcomes(passed=1, skipped=6)
    assert "CI=true" not in r.stdout.str()


def test_module_skip_alone_fails_the_session_under_ci(pytester, monkeypatch):
    monkeypatch.setenv("CI", "true")
    pytester.makepyfile(test_only=TESTS["test_module_skip.py"])
    r = pytester.runpytest("-p", "tests.conftest", "-p", "no:cacheprovider", "-p", "no:xdist")
    assert r.ret == pytest.ExitCode.TESTS_FAILED
    assert "FAILED test_only.py - CI=true: skipped (could not import 'ray'" in r.stdout.str()


def test_the_longest_test_files_are_collected_first():
    """tests/conftest.py orders the collected items by FILE_SECONDS (xdist then hands the files out
    in that order); unnamed files keep their order after the named ones, and so do the items of a file."""
    from types import SimpleNamespace

    from tests.conftest import FILE_SECONDS, pytest_collection_modifyitems

    longest, second = sorted(FILE_SECONDS, key=FILE_SECONDS.get, reverse=True)[:2]
    files = ["test_aaa.py", second, "test_zzz.py", longest]
    items = [SimpleNamespace(path=Path("tests", f), nodeid=f"tests/{f}::test_{i}") for f in files for i in (1, 2)]
    pytest_collection_modifyitems(None, None, items)
    want = [longest, second, *files[::2]]
    assert [it.nodeid for it in items] == [f"tests/{f}::test_{i}" for f in want for i in (1, 2)]


def _tasks(monkeypatch, tmp_path, stdout, stderr, rc):
    """tasks.py with a venv whose `sonnet-jax` prints the given build output."""
    spec = importlib.util.spec_from_file_location("tasks_under_test", ROOT / "tasks.py")
    tasks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tasks)
    bindir = tmp_path / "venv" / ("Scripts" if os.name == "nt" else "bin")
    bindir.mkdir(parents=True)
    exe = bindir / "sonnet-jax"
    exe.write_text(
        f"#!{sys.executable}\nimport sys\nprint({stdout!r})\nprint({stderr!r}, file=sys.stderr)\nsys.exit({rc})\n"
    )
    exe.chmod(exe.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setattr(tasks, "VENV", tmp_path / "venv")
    return tasks


@pytest.mark.skipif(os.name == "nt", reason="a POSIX script stands in for the venv's sonnet-jax")
def test_tasks_shows_the_onednn_build_output_when_it_fails(monkeypatch, tmp_path, capsys):
    tasks = _tasks(
        monkeypatch,
        tmp_path,
        "compiling _onednn_conv.cc: error: dnnl.hpp: No such file",
        "oneDNN convolution: not available: oneDNN headers/library not found",
        0,
    )
    assert tasks.build_onednn() is False
    out = capsys.readouterr().out
    assert "could not be built" in out and "dnnl.hpp: No such file" in out and "headers/library not found" in out


@pytest.mark.skipif(os.name == "nt", reason="a POSIX script stands in for the venv's sonnet-jax")
def test_tasks_is_quiet_when_the_onednn_build_works(monkeypatch, tmp_path, capsys):
    tasks = _tasks(monkeypatch, tmp_path, "jax backend: cpu", "oneDNN convolution: built and loaded", 0)
    assert tasks.build_onednn() is True
    assert capsys.readouterr().out == ""


@pytest.mark.skipif(os.name == "nt", reason="a POSIX script stands in for the venv's sonnet-jax")
def test_tasks_builds_the_library_on_an_installed_venv_too(monkeypatch, tmp_path, capsys):
    """An install whose stamp is current still runs `env --build` (a no-op when the cached library is
    intact): a changed C++ source gets a library of its own hash before the tests look for it."""
    tasks = _tasks(monkeypatch, tmp_path, "", "oneDNN convolution: built and loaded", 0)
    (tmp_path / "venv" / "bin" / "python").write_text("")
    digest = hashlib.sha256((tasks.ROOT / "pyproject.toml").read_bytes()).hexdigest()
    for task in ("test", "lint"):
        (tmp_path / "venv" / f".installed-{task}").write_text(digest)
    built = []
    monkeypatch.setattr(tasks, "build_onednn", lambda: built.append(1) or True)
    monkeypatch.setattr(tasks.subprocess, "check_call", lambda *a, **k: pytest.fail("reinstalled"))
    tasks.install("test")
    tasks.install("lint")  # no [onednn] extra: nothing to build
    assert built == [1]


def test_the_suites_own_skip_reasons_are_guarded(monkeypatch):
    """The reasons the real optional-part tests skip with (their marks, pytest.importorskip's text)
    are the ones the guard turns into failures; the CPU-dependent bf16 reason is not."""
    from types import SimpleNamespace

    from tests.conftest import required_skip
    from tests.marks import needs_native_bf16, needs_onednn

    def rep(reason):
        return SimpleNamespace(skipped=True, longrepr=("f.py", 1, f"Skipped: {reason}"))

    with pytest.raises(pytest.skip.Exception) as e:
        pytest.importorskip("sonnet_jax_no_such_module")
    missing = str(e.value)  # "could not import 'sonnet_jax_no_such_module': No module named ..."
    reasons = [needs_onednn.kwargs["reason"], "oneDNN conv unavailable"]  # test_onednn, test_models
    # the modules test_onnx, test_parity_keras, test_benchmarks and test_sweep import or skip
    reasons += [missing.replace("sonnet_jax_no_such_module", m) for m in ("onnxruntime", "jax2onnx", "onnx")]
    reasons += [missing.replace("sonnet_jax_no_such_module", m) for m in ("keras", "tcn", "ray")]
    monkeypatch.setenv("CI", "true")
    for r in reasons:
        assert required_skip(rep(r)) == r, r
    assert required_skip(rep(needs_native_bf16.kwargs["reason"])) is None
    monkeypatch.delenv("CI")
    assert all(required_skip(rep(r)) is None for r in reasons)


@pytest.mark.slow
def test_lint_refuses_private_names_imported_across_modules(tmp_path):
    """`tasks.py lint`'s check: `from M import _name` of a project module (absolute or relative) is
    reported, with the line; dunders, other packages' names, `# noqa: PLC2701`, per-file-ignores for
    PLC2701 and ruff's extend-exclude are not. The project itself passes it."""
    spec = importlib.util.spec_from_file_location("tasks_under_test", ROOT / "tasks.py")
    tasks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tasks)
    assert tasks.private_imports(["."]) == []
    (tmp_path / "pyproject.toml").write_text(
        '[tool.ruff]\nextend-exclude = ["build"]\n[tool.ruff.lint.per-file-ignores]\n'
        '"sonnet_jax/old.py" = ["PLC2701"]\n"sonnet_jax/other.py" = ["E402"]\n'
    )
    pkg = tmp_path / "sonnet_jax"
    (pkg / "sub").mkdir(parents=True)
    (tmp_path / "build").mkdir()
    body = "from sonnet_jax.b import _x, y\n"
    (pkg / "old.py").write_text(body)
    (tmp_path / "build" / "gen.py").write_text(body)
    (pkg / "other.py").write_text(
        "from __future__ import annotations\n"
        "from numpy import _globals\n"
        "from sonnet_jax import __version__\n"
        "from sonnet_jax.b import _q  # noqa: PLC2701 (until b.py makes it public)\n"
        "from sonnet_jax.b import _r  # noqa: E501\n"
        "from tests.helpers import (\n    public,\n    _helper,\n)\n"
    )
    (pkg / "sub" / "c.py").write_text("def f():\n    from .d import _canon\n")
    assert tasks.private_imports(["."], root=tmp_path) == [
        "sonnet_jax/other.py:5:26: private name `_r` imported from `sonnet_jax.b`",
        "sonnet_jax/other.py:8:5: private name `_helper` imported from `tests.helpers`",
        "sonnet_jax/sub/c.py:2:20: private name `_canon` imported from `.d`",
    ]
    assert tasks.private_imports(["sonnet_jax/sub"], root=tmp_path) == [
        "sonnet_jax/sub/c.py:2:20: private name `_canon` imported from `.d`"
    ]


# ------------------------------------------------------------------ the production-compile subset


def _emits_vector_code(tmp_path, env) -> bool:
    """Whether XLA, in a process with ``env`` (and this process's XLA_FLAGS where ``env`` has none),
    emits vector instructions for an elementwise kernel: LLVM vectorises only when it optimises."""
    import subprocess

    dump = tmp_path / "xla-dump"
    env = {k: v for k, v in env.items() if k != "JAX_COMPILATION_CACHE_DIR"}  # compile, not a cache hit
    env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_dump_to={dump}".strip()
    code = "import jax, jax.numpy as jnp; jax.jit(lambda x: jnp.sin(x) * 2 + 1)(jnp.ones(4096)).block_until_ready()"
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    irs = list(dump.glob("*.ir-with-opt.ll"))
    assert irs, f"XLA dumped no optimised IR into {dump}"
    return any(re.search(r"<\d+ x float>", p.read_text()) for p in irs)


def test_the_tests_compile_at_the_level_asked(tmp_path):
    """The suite's processes compile with LLVM's optimisation off (tests/conftest.py); under
    SONNET_JAX_TESTS_XLA_OPT=default (`tasks.py test-prod`) at XLA's default level: watched in the
    code XLA emits for a process that inherits this one's environment."""
    default = os.environ.get("SONNET_JAX_TESTS_XLA_OPT") == "default"
    flags = os.environ.get("XLA_FLAGS", "")
    if ("--xla_backend_optimization_level" in flags) == default or (
        not default and "--xla_backend_optimization_level=0" not in flags
    ):
        pytest.skip("XLA_FLAGS sets an optimisation level of its own")
    assert _emits_vector_code(tmp_path, dict(os.environ)) == default


@pytest.mark.slow
def test_test_prod_runs_its_subset_at_xlas_default_level(monkeypatch, tmp_path):
    """`tasks.py test-prod` runs PROD_TESTS, every one of which names a test that exists, in an
    environment whose pytest compiles at XLA's default level (its own check, run there, passes)."""
    import ast
    import subprocess

    spec = importlib.util.spec_from_file_location("tasks_under_test", ROOT / "tasks.py")
    tasks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tasks)
    for node in tasks.PROD_TESTS:
        path, name = node.split("::")
        tree = ast.parse((ROOT / path).read_text())
        assert name.split("[")[0] in {f.name for f in tree.body if isinstance(f, ast.FunctionDef)}, node
    calls = []
    monkeypatch.setattr(tasks, "install", lambda task: None)
    monkeypatch.setattr(tasks.subprocess, "call", lambda cmd, **kw: calls.append((cmd, kw)) or 0)
    monkeypatch.setattr(sys, "argv", ["tasks.py", "test-prod"])
    monkeypatch.setenv(
        "XLA_FLAGS", "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false --xla_dump_hlo_as_text"
    )
    assert tasks.main() == 0
    ((cmd, kw),) = calls
    assert cmd[1:4] == ["-m", "pytest", "-q"] and all(t in cmd for t in tasks.PROD_TESTS)
    env = {**kw["env"], "CI": "false"}
    assert env["XLA_FLAGS"] == "--xla_dump_hlo_as_text"  # the caller's other flags are kept
    check = "tests/test_ci_guard.py::test_the_tests_compile_at_the_level_asked"
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider", check],
        env={
            k: v for k, v in env.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "SONNET_JAX_TESTS_XLA_CACHE_OWNER")
        },
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0 and "1 passed" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
