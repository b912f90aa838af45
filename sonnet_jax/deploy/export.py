"""`sonnet-jax export`: a trained run's checkpoint -> a self-describing deployment bundle.

    BUNDLE/manifest.json        format + version, model name and config, sonnet-jax version,
                                per-diner feature layout (diner order, groups, widths), fps and
                                window length, gamma, scaler description, decision threshold,
                                robot settings (time-since-last-bite factor 1/5, sampling every 3 s),
                                the training config and provenance, the sha256 of every other file
                                and ``manifest_sha256`` over the manifest itself
    BUNDLE/weights.safetensors  params, BN statistics and the scaler (``sonnet_jax.runtime.bundle``)

The bundle is read by ``sonnet_jax.runtime`` (numpy only). See docs/deploy.md.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from sonnet_jax.runtime.bundle import (FORMAT, FORMAT_VERSION, MANIFEST, WEIGHTS, BundleError, file_sha256, flatten,
                                       load_bundle, manifest_digest, write_safetensors)
from sonnet_jax.spec import BITE_FEATURES, FEATURE_GROUPS, FeatureSpec, codiner_order_text

DECISION_THRESHOLD = 0.5
TSLB_FACTOR = 1.0 / 5.0      # the robot feeds 5x slower than a person eats (paper, user study)
SAMPLE_EVERY_S = 3.0
SCALER_EPS = 1e-6            # (x - lo) / max(hi - lo, eps), as sonnet_jax.train.engine.Engine._inputs


def _version() -> str:
    try:
        import importlib.metadata as md
        return md.version("sonnet-jax")
    except Exception:  # not installed (source checkout)
        return "0+unknown"


def _pick_checkpoint(run: Path, fold: str | None) -> Path:
    ck = run / "checkpoints"
    folds = sorted(p.name[5:] for p in ck.glob("fold-*") if p.is_dir()) if ck.is_dir() else []
    if fold is None:
        if "all" in folds:
            return ck / "fold-all"
        if len(folds) == 1:
            return ck / f"fold-{folds[0]}"
        if not folds:
            raise BundleError(f"{run}: no checkpoints (checkpoints/fold-*); train with `sonnet-jax train-deploy` "
                              "or `sonnet-jax loso` first")
        raise BundleError(f"{run}: a LOSO run with folds {folds}: pass --fold SS to choose one "
                          "(or export a `train-deploy` run, which has fold 'all')")
    fold = str(fold)
    if fold not in folds:
        raise BundleError(f"{run}: no checkpoint for fold {fold!r}; folds here: {folds}")
    return ck / f"fold-{fold}"


def export_bundle(run_dir: str | os.PathLike, out_dir: str | os.PathLike, fold: str | None = None, *,
                  overwrite: bool = True) -> Path:
    """Write the bundle of ``run_dir``'s checkpoint (fold "all" of a train-deploy run by default,
    or LOSO fold ``fold``) to ``out_dir``; verifies it with the runtime loader before returning."""
    from sonnet_jax.config import RunConfig
    from sonnet_jax.models import sonnet as sonnet_mod
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train.engine import uses_scaling
    from sonnet_jax.train.rundir import load_fold_checkpoint

    run, out = Path(run_dir), Path(out_dir)
    cpath = run / "config.json"
    if not cpath.is_file():
        raise BundleError(f"{run}: not a run directory (no config.json)")
    config = json.loads(cpath.read_text())
    try:
        rcfg = RunConfig.from_dict(config["run"])
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{cpath}: not a sonnet-jax run configuration ({e})") from None
    name, mcfg = rcfg.model.name, rcfg.model
    if not mcfg.neural:
        raise BundleError(f"{cpath}: model {name!r} is not a neural model with weights; only SoNNET/TCN runs export")
    spec = FeatureSpec.from_dict(config["feature_spec"])
    ckpt = _pick_checkpoint(run, fold)
    tree = load_fold_checkpoint(ckpt)
    variables = tree["variables"]
    scaled = uses_scaling(rcfg)
    lo = np.asarray(tree["scaler"]["lo"], np.float32)
    hi = np.asarray(tree["scaler"]["hi"], np.float32)
    if lo.shape != (3, spec.width) or hi.shape != (3, spec.width):
        raise BundleError(f"{ckpt}: scaler has shapes {lo.shape}/{hi.shape}, expected (3, {spec.width})")
    if not scaled:  # identity (what the trainer stores when it does not scale): make it exact
        lo, hi = np.zeros_like(lo), np.ones_like(hi)

    # the JAX model accepts these variables (shapes) before anything is written
    import jax
    want = jax.eval_shape(lambda: get_model(name).init(jax.random.PRNGKey(0), mcfg, spec))
    flat_have = flatten({"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}, "v")
    flat_want = flatten({"params": jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), want["params"]),
                         "batch_stats": jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype),
                                                               want.get("batch_stats", {}))}, "v")
    bad = sorted(k for k in set(flat_have) | set(flat_want)
                 if k not in flat_have or k not in flat_want or flat_have[k].shape != flat_want[k].shape)
    if bad:
        raise BundleError(f"{ckpt}: variables do not match {name} with {mcfg} on {spec}: {bad[:5]}")

    tensors = {k[2:]: np.asarray(v, np.float32) for k, v in flat_have.items()}
    tensors["scaler/lo"], tensors["scaler/hi"] = lo, hi

    widths = dict(FEATURE_GROUPS)
    groups, start = [], 0
    for g in spec.groups:
        groups.append({"name": g, "width": widths[g], "columns": [start, start + widths[g]]})
        start += widths[g]
    arch = {"bn_eps": 1e-3}
    if "sonnet" in name:
        k, pool = sonnet_mod.small_input_rules(spec.width)
        arch.update({"kernel": k, "pool": pool, "filters": list(sonnet_mod.filters(mcfg.w))})
    else:
        from sonnet_jax.models.tcn import receptive_field
        arch.update({"tcn_filters": mcfg.tcn_filters, "tcn_kernel": mcfg.tcn_kernel,
                     "tcn_dilations": list(mcfg.tcn_dilations), "receptive_field": receptive_field(mcfg)})
    deploy = json.loads((run / "deploy.json").read_text()) if (run / "deploy.json").exists() else None
    fold_meta_p = ckpt.with_name(ckpt.name + ".json")
    fold_meta = json.loads(fold_meta_p.read_text()) if fold_meta_p.exists() else {}
    fold_meta.pop("curves", None)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "sonnet_jax_version": _version(),
        "model": {"name": name, "config": config["run"]["model"], "gamma": int(mcfg.gamma),
                  "uses_target_frames": bool(get_model(name).uses_target_frames),
                  "output": "logit; probability = sigmoid(logit)"},
        "architecture": arch,
        "inputs": {
            "diner_order": ["target", "left", "right"],
            "codiners": codiner_order_text(),
            "groups": groups,
            "width": spec.width,
            "full_frame": [{"name": g, "width": w} for g, w in FEATURE_GROUPS],
            "fps": float(spec.fps),
            "window_seconds": float(spec.window_seconds),
            "window_frames": int(spec.frames),
            "use_bite": bool(spec.use_bite),
            "bite_features": list(BITE_FEATURES),
            "bite_units": ["seconds", "count"],
            "cleaning": "RT-GENE (gaze, headpose) gaps interpolated linearly over time, edges held; other missing "
                        "values (OpenPose, speaking) 0",
        },
        "scaler": {"applied": bool(scaled), "kind": "minmax" if scaled else "identity",
                   "tensors": {"lo": "scaler/lo", "hi": "scaler/hi"}, "shape": [3, spec.width],
                   "slots": ["target", "left", "right"], "eps": SCALER_EPS,
                   "formula": "(x - lo[slot]) / max(hi[slot] - lo[slot], eps) per column; bite features never scaled"},
        "decision": {"threshold": DECISION_THRESHOLD, "rule": "feed when probability >= threshold"},
        "robot": {"time_since_last_bite_factor": TSLB_FACTOR, "sample_every_s": SAMPLE_EVERY_S,
                  "note": "the robot feeds 5x slower than a person eats: at run time the time since the last "
                          "bite is multiplied by this factor before it enters the model"},
        "training": {"run_dir": str(run), "checkpoint": ckpt.name, "fold": ckpt.name[5:],
                     "mode": config.get("mode", "loso"), "run_key": config.get("run_key"),
                     "run": config["run"], "feature_spec": config.get("feature_spec"),
                     "cache_key": config.get("cache_key"),
                     "versions": config.get("versions"), "deploy": deploy, "fold_meta": fold_meta},
        "tensors": {k: list(v.shape) for k, v in sorted(tensors.items())},
    }

    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        write_safetensors(tmp / WEIGHTS, tensors, {"format": FORMAT, "model": name})
        manifest["files"] = {WEIGHTS: {"sha256": file_sha256(tmp / WEIGHTS), "bytes": (tmp / WEIGHTS).stat().st_size}}
        manifest["manifest_sha256"] = manifest_digest(manifest)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
        load_bundle(tmp, expected_spec=spec)  # what we wrote, the runtime accepts
        if out.exists():
            if not overwrite:
                raise BundleError(f"{out}: exists (pass overwrite=True to replace it)")
            if not (out / MANIFEST).exists() and any(out.iterdir()):
                raise BundleError(f"{out}: exists and is not a bundle; refusing to replace it")
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
