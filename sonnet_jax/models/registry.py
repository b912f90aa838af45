"""Model registry: configs, presets, and the (init, apply, l2_penalty) triple of each model.

Every model is a pair of pure functions over plain dicts of arrays::

    variables = model.init(rng, cfg, spec)            # {"params": ..., "batch_stats": ...}
    logits, new_stats = model.apply(variables, batch, cfg=cfg, spec=spec, train=..., rng=...)
    loss = bce(logits, y) + model.l2_penalty(variables["params"], cfg)

``batch = {"target", "left", "right": (B, T, F), "bite": (B, 2)}`` float32. ``apply`` is jit- and
vmap-able over a leading fold axis of ``variables`` and ``batch`` (use ``cfg.conv_impl`` "auto":
on CPU it picks a conv formulation that stays dense under vmap, see conv.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import partial
from typing import Callable

import jax
import numpy as np

from . import sonnet, tcn

MODEL_NAMES = ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn")
PRESET_NAMES = ("tiny", "quick", "paper")


@dataclass(frozen=True)
class ModelConfig:
    name: str                 # one of MODEL_NAMES
    w: float = 2.0            # SoNNET filter scale: filters round(32w), round(16w), round(8w), >= 1
    gamma: int = 100          # bite-feature repeat
    # Multipliers on (time_since_last_bite [s], num_bites) before the repeat. The paper feeds them
    # raw (1, 1). The quick preset trains at 10x the paper's learning rate on short sessions and
    # uses (0.1, 0.1): raw seconds times gamma give initial logits of ~10 and a collapse to
    # "always feed" (docs/models.md). Part of the exported manifest; the runtime applies it.
    bite_scale: tuple = (1.0, 1.0)
    # BN running-average momentum (Keras default 0.99). With ~30 steps per epoch (quick preset)
    # 0.99 leaves the running statistics far from the data's after a few epochs, and evaluation
    # (validation, early stopping, test) uses them; the quick preset uses 0.9.
    bn_momentum: float = 0.99
    dropout: float = 0.05
    l2: float = 1e-4          # L2 factor on SoNNET conv kernels and biases (Keras l2(1e-4) convention: l2 * sum w^2)
    tcn_filters: int = 50
    tcn_kernel: int = 7
    tcn_dilations: tuple = (1, 2, 4, 8)
    conv_impl: str = "auto"   # "auto" | "lax" | "lax_loop" | "lax_dw" | "im2col" | "onednn" (ops/conv.py)
    # "float32" (the paper's), or "bfloat16": conv operands rounded to bfloat16, fp32 accumulation,
    # everything else fp32 (oneDNN on CPU only; docs/models.md)
    conv_precision: str = "float32"

    def __post_init__(self):
        if self.name not in MODEL_NAMES:
            raise ValueError(f"unknown model {self.name!r}; choose from {MODEL_NAMES}")
        if self.w <= 0 or self.gamma < 0 or not (0.0 <= self.dropout < 1.0) or self.l2 < 0:
            raise ValueError(f"bad model config {self}: need w > 0, gamma >= 0, 0 <= dropout < 1, l2 >= 0")
        if not 0.0 <= self.bn_momentum < 1.0:
            raise ValueError(f"bn_momentum must be in [0, 1), got {self.bn_momentum}")
        if self.tcn_filters < 1 or self.tcn_kernel < 1 or not self.tcn_dilations:
            raise ValueError(f"bad TCN settings in {self}")
        object.__setattr__(self, "tcn_dilations", tuple(int(d) for d in self.tcn_dilations))
        bs = tuple(float(v) for v in self.bite_scale)
        if len(bs) != 2 or not all(v > 0 for v in bs):
            raise ValueError(f"bite_scale must be two positive numbers, got {self.bite_scale!r}")
        object.__setattr__(self, "bite_scale", bs)
        if self.conv_precision not in ("float32", "bfloat16"):
            raise ValueError(f"conv_precision must be 'float32' or 'bfloat16', got {self.conv_precision!r}")

    def to_dict(self) -> dict:
        return {"name": self.name, "w": self.w, "gamma": self.gamma, "dropout": self.dropout, "l2": self.l2,
                "tcn_filters": self.tcn_filters, "tcn_kernel": self.tcn_kernel,
                "tcn_dilations": list(self.tcn_dilations), "conv_impl": self.conv_impl,
                "bite_scale": list(self.bite_scale), "bn_momentum": self.bn_momentum,
                "conv_precision": self.conv_precision}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        d["tcn_dilations"] = tuple(d.get("tcn_dilations", (1, 2, 4, 8)))
        d["bite_scale"] = tuple(d.get("bite_scale", (1.0, 1.0)))
        return cls(**d)


@dataclass(frozen=True)
class Model:
    name: str
    init: Callable        # init(rng, cfg, spec) -> {"params": ..., "batch_stats": ...}
    apply: Callable       # apply(variables, batch, *, cfg, spec, train, rng=None) -> (logits (B,), new_batch_stats)
    l2_penalty: Callable  # l2_penalty(params, cfg) -> scalar
    uses_target_frames: bool
    # the Dense layer whose last 2 * gamma kernel rows read the repeated bite features
    # (``[b0, b1] * gamma`` at the end of its input): the trainer's folded-gamma form sums them
    bite_layer: str = "out"


_MODELS = {
    "triplet-sonnet": Model("triplet-sonnet", partial(sonnet.init, triplet=True),
                            partial(sonnet.apply, triplet=True), sonnet.l2_penalty, True, "dense1"),
    "couplet-sonnet": Model("couplet-sonnet", partial(sonnet.init, triplet=False),
                            partial(sonnet.apply, triplet=False), sonnet.l2_penalty, False, "dense1"),
    "triplet-tcn": Model("triplet-tcn", partial(tcn.init, triplet=True),
                         partial(tcn.apply, triplet=True), tcn.l2_penalty, True, "out"),
    "couplet-tcn": Model("couplet-tcn", partial(tcn.init, triplet=False),
                         partial(tcn.apply, triplet=False), tcn.l2_penalty, False, "out"),
}


def get_model(name: str) -> Model:
    try:
        return _MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {MODEL_NAMES}") from None


def l2_penalty(params, cfg: ModelConfig):
    return get_model(cfg.name).l2_penalty(params, cfg)


def param_count(variables) -> int:
    """Trainable parameters (variables["params"] if present, else every leaf)."""
    tree = variables["params"] if isinstance(variables, dict) and "params" in variables else variables
    return int(sum(math.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(tree)))


_PRESETS = {
    # very small widths for tests
    "tiny": dict(w=1 / 16, gamma=4, tcn_filters=4, tcn_kernel=3, tcn_dilations=(1, 2)),
    # small enough for the 30-fold demo at T = 30 on 2 cores
    "quick": dict(w=0.125, gamma=10, bite_scale=(1.0, 1.0), tcn_filters=16, tcn_kernel=7, tcn_dilations=(1, 2, 4, 8)),
    # the paper's settings
    "paper": dict(w=2.0, gamma=100, tcn_filters=50, tcn_kernel=7, tcn_dilations=(1, 2, 4, 8)),
}


def model_preset(name: str, preset: str = "paper", **overrides) -> ModelConfig:
    """ModelConfig for model ``name`` at preset "tiny" | "quick" | "paper", with field overrides."""
    if preset not in _PRESETS:
        raise ValueError(f"unknown model preset {preset!r}; choose from {PRESET_NAMES}")
    get_model(name)
    return replace(ModelConfig(name=name, **_PRESETS[preset]), **overrides)


def abstract_variables(cfg: ModelConfig, spec):
    """Shapes of the variables (no compute, no memory)."""
    return jax.eval_shape(lambda: get_model(cfg.name).init(jax.random.PRNGKey(0), cfg, spec))


def describe_models(preset: str = "paper", spec=None) -> str:
    """Markdown table of every model's parameter count at ``preset`` (default spec: all features, 15 fps)."""
    from ..spec import FeatureSpec

    spec = spec or FeatureSpec()
    rows = ["| model | preset | frames x features | filters / TCN | trainable params | BN stats |",
            "|---|---|---|---|---:|---:|"]
    for name in MODEL_NAMES:
        cfg = model_preset(name, preset)
        v = abstract_variables(cfg, spec)
        width = (f"w={cfg.w:g} ({'/'.join(map(str, sonnet.filters(cfg.w)))})" if "sonnet" in name else
                 f"{cfg.tcn_filters} filters, k={cfg.tcn_kernel}, d={list(cfg.tcn_dilations)}, "
                 f"RF {tcn.receptive_field(cfg)}")
        rows.append(f"| {name} | {preset} | {spec.frames} x {spec.width} | {width} | "
                    f"{param_count(v):,} | {param_count(v['batch_stats']):,} |")
    return "\n".join(rows)
