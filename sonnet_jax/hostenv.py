"""Facts of the host CPU (cpuinfo, vector ISA flags) and the process-level settings that change
training speed (transparent huge pages for malloc). A leaf: no JAX, nothing of the package;
``sonnet-jax env`` (sonnet_jax/cli/env.py) reports them.

XLA CPU allocates a step's buffers afresh on every execution, and glibc hands large blocks back
to the kernel when they are freed, so every paper-size training step touches its whole working
set as new 4 KiB pages (``git log -- docs/history.md`` has the page-fault counts measured at paper size).
glibc >= 2.35 can back malloc with transparent huge pages
(``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``), which removes most of those faults; glibc reads the
tunable once, at process start, so the ``sonnet-jax`` command re-executes itself once with it
set (:func:`reexec_with_hugepages`). ``SONNET_JAX_HUGEPAGES=0`` turns that off; nothing happens
off Linux/glibc, when the kernel's THP mode is ``never``, or when the tunable is already set.
"""

from __future__ import annotations

import os
import platform
import sys

from sonnet_jax.allocenv import with_keep

HUGETLB = "glibc.malloc.hugetlb=1"
THP_PATH = "/sys/kernel/mm/transparent_hugepage/enabled"


CPUINFO = "/proc/cpuinfo"
VECTOR_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")  # what changes the conv kernels


def cpuinfo_fields(path: str = CPUINFO) -> dict | None:
    """The first processor's fields of ``/proc/cpuinfo`` ({"model name": ..., "flags": ...}), None
    where it cannot be read (not Linux)."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    out = {}
    for line in text.split("\n\n", 1)[0].splitlines():
        key, sep, val = line.partition(":")
        if sep:
            out.setdefault(key.strip(), val.strip())
    return out


def cpu_flags(path: str = CPUINFO) -> set[str] | None:
    fields = cpuinfo_fields(path)
    return None if fields is None else set(fields.get("flags", "").split())


def cpu_name(path: str = CPUINFO) -> str:
    """The CPU's model name ("AMD EPYC", "Intel(R) Xeon(R) ..."), or the platform's processor string."""
    return _name(cpuinfo_fields(path) or {})


def _name(fields: dict) -> str:
    return fields.get("model name") or platform.processor() or platform.machine()


def cpu_line(path: str = CPUINFO) -> str:
    """The CPU named for a benchmark note: model name, family/model and the vector ISAs it reports."""
    fields = cpuinfo_fields(path)
    if fields is None:
        return f"cpu {_name({})} (no {path})"
    have = set(fields.get("flags", "").split())
    isas = ", ".join(f for f in VECTOR_FLAGS if f in have) or "none of " + ", ".join(VECTOR_FLAGS)
    fam = f"family {fields.get('cpu family', '?')} model {fields.get('model', '?')}"
    return f"cpu {_name(fields)} ({fam}; {isas}), {os.cpu_count()} cpus"


def thp_mode(path: str = THP_PATH) -> str | None:
    """The kernel's transparent-huge-page mode ("always", "madvise", "never"), None if unknown."""
    try:
        with open(path) as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def _glibc_at_least(major: int, minor: int) -> bool:
    lib, ver = platform.libc_ver()
    if lib != "glibc":
        return False
    try:
        got = tuple(int(v) for v in ver.split(".")[:2])
    except ValueError:
        return False
    return got >= (major, minor)


def hugepage_env(environ=None, thp: str | None = None, glibc_ok: bool | None = None) -> dict | None:
    """The environment to re-execute with, or None when the tunable should not (or need not) be set."""
    env = dict(os.environ if environ is None else environ)
    if env.get("SONNET_JAX_HUGEPAGES", "1").lower() in ("0", "false", "no", "off"):
        return None
    tunables = env.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return None
    if sys.platform != "linux" or not (_glibc_at_least(2, 35) if glibc_ok is None else glibc_ok):
        return None
    if (thp_mode() if thp is None else thp) not in ("always", "madvise"):
        return None
    env["GLIBC_TUNABLES"] = with_keep(f"{tunables}:{HUGETLB}" if tunables else HUGETLB, env)  # allocenv.py
    env["SONNET_JAX_HUGEPAGES"] = "0"  # never twice, whatever the child does with GLIBC_TUNABLES
    return env


def reexec_with_hugepages(module: str, argv: list[str]) -> None:
    """Replace this process by ``python -m module argv...`` with the tunable set (returns if not applicable)."""
    env = hugepage_env()
    if env is None or not sys.executable:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable, "-m", module, *argv], env)
    except OSError:  # cannot re-execute (odd embedding): run on without huge pages
        return
