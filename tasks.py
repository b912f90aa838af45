#!/usr/bin/env python3
"""Bootstrap with nothing but Python 3.11+: creates .venv, installs the project, runs a task.

    python3 tasks.py demo               # install, then the main job: quick LOSO on synthetic HHCD, Table 2
    python3 tasks.py test [PYTEST ARGS] # install with the test extras, run pytest (every test; one worker per core)
    python3 tasks.py test -m "not slow" # the fast subset (the inner loop)
    python3 tasks.py test-prod          # the production-compile subset, at XLA's default optimisation level
    python3 tasks.py lint               # ruff check, the private-import check, ruff format --check
    python3 tasks.py bench              # install, run the CI-size benchmark suite (writes benchmarks/report.md)

Every task also tries the optional extras (in their own pip calls, so that an index without them
leaves a working install): [onednn] (fast CPU convolutions, built once with g++) and, for tests and
benchmarks, [onnx] (the ONNX export and ONNX Runtime backend).
"""

from __future__ import annotations

import ast
import fnmatch
import hashlib
import os
import subprocess
import sys
import tomllib
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("SONNET_JAX_VENV", ROOT / ".venv"))
EXTRAS = {"demo": "", "test": "[test,keras,ray]", "bench": "[test,keras]", "lint": "[lint]"}
OPTIONAL = {"demo": ("[onednn]",), "test": ("[onednn]", "[onnx]"), "bench": ("[onednn]", "[onnx]"), "lint": ()}


# `tasks.py test-prod`: every other test compiles with XLA's backend (LLVM) optimisation off
# (tests/conftest.py); these compile at XLA's default level, the code users run: the native, oneDNN and
# Winograd parity tests, one batched-vs-sequential trainer oracle, one resume test, and the check that
# the code XLA emits for them is optimised. 94 s in one process on the 2-core box (README).
PROD_TESTS = (
    "tests/test_ci_guard.py::test_the_tests_compile_at_the_level_asked",
    "tests/test_onednn.py::test_onednn_matches_lax_forward_and_gradients",
    "tests/test_winograd.py::test_native_matches_lax_forward_and_both_gradients",
    "tests/test_winograd.py::test_native_every_tile_matches_lax",
    "tests/test_winograd.py::test_every_model_conv_matches_lax",
    "tests/test_trainer.py::test_vmap_equals_sequential[False]",
    "tests/test_resume.py::test_same_exec_resume_is_byte_equal",
)
# the flags tests/conftest.py sets for the suite's compiles (an optimisation level, the loop emitters)
TEST_COMPILE_FLAGS = ("--xla_backend_optimization_level", "--xla_cpu_use_fusion_emitters")


def prod_env(environ=None) -> dict:
    """The environment of `test-prod`: SONNET_JAX_TESTS_XLA_OPT=default (tests/conftest.py then keeps
    XLA's defaults) and none of the caller's TEST_COMPILE_FLAGS in XLA_FLAGS."""
    env = dict(os.environ if environ is None else environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(TEST_COMPILE_FLAGS)]
    env["XLA_FLAGS"] = " ".join(flags)
    env["SONNET_JAX_TESTS_XLA_OPT"] = "default"
    return env


def _bin(name: str) -> Path:
    return VENV / ("Scripts" if os.name == "nt" else "bin") / name


def install(task: str) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"sonnet-jax needs Python >= 3.11 (this is {sys.version.split()[0]})")
    if not _bin("python").exists():
        print(f"[tasks] creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    extras = EXTRAS[task]
    stamp = VENV / f".installed-{task}"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        if "[onednn]" in OPTIONAL[task]:  # a changed C++ source (or a damaged cached library) builds anew
            build_onednn()
        return
    py = str(_bin("python"))
    subprocess.check_call([py, "-m", "pip", "install", "-q", "--upgrade", "pip"])
    subprocess.check_call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}{extras}"])
    for opt in OPTIONAL[task]:
        if subprocess.call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}{opt}"]) != 0:
            print(
                f"[tasks] could not install the optional {opt} extra; the rest works without it "
                "(`sonnet-jax env` shows what is used)",
                flush=True,
            )
    if "[onednn]" in OPTIONAL[task]:  # build the oneDNN convolutions once (cached)
        build_onednn()
    stamp.write_text(digest)


def build_onednn() -> bool:
    """`sonnet-jax env --build`, quiet when it works; when it does not, its whole output is shown
    (the compiler's errors, what is missing), and the pure-XLA convolutions are used."""
    r = subprocess.run([str(_bin("sonnet-jax")), "env", "--build"], capture_output=True, text=True)
    if r.returncode == 0 and "oneDNN convolution: built and loaded" in r.stderr:
        return True
    print(
        f"[tasks] the oneDNN convolutions could not be built (exit {r.returncode}); the pure-XLA ones are used. "
        "Output of `sonnet-jax env --build`:",
        flush=True,
    )
    print(r.stdout + r.stderr, end="", flush=True)
    return False


def _workers(rest: list[str]) -> list[str]:
    """pytest-xdist options: one worker per core, at most 4 (each holds JAX and TensorFlow; a third
    worker on 2 cores made the suite no faster and the Ray tests 5x slower), whole test files per
    worker (their module fixtures are built once) in the order tests/conftest.py gives them (the
    longest first); none when the arguments choose (``-n``, ``-p no:xdist``) or there is one core."""
    if any(a.startswith(("-n", "--numprocesses")) or a == "no:xdist" for a in rest):
        return []
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if cores < 2:
        return []
    return ["-n", str(min(cores, 4)), "--dist", "loadfile", "--no-loadscope-reorder"]


PROJECT_MODULES = ("sonnet_jax", "tests", "benchmarks")
PRIVATE_RULE = "PLC2701"  # ruff's import-private-name, whose ignores this check shares


def private_imports(paths: list[str], root: Path = ROOT) -> list[str]:
    """`from M import _name` where M is one of the project's modules (or a relative import): a private
    name used outside the module that defines it. Ruff's PLC2701 (pyproject.toml) checks imports from
    other packages but exempts those within one (sonnet_jax.sweep.results importing a private name of
    sonnet_jax.sweep.config); this check covers those. It honours ruff's per-file-ignores for
    PLC2701, its extend-exclude, and ``# noqa: PLC2701`` on the line. Paths are relative to `root`."""
    cfg = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["ruff"]
    exclude = set(cfg.get("extend-exclude", ()))
    ignored = [pat for pat, rules in cfg["lint"].get("per-file-ignores", {}).items() if PRIVATE_RULE in rules]
    files = []
    for p in map(Path, paths):
        p = p if p.is_absolute() else root / p
        files += [p] if p.is_file() else sorted(p.rglob("*.py"))
    found = []
    for f in files:
        rel = f.resolve().relative_to(root.resolve()).as_posix()
        if any(part in exclude or part.startswith(".") for part in Path(rel).parts[:-1]):
            continue
        if any(fnmatch.fnmatch(rel, pat) for pat in ignored):
            continue
        text = f.read_text(encoding="utf-8")
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text, rel)):
            if not isinstance(node, ast.ImportFrom):
                continue
            if node.level == 0 and (node.module or "").split(".")[0] not in PROJECT_MODULES:
                continue
            for a in node.names:
                name = a.name
                if not name.startswith("_") or (name.startswith("__") and name.endswith("__")):
                    continue
                line = lines[a.lineno - 1]
                if "# noqa" in line and PRIVATE_RULE in line.split("# noqa", 1)[1]:
                    continue
                src = "." * node.level + (node.module or "")
                found.append(f"{rel}:{a.lineno}:{a.col_offset + 1}: private name `{name}` imported from `{src}`")
    return found


def main() -> int:
    task = sys.argv[1] if len(sys.argv) > 1 else "demo"
    rest = sys.argv[2:]
    if task not in EXTRAS and task != "test-prod":
        sys.exit(f"unknown task {task!r}; choose from {sorted([*EXTRAS, 'test-prod'])}")
    install("test" if task == "test-prod" else task)
    os.chdir(ROOT)
    if task == "test-prod":
        cmd = [str(_bin("python")), "-m", "pytest", "-q", *_workers(rest), *PROD_TESTS, *rest]
        return subprocess.call(cmd, env=prod_env())
    if task == "demo":
        return subprocess.call([str(_bin("sonnet-jax")), "demo", "--preset", "quick", *rest])
    if task == "test":
        return subprocess.call([str(_bin("python")), "-m", "pytest", "-q", *_workers(rest), *rest])
    if task == "lint":
        ruff = str(_bin("ruff"))
        rc = subprocess.call([ruff, "check", *(rest or ["."])])
        private = private_imports(rest or ["."])
        for msg in private:
            print(msg)
        if private:
            print(f"[tasks] {len(private)} private name(s) imported across modules: make them public or move them")
            rc = rc or 1
        return rc or subprocess.call([ruff, "format", "--check", *(rest or ["."])])
    return subprocess.call([str(_bin("python")), "-m", "benchmarks", "run", "--size", "ci", *rest])


if __name__ == "__main__":
    sys.exit(main())
