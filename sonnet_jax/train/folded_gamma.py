"""Folded gamma (grid batching): the gamma copies of the two bite rows of one Dense layer, summed."""
from __future__ import annotations
import jax.numpy as jnp


def fold_bite_rows(params: dict, layer: str, gamma: int) -> dict:
    """Literal layout (the last 2 * gamma rows of ``params[layer]["kernel"]`` are gamma copies of
    the two bite rows) -> folded layout (their sum: two rows). gamma = 0: two zero rows."""
    k = jnp.asarray(params[layer]["kernel"])
    if gamma > 0:
        rest, s = k[:-2 * gamma], k[-2 * gamma:].reshape(gamma, 2, k.shape[-1]).sum(0)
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
    k0 = jnp.asarray(literal_init[layer]["kernel"])[-2 * gamma:].reshape(gamma, 2, k.shape[-1])
    copies = k0 + ((s - k0.sum(0)) / gamma)[None]
    return {**params, layer: {**params[layer], "kernel": jnp.concatenate([rest, copies.reshape(-1, k.shape[-1])])}}
