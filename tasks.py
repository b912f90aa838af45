#!/usr/bin/env python3
"""Bootstrap with nothing but Python 3.11+: creates .venv, installs the project, runs a task.

    python3 tasks.py demo     # install, then the main job: quick LOSO on synthetic HHCD, Table 2
    python3 tasks.py test     # install with the test extras (Keras/keras-tcn parity, Ray), run pytest
                              # (every task also tries the optional [onednn] extra: fast CPU convolutions)
    python3 tasks.py bench    # install, run the CI-size benchmark suite (writes benchmarks/report.md)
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
EXTRAS = {"demo": "", "test": "[test,keras,ray]", "bench": "[test,keras]"}
# Installed after the task's extras, in its own pip call: oneDNN only speeds the convolutions up
# (docs/models.md), so an index without the wheels leaves a working install on XLA's own convs.
OPTIONAL = "[onednn]"


def _bin(name: str) -> Path:
    return VENV / ("Scripts" if os.name == "nt" else "bin") / name


def install(extras: str) -> None:
    if sys.version_info < (3, 11):
        sys.exit(f"sonnet-jax needs Python >= 3.11 (this is {sys.version.split()[0]})")
    if not _bin("python").exists():
        print(f"[tasks] creating {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    stamp = VENV / f".installed{extras}"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        return
    py = str(_bin("python"))
    subprocess.check_call([py, "-m", "pip", "install", "-q", "--upgrade", "pip"])
    subprocess.check_call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}{extras}"])
    if subprocess.call([py, "-m", "pip", "install", "-q", "-e", f"{ROOT}{OPTIONAL}"]) != 0:
        print(f"[tasks] could not install the optional {OPTIONAL} extra: convolutions run on XLA's own "
              "kernels (slower on CPU; `sonnet-jax env` shows what is used)", flush=True)
    stamp.write_text(digest)


def main() -> int:
    task = sys.argv[1] if len(sys.argv) > 1 else "demo"
    rest = sys.argv[2:]
    if task not in EXTRAS:
        sys.exit(f"unknown task {task!r}; choose from {sorted(EXTRAS)}")
    install(EXTRAS[task])
    os.chdir(ROOT)
    if task == "demo":
        cmd = [str(_bin("sonnet-jax")), "demo", "--preset", "quick", *rest]
    elif task == "test":
        cmd = [str(_bin("python")), "-m", "pytest", "-q", *rest]
    else:
        cmd = [str(_bin("python")), "-m", "benchmarks", "run", "--size", "ci", *rest]
    return subprocess.call(cmd)


if __name__ == "__main__":
    sys.exit(main())
