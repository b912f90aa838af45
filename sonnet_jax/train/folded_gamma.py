"""Folded gamma: a whole gamma grid in one compiled program (grid batching).

gamma only repeats the bite vector: the Dense layer reading it sees ``sum_i b @ K_i`` over the gamma
copies ``K_i`` of its two bite rows. Every copy gets the same gradient ``b^T delta``, and an
element-wise optimiser (Adam; any optax transformation that acts on each parameter element alone
given its own gradient history) gives every copy the same update ``u``. So ``S = sum_i K_i`` evolves
as ``S += gamma * u``: the folded form keeps only ``S`` (two rows, the gamma = 1 shape), multiplies
its update by the slot's gamma (sonnet_jax/train/step.py: ``scale_bite_update``), starts at the sum of the literal init
(:func:`fold_bite_rows`) and, when a fold finishes, writes the literal layout back
(:func:`unfold_bite_rows`: ``K_i = K_i(0) + (S - S(0)) / gamma``).

The precondition is that nothing but the shared gradient moves the copies: no L2 (or weight decay)
on the layer that reads the bite vector, and an element-wise optimiser. :func:`foldable` says
whether a RunConfig meets it and, if not, why; the sweep then trains that grid in the literal
layout (one batched job per gamma) instead. tests/test_grid_batch.py checks both.
"""

from __future__ import annotations

import jax.numpy as jnp

from sonnet_jax.train.step import make_optimizer

# the Dense layer whose last 2 * gamma kernel rows read the repeated bite features, per model
BITE_LAYER = {"triplet-sonnet": "dense1", "couplet-sonnet": "dense1", "triplet-tcn": "out", "couplet-tcn": "out"}


def moves_copies_alike(tx) -> bool:
    """Whether the optax transformation ``tx`` gives two parameters with the same gradient history
    the same update whatever their values (what folding needs of the optimiser: true of Adam, false
    of weight decay or anything else that reads the parameters). Checked on a small probe: three
    steps of equal gradients for copies that start apart."""
    params = {"k": jnp.asarray([[0.5, -2.0], [0.5, 3.0]], jnp.float32)}  # column = two copies
    state = tx.init(params)
    for g in (0.3, -1.0, 0.7):
        grads = {"k": jnp.full((2, 2), g, jnp.float32)}
        updates, state = tx.update(grads, state, params)
        u = updates["k"]
        if not bool(jnp.allclose(u[:, 0], u[:, 1], rtol=1e-6, atol=0.0)):
            return False
        params = {"k": params["k"] + u}
    return True


def foldable(run) -> str | None:
    """None when a gamma grid of `run` (a RunConfig) may train folded; else the reason it may not:
    no L2 in the loss on the layer reading the bite vector, and an optimiser (the one
    sonnet_jax/train/step.py builds from ``run.train``) that moves equal-gradient copies alike."""
    m = run.model
    if m.name not in BITE_LAYER:
        return f"{m.name} has no bite Dense layer"
    if "bite" in run.data.drop:
        return None  # no bite features: gamma changes nothing
    if m.name.endswith("sonnet") and m.l2_dense and m.l2 > 0:
        return (
            f"model.l2_dense puts L2 on {BITE_LAYER[m.name]}, the layer that reads the repeated bite vector: "
            "its copies decay apart, so the folded sum is not exact"
        )
    if not moves_copies_alike(make_optimizer(run.train)):
        return "the optimiser moves parameters with equal gradients differently (it reads their values)"
    return None


def fold_bite_rows(params: dict, layer: str, gamma: int) -> dict:
    """Literal layout (the last 2 * gamma rows of ``params[layer]["kernel"]`` are gamma copies of
    the two bite rows) -> folded layout (their sum: two rows). gamma = 0: two zero rows."""
    k = jnp.asarray(params[layer]["kernel"])
    if gamma > 0:
        rest, s = k[: -2 * gamma], k[-2 * gamma :].reshape(gamma, 2, k.shape[-1]).sum(0)
    else:
        rest, s = k, jnp.zeros((2, k.shape[-1]), k.dtype)
    return {**params, layer: {**params[layer], "kernel": jnp.concatenate([rest, s])}}


def unfold_bite_rows(params: dict, layer: str, gamma: int, literal_init: dict) -> dict:
    """Folded -> literal layout: copy i = its literal init + (S - S(0)) / gamma (the trajectory the
    literal repeat follows, up to float rounding). ``literal_init``: the literal init params."""
    k = jnp.asarray(params[layer]["kernel"])
    rest, s = k[:-2], k[-2:]
    if gamma == 0:
        return {**params, layer: {**params[layer], "kernel": rest}}
    k0 = jnp.asarray(literal_init[layer]["kernel"])[-2 * gamma :].reshape(gamma, 2, k.shape[-1])
    copies = k0 + ((s - k0.sum(0)) / gamma)[None]
    return {**params, layer: {**params[layer], "kernel": jnp.concatenate([rest, copies.reshape(-1, k.shape[-1])])}}
