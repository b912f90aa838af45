"""The machine the suite runs on: CPU, memory, load, the process's peak RSS, the conv formulation
``exec.conv_impl="auto"`` picks here. Linux /proc where available, portable fallbacks otherwise."""

from __future__ import annotations

import os
import platform
import resource
import sys


def available_bytes() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024.0
    except OSError:
        pass
    return float("inf")


def reset_peak_rss() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux: clear_refs 5); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_bytes() -> float:
    """VmHWM (peak resident set since the last reset) or, without /proc, ru_maxrss (since start)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024.0
    except OSError:
        pass
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(r if sys.platform == "darwin" else r * 1024)


def load() -> float | None:
    """The 1-minute load average (None where the OS does not report one)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def loadavg() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def machine_info() -> dict:
    import jax

    from sonnet_jax.hostenv import cpu_line, cpu_name

    try:
        n_aff = len(os.sched_getaffinity(0))
    except AttributeError:
        n_aff = os.cpu_count()
    return {
        "platform": platform.platform(),
        "cpu": cpu_name(),
        "cpu_line": cpu_line(),
        "fma_peak": fma_peak(),
        "cpus": os.cpu_count(),
        "cpus_usable": n_aff,
        "python": sys.version.split()[0],
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "mem_total_gib": _mem_total_gib(),
        "conv_impl_auto": _conv_auto(),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        "loadavg_start": loadavg(),
    }


def fma_peak(seconds: float = 0.5, repeats: int = 3) -> dict:
    """The best of ``repeats`` sonnet_jax.ops.onednn.fma_peak measurements (a shared box's neighbours
    pull single ones down), or {"error": why} where the native library is not here."""
    from sonnet_jax.ops import native, onednn

    if not native.available():
        return {"error": f"oneDNN library unavailable: {native.unavailable_reason()}"}
    try:
        runs = [onednn.fma_peak(seconds) for _ in range(max(1, repeats))]
    except RuntimeError as e:
        return {"error": str(e)}
    return max(runs, key=lambda r: r["gflops"])


def _conv_auto() -> str:
    try:
        import jax

        from sonnet_jax.ops import native
        from sonnet_jax.ops.conv import WIDE_CHANNELS, resolve_impl

        if resolve_impl("auto") == "onednn":
            narrow = resolve_impl("auto", (3, 1, 16, 16))
            return (
                f"onednn (oneDNN {native.version()}); {narrow} for temporal k x 1 kernels with fewer than "
                f"{WIDE_CHANNELS} filters (the small presets' TCN)"
            )
        why = f" (oneDNN unavailable: {native.unavailable_reason()})" if jax.default_backend() == "cpu" else ""
        return (
            f"{resolve_impl('auto')}; {resolve_impl('auto', (3, 3, WIDE_CHANNELS, WIDE_CHANNELS))} for 2-D "
            f"kernels with >= {WIDE_CHANNELS} channels in and out{why}"
        )
    except Exception:  # noqa: BLE001
        return "?"


def _mem_total_gib() -> float:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return float("nan")
