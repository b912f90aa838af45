"""A small model with the library's model interface (params, batch stats, dropout), for trainer tests."""

import jax
import jax.numpy as jnp


class Toy:
    @staticmethod
    def init(rng, cfg, spec):
        k1, k2 = jax.random.split(rng)
        F = spec.width
        return {
            "params": {
                "w": jax.random.normal(k1, (3, F)) * 0.01,
                "b": jnp.zeros(()),
                "wb": jax.random.normal(k2, (2,)) * 0.01,
            },
            "batch_stats": {"mean": jnp.zeros((3, F)), "var": jnp.ones((3, F))},
        }

    @staticmethod
    def apply(variables, batch, *, cfg, spec, train, rng=None):
        p, bs = variables["params"], variables["batch_stats"]
        h = jnp.stack([batch["target"], batch["left"], batch["right"]], 1).mean(2)  # (B, 3, F)
        if train:
            mean, var = h.mean(0), h.var(0)
            new_bs = {"mean": 0.9 * bs["mean"] + 0.1 * mean, "var": 0.9 * bs["var"] + 0.1 * var}
        else:
            mean, var, new_bs = bs["mean"], bs["var"], bs
        h = (h - mean) / jnp.sqrt(var + 1e-3)
        if train:
            keep = jax.random.bernoulli(rng, 0.9, h.shape)
            h = jnp.where(keep, h / 0.9, 0.0)
        logits = (h * p["w"]).sum((1, 2)) + batch["bite"] @ p["wb"] * 0.01 + p["b"]
        return logits, new_bs

    @staticmethod
    def l2_penalty(params, cfg):
        return 1e-4 * sum(jnp.sum(x**2) for x in jax.tree_util.tree_leaves(params))
