"""The trainer's device programs: pure functions of (state, data) built once from model, optimizer
and config, and jitted once.

:func:`build_programs` binds the static parts (the model's apply, its ModelConfig and FeatureSpec,
the conv formulation, the optimizer, the TrainConfig, the fold-axis strategy) and returns
:class:`Programs`:

- ``epoch(st, scaler, x, bite, y, idx, active, fold_ids, epochs) -> (st, mean loss)``: a whole epoch,
  ``lax.scan`` over its steps, every fold slot at once (vmap over the leading slot axis);
- ``step(st, scaler, x, bite, y, idx_s, act_s, s, fold_ids, epochs) -> (st, loss)``: one step of the
  same (the ``exec.epoch_driver="loop"`` driver);
- ``predict(variables, scaler, x, bite, idx, bidx) -> logits``: one evaluation chunk.

``epoch`` and ``step`` donate the stacked train state (argument 0): XLA writes the new state into the
old one's buffers, so an epoch holds one copy of the state, not two. The caller must not use a state
after passing it in (the scheduler keeps only the returned one). Inactive slots keep their state; a
step's dropout key derives from (seed, fold id, epoch, step) only, so every strategy and a resumed run
draw the same keys.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from sonnet_jax.config import ExecConfig, RunConfig
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.step import FoldState, masked_mean_bce, train_step, tree_where

tmap = jax.tree_util.tree_map


class Programs(NamedTuple):
    epoch: Callable  # jitted, donates argument 0 (the stacked FoldState)
    step: Callable  # jitted, donates argument 0
    predict: Callable  # jitted
    val_loss: Callable  # jitted masked_mean_bce
    l2: Callable  # jitted: (K,) L2 penalty of each slot's params
    fold_step: Callable  # un-jitted, one fold: (st, scaler, xb, bb, yb, key) -> (st, loss)
    inputs: Callable  # un-jitted: (xb, bb, scaler) -> the model's input dict


def model_inputs(xb, bb, scaler, *, scale: bool) -> dict:
    """A batch of windows (B, 3, T, F) and bite rows (B, 2) -> the model's inputs, min-max scaled by the
    fold's (lo, hi) where the run scales (per column, broadcast over frames, or per (frame, column))."""
    if scale:
        lo, hi = scaler
        if lo.ndim == 2:  # per column: broadcast over frames
            lo, hi = lo[:, None, :], hi[:, None, :]
        xb = (xb - lo[None]) / jnp.maximum(hi - lo, 1e-6)[None]
    return {"target": xb[:, 0], "left": xb[:, 1], "right": xb[:, 2], "bite": bb}


def over_folds(fn: Callable, strategy: str) -> Callable:
    """``fn`` of one fold -> of a leading slot axis: vmapped, or (``sequential``) the plain single-fold
    code on slot 0 of a one-slot batch."""
    if strategy == "vmap":
        return jax.vmap(fn)

    def one(*args):
        out = fn(*tmap(lambda a: a[0], args))
        return tmap(lambda a: a[None], out)

    return one


def step_keys(base_key, fold_ids, epochs, s):
    """(K,) dropout keys of step ``s``: from (seed, fold id, epoch, step) alone."""
    return jax.vmap(lambda f, e: jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(base_key, f), e + 1), s))(
        fold_ids, epochs
    )


def build_programs(
    model, run: RunConfig, exe: ExecConfig, spec: FeatureSpec, *, tx, scale: bool, folded: bool, remat: str, model_kw
) -> Programs:
    """The jitted programs of one (model, run config, exec config, feature spec, optimizer ``tx``).
    ``folded``: the bite rows are applied summed (gamma 1; sonnet_jax/train/folded_gamma.py);
    ``remat``: exec.remat resolved for this model ("off" for models without conv blocks)."""
    apply_cfg = dataclasses.replace(run.model, gamma=1) if folded else run.model
    base_key = jax.random.PRNGKey(run.train.seed)
    remat_kw = {} if remat == "off" else {"remat": remat}

    def l2(params):
        return model.l2_penalty(params, run.model)

    def apply(variables, inputs, train, rng, **kw):
        return model.apply(variables, inputs, cfg=apply_cfg, spec=spec, train=train, rng=rng, **kw, **model_kw)

    def inputs(xb, bb, scaler):
        return model_inputs(xb, bb, scaler, scale=scale)

    def fold_step(st: FoldState, scaler, xb, bb, yb, key):
        batch = {**inputs(xb, bb, scaler), "y": yb}
        train_apply = lambda v, i, t, r: apply(v, i, t, r, **remat_kw)  # noqa: E731
        new, metrics = train_step(st, batch, key, apply_fn=train_apply, tx=tx, l2_fn=l2, cfg=run.train)
        return new, metrics["loss"]

    def step(st, scaler, x, bite, y, idx_s, act_s, s, fold_ids, epochs):
        keys = step_keys(base_key, fold_ids, epochs, s)
        bidx = idx_s if st.bite_src is None else jnp.take_along_axis(st.bite_src, idx_s, axis=1)
        new, loss = over_folds(fold_step, exe.strategy)(
            st, scaler, x[idx_s], bite[bidx], y[idx_s].astype(jnp.float32), keys
        )
        return tree_where(act_s, new, st), jnp.where(act_s, loss, 0.0)

    def epoch(st, scaler, x, bite, y, idx, active, fold_ids, epochs):
        def body(st, inp):
            idx_s, act_s, s = inp
            return step(st, scaler, x, bite, y, idx_s, act_s, s, fold_ids, epochs)

        st, losses = jax.lax.scan(body, st, (idx, active, jnp.arange(idx.shape[0])))
        return st, losses.sum(0) / jnp.maximum(active.sum(0), 1)

    def predict(variables, scaler, x, bite, idx, bidx):
        one = lambda v, sc, xb, bb: apply(v, inputs(xb, bb, sc), False, None)[0]  # noqa: E731
        return over_folds(one, exe.strategy)(variables, scaler, x[idx], bite[bidx])

    return Programs(
        epoch=jax.jit(epoch, donate_argnums=0),
        step=jax.jit(step, donate_argnums=0),
        predict=jax.jit(predict),
        val_loss=jax.jit(masked_mean_bce),
        l2=jax.jit(jax.vmap(l2)),
        fold_step=fold_step,
        inputs=inputs,
    )
