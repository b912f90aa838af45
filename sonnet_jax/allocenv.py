"""An opt-in glibc malloc setting that keeps a training step's freed buffers for the next step.

XLA CPU allocates one block for a step's temporaries at every execution (gigabytes at the paper's
batch). glibc serves it from a fresh mmap, since a block that large never fits its heap thresholds,
even from a thread's arena with mmap turned off, and unmaps it at the end of the step, so every step
faults its working set in again: with the huge pages of sonnet_jax/hostenv.py one fault per 2 MiB,
and the kernel still zeroes every page. ``SONNET_JAX_MALLOC_KEEP=1`` adds the glibc tunables
``glibc.malloc.arena_max=1`` (every thread allocates from the main heap), ``glibc.malloc.mmap_max=0``
(no mmapped blocks) and a trim threshold above any working set (freed memory stays in the heap) to the
``GLIBC_TUNABLES`` that the ``sonnet-jax`` command re-executes itself with (hostenv.reexec_with_hugepages):
the step's block is then reused, no page faults at all. It is off by default: the heap can keep two
steps' blocks where a small allocation lands in the freed one (peak RSS up to twice the step's),
measured with ``python -m benchmarks.bench_alloc`` (docs/performance.md).
"""

from __future__ import annotations

import os

KEEP_ENV = "SONNET_JAX_MALLOC_KEEP"
KEEP_TUNABLES = (
    "glibc.malloc.arena_max=1",
    "glibc.malloc.mmap_max=0",
    "glibc.malloc.trim_threshold=68719476736",  # 64 GiB: never hand the heap's top back to the kernel
)


def keep_requested(environ=None) -> bool:
    env = os.environ if environ is None else environ
    return env.get(KEEP_ENV, "0").lower() in ("1", "true", "yes", "on")


def with_keep(tunables: str, environ=None) -> str:
    """``tunables`` (a GLIBC_TUNABLES value) plus the keep settings where ``SONNET_JAX_MALLOC_KEEP`` asks
    for them and ``tunables`` sets none of them already."""
    if not keep_requested(environ):
        return tunables
    have = {t.split("=", 1)[0] for t in tunables.split(":") if t}
    add = [t for t in KEEP_TUNABLES if t.split("=", 1)[0] not in have]
    return ":".join([t for t in tunables.split(":") if t] + add)
