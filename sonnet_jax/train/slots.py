"""The device side of the slot table: pure functions over trees with a leading slot axis.

The scheduler (sonnet_jax/train/scheduler.py) keeps the slot table on the host and imports no JAX;
for the arrays it holds (the stacked fold states, the kept parameters, the scalers) it calls the
functions of a :class:`SlotOps` (the engine's ``ops``: :data:`JAX_OPS`). The resume state's checks and
unpacking (:func:`check_resume`, :func:`unpack`) are here too: both read the state's tree structure
from the engine's fresh fold state.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.train.folds import FoldPlan
from sonnet_jax.train.step import stack_trees, tree_where

tmap = jax.tree_util.tree_map


class SlotOps(NamedTuple):
    """What the scheduler asks of the device, as pure functions (trees with a leading slot axis)."""

    stack: Callable  # [trees] -> one device tree, row k = tree k
    put: Callable  # (tree, k, row) -> the tree with row k replaced
    take: Callable  # (tree, rows) -> the tree of those rows (device or host, as given)
    where: Callable  # (mask (K,) bool, new, old) -> per row: new where mask, else old
    copy: Callable  # tree -> the same values in buffers of its own (the epoch donates its state)
    device: Callable  # host tree -> device tree
    host: Callable  # tree -> numpy tree
    row: Callable  # (tree, r) -> row r, numpy
    append: Callable  # (host tree, [row trees]) -> the host tree with those rows appended
    repeat: Callable  # (tree, n) -> n copies of it along a new leading axis, numpy
    unpack: Callable  # (engine, resume) -> (row tasks, state, best, scaler): host trees (:func:`unpack`)


def _host(tree):
    return tmap(np.asarray, tree)


def unpack(engine, resume: dict) -> tuple[list, dict, dict, tuple]:
    """The saved rows' tasks and (state, best, scaler) trees of numpy leaves with a leading row axis."""
    template = engine.init_fold(0)
    rows = [tuple(t) if t is not None else None for t in list(resume["slots"]) + list(resume.get("parked", []))]

    def unflat(tree, leaves):
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(tree), [np.asarray(a) for a in leaves])

    state = unflat(template, resume["state"])
    best = unflat(template.variables, resume["best"])
    return rows, state, best, tuple(np.asarray(a) for a in resume["scaler"])


JAX_OPS = SlotOps(
    stack=lambda trees: tmap(jnp.asarray, stack_trees([_host(t) for t in trees])),
    put=lambda tree, k, row: tmap(lambda a, b: a.at[k].set(b), tree, row),
    take=lambda tree, rows: tmap(lambda a: a[np.asarray(rows)], tree),
    where=lambda mask, new, old: tree_where(jnp.asarray(mask), new, old),
    copy=lambda tree: tmap(jnp.copy, tree),
    device=lambda tree: tmap(jnp.asarray, tree),
    host=_host,
    row=lambda tree, r: tmap(lambda a: np.asarray(a[r]), tree),
    append=lambda tree, rows: tmap(lambda a, *b: np.concatenate([a, np.stack(b)]), tree, *rows),
    repeat=lambda tree, n: tmap(lambda a: np.repeat(np.asarray(a)[None], n, 0), tree),
    unpack=unpack,
)


def check_resume(engine, plans: list[FoldPlan], resume: dict, n_points: int = 1) -> None:
    """Raise ValueError (naming what is wrong) unless `resume` is a state this engine can continue:
    one row per saved task in every array, each leaf of the model's shape, known tasks only."""
    template = engine.init_fold(0)
    want = {
        "state": jax.tree_util.tree_leaves(template),
        "best": jax.tree_util.tree_leaves(template.variables),
        "scaler": [np.zeros(engine.scaler_shape)] * 2,  # (3, F), or (3, T, F) per (frame, column)
    }
    try:
        rows = list(resume["slots"]) + list(resume.get("parked", []))
        for k in ("book", "pending", "curves"):
            resume[k]
    except (KeyError, TypeError) as e:
        raise ValueError(f"the book misses {e}") from None
    if not rows:
        raise ValueError("no slot rows")
    for part, leaves in want.items():
        got = resume.get(part)
        if got is None or len(got) != len(leaves):
            raise ValueError(f"{part}: {0 if got is None else len(got)} arrays, the model has {len(leaves)}")
        for i, (a, b) in enumerate(zip(got, leaves)):
            if tuple(np.shape(a)) != (len(rows),) + tuple(np.shape(b)):
                raise ValueError(f"{part} array {i}: shape {np.shape(a)}, expected {(len(rows),) + np.shape(b)}")
    folds = {p.fold_id for p in plans}
    for t in rows + list(resume["pending"]):
        if t is not None and not (len(t) == 2 and 0 <= t[0] < n_points and t[1] in folds):
            raise ValueError(f"unknown task {t}")
