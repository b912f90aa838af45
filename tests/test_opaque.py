"""The opaque identity (sonnet_jax/ops/opaque.py, _opaque.cc): values, derivatives and vmapped folds pass through
unchanged, and XLA computes what goes through it once: the max pool's backward reads the pool's stored window
indices instead of recomputing them from the pool's input."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sonnet_jax.models.layers import maxpool2d
from sonnet_jax.ops import opaque

_OK, _WHY = opaque.support()
needs_native = pytest.mark.skipif(not _OK, reason=f"native opaque identity unavailable: {_WHY}")


def _arrays(seed=0):
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(3, 5, 7, 4)), jnp.float32)
    i = jnp.asarray(rng.integers(-100, 100, size=(3, 5, 7, 4)), jnp.int8)
    return x, i


@needs_native
def test_the_barrier_returns_its_arrays_bit_for_bit_through_one_native_call():
    x, i = _arrays()
    f = jax.jit(lambda x, i: opaque.barrier((x * 2.0, i + 1)))
    y, j = f(x, i)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(x) * 2.0)
    np.testing.assert_array_equal(np.asarray(j), np.asarray(i) + 1)
    assert y.dtype == jnp.float32 and j.dtype == jnp.int8
    hlo = f.lower(x, i).compile().as_text()
    assert len(re.findall(r'custom_call_target="sonnet_opaque"', hlo)) == 1


@needs_native
def test_the_barrier_is_the_identity_for_derivatives_and_vmapped_folds():
    x, _ = _arrays(1)
    ct = jnp.asarray(np.random.default_rng(2).normal(size=x.shape), jnp.float32)
    g = jax.grad(lambda x: jnp.vdot(opaque.barrier((jnp.sin(x),))[0], ct))(x)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(jax.grad(lambda x: jnp.vdot(jnp.sin(x), ct))(x)))
    t = jax.jvp(lambda x: opaque.barrier((x * 3.0,))[0], (x,), (ct,))[1]
    np.testing.assert_array_equal(np.asarray(t), np.asarray(ct) * 3.0)
    folds = jnp.stack([x, -x, 2 * x])
    out = jax.jit(jax.vmap(lambda x: opaque.barrier((x + 1.0,))[0]))(folds)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(folds) + 1.0)


def _pool_grad_hlo():
    x = jnp.asarray(np.random.default_rng(3).normal(size=(4, 12, 10, 16)), jnp.float32)
    f = jax.jit(jax.grad(lambda x: jnp.sum(maxpool2d(x, 2) ** 2)))
    return f, x, f.lower(x).compile().as_text()


def _fusions_reading_the_input(hlo: str) -> list[str]:
    """The fusions of the program's entry that take its parameter (the pool's input) as an operand."""
    param = re.search(r"%(\S+) = f32\[4,12,10,16\]\{[^}]*\} parameter\(0\)", hlo.split("ENTRY")[1]).group(1)
    entry = hlo.split("ENTRY")[1].splitlines()
    return [ln for ln in entry if " fusion(" in ln and f"%{param}" in ln.split("fusion(")[1]]


@needs_native
def test_the_pool_backward_reads_the_stored_indices_instead_of_recomputing_them(monkeypatch):
    f, x, hlo = _pool_grad_hlo()
    # with the barrier: the fusions that write the pool and its indices read x; the backward reads the indices
    assert "sonnet_opaque" in hlo
    readers = _fusions_reading_the_input(hlo)
    assert readers and all("s8[" in r.split(" = ")[1].split(" ")[0] or "f32[4,6,5,16]" in r for r in readers), readers
    # without it (XLA's optimization barrier, which the CPU pipeline removes), the full-size backward fusion
    # recomputes the window's maximum from x
    monkeypatch.setenv(opaque.OPAQUE_ENV, "0")
    jax.clear_caches()
    g, _, plain = _pool_grad_hlo()
    assert "sonnet_opaque" not in plain
    assert any("f32[4,12,10,16]" in r.split(" = ")[1].split(" ")[0] for r in _fusions_reading_the_input(plain))
    np.testing.assert_array_equal(np.asarray(f(x)), np.asarray(g(x)))  # the same gradient either way
