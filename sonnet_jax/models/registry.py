"""Model registry: the (init, apply, l2_penalty) triple of each neural model.

Every model is a Flax module behind a pair of pure functions over plain dicts of arrays::

    variables = model.init(rng, cfg, spec, conv=ConvSpec())    # {"params": ..., "batch_stats": ...}
    logits, new_stats = model.apply(variables, batch, cfg=cfg, spec=spec, train=..., rng=..., conv=...)
    loss = bce(logits, y) + model.l2_penalty(variables["params"], cfg)

``cfg`` is a :class:`sonnet_jax.config.ModelConfig`, ``batch = {"target", "left", "right": (B, T, F),
"bite": (B, 2)}`` float32. ``apply`` is jit- and vmap-able over a leading fold axis of ``variables``
and ``batch`` (``ConvSpec("auto")``: on CPU a conv formulation that stays dense under vmap, ops/conv.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import partial
from typing import Callable

import jax
import numpy as np

from sonnet_jax.arch import MODEL_NAMES
from sonnet_jax.config import ModelConfig
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec

from . import sonnet, tcn


@dataclass(frozen=True)
class Model:
    name: str
    init: Callable  # init(rng, cfg, spec) -> {"params": ..., "batch_stats": ...}
    apply: Callable  # apply(variables, batch, *, cfg, spec, train, rng=None) -> (logits (B,), new_batch_stats)
    l2_penalty: Callable  # l2_penalty(params, cfg) -> scalar
    uses_target_frames: bool


_MODELS = {
    "triplet-sonnet": Model(
        "triplet-sonnet",
        partial(sonnet.init, triplet=True),
        partial(sonnet.apply, triplet=True),
        sonnet.l2_penalty,
        True,
    ),
    "couplet-sonnet": Model(
        "couplet-sonnet",
        partial(sonnet.init, triplet=False),
        partial(sonnet.apply, triplet=False),
        sonnet.l2_penalty,
        False,
    ),
    "triplet-tcn": Model(
        "triplet-tcn", partial(tcn.init, triplet=True), partial(tcn.apply, triplet=True), tcn.l2_penalty, True
    ),
    "couplet-tcn": Model(
        "couplet-tcn", partial(tcn.init, triplet=False), partial(tcn.apply, triplet=False), tcn.l2_penalty, False
    ),
}


def get_model(name: str) -> Model:
    try:
        return _MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {MODEL_NAMES}") from None


def param_count(variables) -> int:
    """Trainable parameters (variables["params"] if present, else every leaf)."""
    tree = variables["params"] if isinstance(variables, dict) and "params" in variables else variables
    return int(sum(math.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(tree)))


def model_config(name: str, preset: str = "paper", **fields) -> ModelConfig:
    """The ModelConfig of model ``name`` at ``preset`` (sonnet_jax.presets.PRESETS), with field overrides."""
    get_model(name)
    return replace(resolve(preset, name)[0].model, **fields)


def abstract_variables(cfg: ModelConfig, spec):
    """Shapes of the variables (no compute, no memory)."""
    return jax.eval_shape(lambda: get_model(cfg.name).init(jax.random.PRNGKey(0), cfg, spec))


def describe_models(preset: str = "paper", spec=None) -> str:
    """Markdown table of every model's parameter count at ``preset`` (default spec: all features, 15 fps)."""
    spec = spec or FeatureSpec()
    rows = [
        "| model | preset | frames x features | filters / TCN | trainable params | BN stats |",
        "|---|---|---|---|---:|---:|",
    ]
    for name in MODEL_NAMES:
        cfg = model_config(name, preset)
        v = abstract_variables(cfg, spec)
        width = (
            f"w={cfg.w:g} ({'/'.join(map(str, sonnet.filters(cfg.w)))})"
            if "sonnet" in name
            else f"{cfg.tcn_filters} filters, k={cfg.tcn_kernel}, d={list(cfg.tcn_dilations)}, "
            f"RF {tcn.receptive_field(cfg)}"
        )
        rows.append(
            f"| {name} | {preset} | {spec.frames} x {spec.width} | {width} | "
            f"{param_count(v):,} | {param_count(v['batch_stats']):,} |"
        )
    return "\n".join(rows)
