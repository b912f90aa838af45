"""Run directories and JAX probabilities for the export, runtime and bundle tests: a run as
`train-deploy` or `loso` writes it, made without training (weights from model.init, BN statistics
from one pass over real windows), and the JAX model's probabilities for its checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.config import ExecConfig
from sonnet_jax.data.cache import load_windows
from sonnet_jax.models.registry import get_model
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.folddata import fit_minmax, uses_scaling
from sonnet_jax.train.folds import FoldPlan
from sonnet_jax.train.rundir import RunDir, load_fold_checkpoint
from sonnet_jax.train.scheduler import FoldResult

LAX = ConvSpec("lax")


def make_run(
    run_dir: Path,
    cache: Path,
    model: str,
    *,
    drop=(),
    folds=("all",),
    seed=0,
    bite_scale=(1.0, 1.0),
    scaler="column",
) -> Path:
    """A run directory as `train-deploy` (folds ("all",)) or `loso` writes it, with weights from
    model.init and BN statistics from one train-mode pass over real windows (no training: fast).
    ``scaler`` is train.scaler_granularity (a TCN's min/max per column or per (frame, column))."""
    spec0 = FeatureSpec.from_drop(tuple(drop), fps=5.0)
    w, spec = load_windows(cache, spec0)
    over = {"data.fps": 5.0, "data.drop": list(drop), "model.bite_scale": list(bite_scale)}
    run, _ = resolve("tiny", model, {**over, "train.scaler_granularity": scaler})
    cfg = run.model
    m = get_model(model)
    v = m.init(jax.random.PRNGKey(seed), cfg, spec, conv=LAX)
    x = np.asarray(w.x[:32])
    scale = uses_scaling(run)
    if scale:
        lo, hi = fit_minmax(np.asarray(w.x), np.arange(len(w)), per_frame=scaler == "frame-column")
        xs = _scaled(x, lo, hi)
    else:
        lo, hi = np.zeros((3, spec.width), np.float32), np.ones((3, spec.width), np.float32)
        xs = x
    batch = {"target": xs[:, 0], "left": xs[:, 1], "right": xs[:, 2], "bite": w.bite[:32]}
    if v["batch_stats"]:
        # running statistics = the data's own moments (Keras momentum 0.99 would barely move them)
        stats = _batch_moments(m, v["params"], batch, cfg, spec)
        v = {"params": v["params"], "batch_stats": stats}
    # random BN affine parameters so that scale/bias are exercised too
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(np.asarray, v["params"])
    for k, q in params.items():
        if k.startswith("bn_"):
            q["scale"] = (1 + 0.2 * rng.standard_normal(q["scale"].shape)).astype(np.float32)
            q["bias"] = (0.1 * rng.standard_normal(q["bias"].shape)).astype(np.float32)
    # shrink the output layer so that probabilities are not all saturated (a meaningful parity check)
    params["out"]["kernel"] = params["out"]["kernel"] * np.float32(0.3)
    params["out"]["bias"] = np.asarray(params["out"]["bias"] + np.float32(0.1), np.float32)
    variables = {
        "params": params,
        "batch_stats": jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), v["batch_stats"]),
    }
    meta = {
        "mode": "deploy" if folds == ("all",) else "loso",
        "feature_spec": spec.to_dict(),
        "cache": str(cache),
        "cache_key": w.manifest["key"],
    }
    rd = RunDir(run_dir)
    rd.prepare(run, ExecConfig(), meta, overwrite=True)
    for i, f in enumerate(folds):
        plan = FoldPlan(i, f, np.arange(3), np.arange(3, 4), np.zeros(0, np.int64))
        rd.save_fold(FoldResult(plan, 1, 2, 0.5, 0.5, variables, {"lo": lo, "hi": hi}, []))
    return run_dir


def _scaled(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Windows (B, 3, T, F) min-max scaled by a (3, F) or (3, T, F) scaler, as the trainer does."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.ndim == 2:
        lo, hi = lo[:, None, :], hi[:, None, :]
    return (x - lo[None]) / np.maximum(hi - lo, 1e-6)[None]


def _batch_moments(m, params, batch, cfg, spec):
    """Running statistics = the batch's own moments at every BN (exact eval-mode normalisation).

    Train mode normalises with the batch's moments whatever the running statistics are; one pass
    from mean 0 / var 1 gives new = 0.99 * old + 0.01 * moments, solved here for the moments."""
    from sonnet_jax.arch import BN_MOMENTUM as mom

    init = {
        k: {"mean": jnp.zeros_like(p["scale"]), "var": jnp.ones_like(p["scale"])}
        for k, p in params.items()
        if k.startswith("bn_")
    }
    fn = jax.jit(
        lambda b: m.apply(
            {"params": params, "batch_stats": init},
            b,
            cfg=cfg,
            spec=spec,
            train=True,
            rng=jax.random.PRNGKey(2),
            conv=LAX,
        )[1]
    )
    new = fn(batch)
    return {
        k: {
            "mean": np.asarray(v["mean"], np.float64) / (1 - mom),
            "var": np.maximum((np.asarray(v["var"], np.float64) - mom) / (1 - mom), 1e-4),
        }
        for k, v in new.items()
    }


def jax_proba(run: Path, windows_x, bite) -> np.ndarray:
    """The JAX model's probabilities for a run's checkpoint (with the trainer's input scaling)."""
    config = json.loads((run / "config.json").read_text())
    from sonnet_jax.config import RunConfig

    rcfg = RunConfig.from_dict(config["run"])
    cfg = rcfg.model
    spec = FeatureSpec.from_dict(config["feature_spec"])
    tree = load_fold_checkpoint(run / "checkpoints" / "fold-all")
    lo, hi = tree["scaler"]["lo"], tree["scaler"]["hi"]
    x = np.asarray(windows_x, np.float32)
    if uses_scaling(rcfg):
        x = _scaled(x, lo, hi)
    batch = {"target": x[:, 0], "left": x[:, 1], "right": x[:, 2], "bite": np.asarray(bite, np.float32)}
    fn = jax.jit(lambda v, b: get_model(cfg.name).apply(v, b, cfg=cfg, spec=spec, train=False, conv=LAX)[0])
    logits = np.asarray(fn(tree["variables"], batch), np.float64)
    return 1.0 / (1.0 + np.exp(-logits))
