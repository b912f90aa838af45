"""An opaque identity (``_opaque.cc``, in the native library of sonnet_jax/ops/native.py): :func:`barrier` returns
its arrays unchanged through one XLA FFI call whose results alias its operands (no copy, no work), which XLA cannot
see through. A value passed through it is computed once, where it is made, and read from memory by its consumers,
instead of recomputed inside each consumer's fusion. ``jax.lax.optimization_barrier`` means the same, but XLA's CPU
pipeline removes it before fusion; :func:`barrier` falls back to it where the native library is not loaded or
``SONNET_JAX_OPAQUE=0`` (read when traced). Under ``jax.vmap`` the call takes the vmapped axis along
(``vmap_method="broadcast_all"``); its derivative is the identity (the cotangents pass through the same call)."""

from __future__ import annotations

import os

import jax

from sonnet_jax.ops import native

OPAQUE_ENV = "SONNET_JAX_OPAQUE"


def support() -> tuple[bool, str]:
    """Whether :func:`barrier` is the opaque native call here, and why (not)."""
    if os.environ.get(OPAQUE_ENV, "1").lower() in ("0", "false", "no", "off"):
        return False, f"turned off by {OPAQUE_ENV}=0"
    if not native.loaded():
        return False, f"the native library is not loaded: {native.library_reason()}"
    return True, "native library loaded"


def _call(xs):
    return jax.ffi.ffi_call(
        native.TARGETS["opaque"],
        tuple(jax.ShapeDtypeStruct(x.shape, x.dtype) for x in xs),
        vmap_method="broadcast_all",
        input_output_aliases={i: i for i in range(len(xs))},
    )(*xs)


@jax.custom_jvp
def _opaque(xs):
    return _call(xs)


@_opaque.defjvp
def _opaque_jvp(primals, tangents):
    (xs,), (ts,) = primals, tangents
    return _opaque(xs), ts


def barrier(xs):
    """``xs`` (a tuple of arrays), unchanged, through the opaque call where it runs (:func:`support`), else through
    ``jax.lax.optimization_barrier``."""
    xs = tuple(xs)
    if not support()[0]:
        return jax.lax.optimization_barrier(xs)
    return tuple(_opaque(xs))
