"""One fold's training state and its pure optimizer step.

:class:`FoldState` is everything a fold carries from step to step (params, BN statistics, optimizer
state, class weights, and with ``data.bite_alignment="reference"`` the bite-source index); the
trainer (sonnet_jax/train/engine.py) stacks it along a leading slot axis and vmaps
:func:`train_step` over the slots. The per-slot hyperparameters (learning rate, gamma of a folded
grid) are optimizer state (``optax.inject_hyperparams``), so a gamma x lr grid is one program and a
slot's point is set by :func:`with_point` without rebuilding ``tx``.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sonnet_jax.config import TrainConfig
from sonnet_jax.train.folds import GridPoint

tmap = jax.tree_util.tree_map


class FoldState(NamedTuple):
    """One fold's training state (a pytree; the trainer adds a leading slot axis to every leaf)."""

    params: Any
    batch_stats: Any
    opt_state: Any  # optax state of :func:`make_optimizer`: hyperparams {"learning_rate", "gamma"}
    class_w: jax.Array  # (2,) BCE weights of a (negative, positive) window; never trained
    bite_src: Any = None  # (N,) int32: the window whose bite features each window gets (or None)

    @property
    def variables(self) -> dict:
        return {"params": self.params, "batch_stats": self.batch_stats}


def lr_multiplier(train: TrainConfig):
    """The optax schedule that multiplies each slot's learning rate, as a function of the step count."""
    if train.lr_schedule == "exponential":  # Keras ExponentialDecay(lr, decay_steps, decay_rate), continuous
        return optax.exponential_decay(1.0, transition_steps=train.lr_decay_steps, decay_rate=train.lr_decay_rate)
    return optax.constant_schedule(1.0)


def scale_bite_update(updates: dict, layer: str, gamma) -> dict:
    """Folded gamma: the folded sum S of the bite rows moves gamma times one copy's update."""
    k = updates[layer]["kernel"]
    return {**updates, layer: {**updates[layer], "kernel": k.at[-2:].multiply(gamma)}}


def scale_bite_rows(layer: str, gamma) -> optax.GradientTransformation:
    """Folded gamma (sonnet_jax/train/folded_gamma.py): the folded bite rows of ``layer`` move gamma
    times one copy's update."""
    return optax.stateless(lambda updates, params=None: scale_bite_update(updates, layer, gamma))


def make_optimizer(train: TrainConfig, bite_layer: str | None = None) -> optax.GradientTransformation:
    """Adam (``train.adam_eps``) times the schedule of ``train.lr_schedule`` times the slot's learning
    rate; with ``bite_layer`` (a folded-gamma engine) the bite rows' update times the slot's gamma.
    Learning rate and gamma are injected hyperparameters: per-slot optimizer state that vmaps."""

    def build(learning_rate, gamma):
        parts = [
            optax.scale_by_adam(eps=train.adam_eps),
            optax.scale_by_schedule(lr_multiplier(train)),
            optax.scale_by_learning_rate(learning_rate),
        ]
        if bite_layer is not None:
            parts.append(scale_bite_rows(bite_layer, gamma))
        return optax.chain(*parts)

    return optax.inject_hyperparams(build)(learning_rate=float(train.lr), gamma=1.0)


def with_point(opt_state, point: GridPoint):
    """``opt_state`` of :func:`make_optimizer` holding ``point``'s learning rate and gamma."""
    hp = {**opt_state.hyperparams, "learning_rate": jnp.float32(point.lr), "gamma": jnp.float32(point.gamma)}
    return opt_state._replace(hyperparams=hp)


def weighted_bce(logits, y, class_w):
    """Per-window BCE, weighted by class: ``class_w`` = (weight of a negative, weight of a positive)."""
    w = class_w[..., :1] + (class_w[..., 1:] - class_w[..., :1]) * y
    return w * optax.sigmoid_binary_cross_entropy(logits, y)


def masked_mean_bce(logits, y, mask, class_w):
    """(K,) the class-weighted BCE of each slot over its valid windows: logits, y, mask (K, V), class_w (K, 2)."""
    loss = weighted_bce(logits, y, class_w) * mask
    return loss.sum(-1) / jnp.maximum(mask.sum(-1), 1)


def train_step(
    state: FoldState,
    batch: dict,
    key,
    *,
    apply_fn: Callable,
    tx: optax.GradientTransformation,
    l2_fn: Callable = lambda params: 0.0,
    cfg: TrainConfig = TrainConfig(),
) -> tuple[FoldState, dict]:
    """One optimizer step of one fold.

    ``batch``: the model inputs {"target", "left", "right", "bite"} (already scaled) and "y" (B,);
    ``apply_fn(variables, inputs, train, rng) -> (logits, new batch_stats)``; ``l2_fn(params)`` the
    penalty added to the loss; ``cfg`` the run's TrainConfig (static: a setting of the loss is read
    here). Returns the new state and {"loss": mean weighted BCE (no penalty)}."""
    inputs = {k: v for k, v in batch.items() if k != "y"}

    def loss_fn(params):
        logits, new_bs = apply_fn({"params": params, "batch_stats": state.batch_stats}, inputs, True, key)
        bce = weighted_bce(logits, batch["y"], state.class_w).mean()
        return bce + l2_fn(params), (bce, new_bs)

    (_, (bce, new_bs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    new = state._replace(params=optax.apply_updates(state.params, updates), batch_stats=new_bs, opt_state=opt_state)
    return new, {"loss": bce}


# ---- trees with a leading slot axis ----------------------------------------------------------------
def tree_where(mask, new, old):
    """Per-slot select: mask (K,) bool; leaves with a leading K."""
    return tmap(lambda n, o: jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o), new, old)


def stack_trees(trees):
    """Host trees -> one tree with a leading axis (numpy)."""
    return tmap(lambda *xs: np.stack(xs), *trees)


def tree_row(tree, k):
    """Row ``k`` of every leaf."""
    return tmap(lambda x: x[k], tree)
