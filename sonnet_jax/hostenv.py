"""Process-level settings of the host that change training speed, and a report of them.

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


def _winograd_lines(conv) -> list[str]:
    """What "auto" picks for the paper-shape wide 3x3 convs and why, and this machine's calibrations."""
    from sonnet_jax.ops import onednn, winograd

    ok, why = onednn.winograd_native_support()
    out = [
        f"native Winograd F(4x4, 3x3) convolution (conv_impl 'winograd_native'): {'runs' if ok else 'refused'} ({why})"
    ]
    for c in (64, 32):  # the SoNNET's full-resolution convs at w = 2 and w = 1 (T = 90, F = 173)
        shape = (1, 90, 173, c)
        with winograd.no_calibration():  # describing what "auto" picks measures nothing
            name = conv.resolve_impl("auto", (3, 3, c, c), 1, x_shape=shape)
            _, why = conv.auto_choice((3, 3, c, c), 1, "float32", shape)
        out.append(f"conv_impl 'auto' for 3x3 stride-1 convs at 90x173, {c}->{c}: {name} ({why})")
    recs = winograd.load_calibration()
    if recs:
        out.append(f"conv calibrations of this machine ({winograd.calibration_path()}):")
        for key, rec in sorted(recs.items()):
            t = ", ".join(f"{k} {v:.3f} s" for k, v in rec.get("times", {}).items())
            out.append(f"  {key} -> {rec.get('choice')} ({t} fwd+bwd at B={rec.get('batch')}, {rec.get('when')})")
    return out


def describe() -> str:
    """What this process runs on and with: for bug reports and benchmark notes (``sonnet-jax env``)."""
    import jax

    from sonnet_jax.ops import conv, onednn

    lines = [
        f"python {sys.version.split()[0]} ({sys.executable})",
        f"platform {platform.platform()}",
        cpu_line(),
        f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}",
    ]
    if onednn.available():
        lines.append(f"oneDNN convolution: available (oneDNN {onednn.version()}, {onednn.library_path()})")
        try:
            pk = onednn.fma_peak(0.3)
            lines.append(f"fp32 FMA peak, measured: {pk['gflops']:.0f} GFLOP/s ({pk['isa']} x {pk['threads']} threads)")
        except RuntimeError as e:
            lines.append(f"fp32 FMA peak: not measured ({e})")
        for c in (64, 32):
            gemm, impl = onednn.wgrad_plan((90, 173), c, c)
            lines.append(
                f"oneDNN kernel gradient, 90 x 173 x {c} 3x3 conv: "
                + (f"GEMMs (oneDNN's backward-weights convolution here is {impl})" if gemm else f"oneDNN {impl}")
                + f" [{onednn.WGRAD_ENV}={os.environ.get(onednn.WGRAD_ENV, 'auto')}]"
            )
    else:
        lines.append(f"oneDNN convolution: unavailable ({onednn.unavailable_reason()})")
    native, why = onednn.native_bf16()
    lines.append(f"bfloat16 convolutions (exec.conv_precision=bfloat16): {'native' if native else 'refused'} ({why})")
    lines.append(
        f"conv_impl 'auto' resolves to: {conv.resolve_impl('auto', (3, 3, 64, 64))} "
        f"(wide 3x3), {conv.resolve_impl('auto', (3, 3, 4, 4))} (narrow), where no calibration applies"
    )
    lines.extend(_winograd_lines(conv))
    lines.append(f"transparent huge pages: {thp_mode()}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}")
    return "\n".join(lines)
