#!/usr/bin/env python3
"""Bootstrap with nothing but Python 3.11+: creates .venv, installs the project, runs a task.

    python3 tasks.py demo               # install, then the main job: quick LOSO on synthetic HHCD, Table 2
    python3 tasks.py test [PYTEST ARGS] # install with the test extras, run pytest (every test; one worker per core)
    python3 tasks.py test -m "not slow" # the fast subset (the inner loop)
    python3 tasks.py lint               # ruff check and ruff format --check
    python3 tasks.py bench              # install, run the CI-size benchmark suite (writes benchmarks/report.md)

Every task also tries the optional extras (in their own pip calls, so that an index without them
leaves a working install): [onednn] (fast CPU convolutions, built once with g++) and, for tests and
benchmarks, [onnx] (the ONNX export and ONNX Runtime backend).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("SONNET_JAX_VENV", ROOT / ".venv"))
EXTRAS = {"demo": "", "test": "[test,keras,ray]", "bench": "[test,keras]", "lint": "[lint]"}
OPTIONAL = {"demo": ("[onednn]",), "test": ("[onednn]", "[onnx]"), "bench": ("[onednn]", "[onnx]"), "lint": ()}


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
    """pytest-xdist options: one worker per core, at most 4 (each holds JAX and TensorFlow), whole
    test files per worker (their module fixtures are built once); none when the arguments choose
    (``-n``, ``-p no:xdist``) or there is one core."""
    if any(a.startswith(("-n", "--numprocesses")) or a == "no:xdist" for a in rest):
        return []
    n = min(os.cpu_count() or 1, 4)
    return ["-n", str(n), "--dist", "loadfile"] if n > 1 else []


def main() -> int:
    task = sys.argv[1] if len(sys.argv) > 1 else "demo"
    rest = sys.argv[2:]
    if task not in EXTRAS:
        sys.exit(f"unknown task {task!r}; choose from {sorted(EXTRAS)}")
    install(task)
    os.chdir(ROOT)
    if task == "demo":
        return subprocess.call([str(_bin("sonnet-jax")), "demo", "--preset", "quick", *rest])
    if task == "test":
        return subprocess.call([str(_bin("python")), "-m", "pytest", "-q", *_workers(rest), *rest])
    if task == "lint":
        ruff = str(_bin("ruff"))
        rc = subprocess.call([ruff, "check", *(rest or ["."])])
        return rc or subprocess.call([ruff, "format", "--check", *(rest or ["."])])
    return subprocess.call([str(_bin("python")), "-m", "benchmarks", "run", "--size", "ci", *rest])


if __name__ == "__main__":
    sys.exit(main())
