"""`sonnet-jax export`: a trained run's checkpoint -> a self-describing deployment bundle.

    BUNDLE/manifest.json        format + version, model name and config, sonnet-jax version,
                                per-diner feature layout (diner order, groups, widths), fps and
                                window length, scaler description, decision threshold,
                                robot settings (time-since-last-bite factor 1/5, sampling every 3 s),
                                the training config and provenance, the sha256 and size of every
                                other file and ``manifest_sha256`` over the manifest itself
    BUNDLE/weights.safetensors  params, BN statistics and the scaler (``sonnet_jax.runtime.bundle``)
    BUNDLE/model.onnx           with ``onnx=True`` (``--onnx``): the model as an ONNX graph
                                (``sonnet_jax.deploy.onnx``), listed and checksummed in the manifest,
                                which also records the numpy forward's logits on the bundle's check
                                windows (``onnx.check_logits``, ``sonnet_jax.runtime.graph``): the
                                runtime runs the graph on them before using it

The output folder follows sonnet_jax/io/outdir.py (kind "bundle"): a new or empty folder is
written; an existing bundle is replaced only with ``overwrite`` (``--overwrite``); anything else
(a window cache, a run, a folder of other files, a file) is refused and left as it is, as is any
folder that holds or lies in the run. The bundle is written in a temporary sibling under the
folder's lock, verified with the runtime loader, then swapped in with renames.

The bundle is read by ``sonnet_jax.runtime`` (numpy, or ONNX Runtime for the graph). See docs/deploy.md.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata as md
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from sonnet_jax.arch import scaler_shape
from sonnet_jax.config import RunConfig
from sonnet_jax.deploy import onnx as onnx_mod
from sonnet_jax.io.outdir import LockedOutput, OutputError, check_output, replace_dir, temp_sibling
from sonnet_jax.models.registry import get_model
from sonnet_jax.runtime import Predictor
from sonnet_jax.runtime.bundle import load_bundle
from sonnet_jax.runtime.codec import BundleError, flatten, write_safetensors
from sonnet_jax.runtime.graph import check_windows
from sonnet_jax.runtime.manifest import (
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    ONNX,
    ONNX_INPUTS,
    ONNX_OUTPUT,
    WEIGHTS,
    file_sha256,
    manifest_digest,
)
from sonnet_jax.spec import BITE_FEATURES, FEATURE_GROUPS, FeatureSpec, codiner_order_text
from sonnet_jax.train.folddata import scaler_granularity, uses_scaling
from sonnet_jax.train.rundir import load_fold_checkpoint

DECISION_THRESHOLD = 0.5
TSLB_FACTOR = 1.0 / 5.0  # the robot feeds 5x slower than a person eats (paper, user study)
SAMPLE_EVERY_S = 3.0
SCALER_EPS = 1e-6  # (x - lo) / max(hi - lo, eps), as sonnet_jax.train.program.model_inputs


def _version() -> str:
    try:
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
            raise BundleError(
                f"{run}: no checkpoints (checkpoints/fold-*); train with `sonnet-jax train-deploy` "
                "or `sonnet-jax loso` first"
            )
        raise BundleError(
            f"{run}: a LOSO run with folds {folds}: pass --fold SS to choose one "
            "(or export a `train-deploy` run, which has fold 'all')"
        )
    fold = str(fold)
    if fold not in folds:
        raise BundleError(f"{run}: no checkpoint for fold {fold!r}; folds here: {folds}")
    return ck / f"fold-{fold}"


@dataclass
class ModelParts:
    """What a bundle is made of: the model, its variables and scaler, and where they came from."""

    name: str
    mcfg: object  # sonnet_jax.config.ModelConfig
    spec: FeatureSpec
    variables: dict  # {"params": ..., "batch_stats": ...} (numpy)
    lo: np.ndarray  # (3, W) scaler, or (3, T, W) per frame (identity 0/1 when not scaled)
    hi: np.ndarray
    scaled: bool
    training: dict  # provenance for the manifest's "training" field


def read_run(run_dir: str | os.PathLike, fold: str | None = None) -> ModelParts:
    """The checkpoint of ``run_dir`` (fold "all" of a train-deploy run by default, or LOSO fold
    ``fold``), checked against the model's variable shapes."""
    run = Path(run_dir)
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
    want = scaler_shape(scaler_granularity(rcfg), frames=spec.frames, width=spec.width)
    if lo.shape != want or hi.shape != want:
        raise BundleError(f"{ckpt}: scaler has shapes {lo.shape}/{hi.shape}, expected {want}")
    if not scaled:  # identity (what the trainer stores when it does not scale): make it exact
        lo, hi = np.zeros_like(lo), np.ones_like(hi)
    deploy = json.loads((run / "deploy.json").read_text()) if (run / "deploy.json").exists() else None
    fold_meta_p = ckpt.with_name(ckpt.name + ".json")
    fold_meta = json.loads(fold_meta_p.read_text()) if fold_meta_p.exists() else {}
    fold_meta.pop("curves", None)
    training = {
        "run_dir": str(run),
        "checkpoint": ckpt.name,
        "fold": ckpt.name[5:],
        "mode": config.get("mode", "loso"),
        "run_key": config.get("run_key"),
        "run": config["run"],
        "feature_spec": config.get("feature_spec"),
        "cache_key": config.get("cache_key"),
        "versions": config.get("versions"),
        "deploy": deploy,
        "fold_meta": fold_meta,
    }
    parts = ModelParts(
        name,
        mcfg,
        spec,
        {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})},
        lo,
        hi,
        scaled,
        training,
    )
    check_variables(parts, where=ckpt)
    return parts


def model_config_dict(mcfg) -> dict:
    """The ModelConfig as the bundle's manifest records it (``model.config``: every field but the
    name, which is ``model.name``; tuples as lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(mcfg).items() if k != "name"}


def check_variables(parts: ModelParts, where) -> None:
    """The JAX model accepts these variables (names and shapes), before anything is written."""
    want = jax.eval_shape(lambda: get_model(parts.name).init(jax.random.PRNGKey(0), parts.mcfg, parts.spec))
    zeros = lambda t: jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), t)  # noqa: E731
    flat_have = flatten(parts.variables, "v")
    flat_want = flatten({"params": zeros(want["params"]), "batch_stats": zeros(want.get("batch_stats", {}))}, "v")
    bad = sorted(
        k
        for k in set(flat_have) | set(flat_want)
        if k not in flat_have or k not in flat_want or flat_have[k].shape != flat_want[k].shape
    )
    if bad:
        raise BundleError(f"{where}: variables do not match {parts.name} with {parts.mcfg} on {parts.spec}: {bad[:5]}")


def build_manifest(parts: ModelParts) -> dict:
    """The manifest without ``files`` and ``manifest_sha256`` (see the module doc): what the runtime
    cannot derive. The architecture (filters, kernel and pool sizes, BN epsilon) and every tensor's
    shape follow from ``model.config`` and ``inputs`` by sonnet_jax.arch, on both sides."""
    name, mcfg, spec = parts.name, parts.mcfg, parts.spec
    granularity = "frame-column" if np.ndim(parts.lo) == 3 else "column"
    widths = dict(FEATURE_GROUPS)
    groups, start = [], 0
    for g in spec.groups:
        groups.append({"name": g, "width": widths[g], "columns": [start, start + widths[g]]})
        start += widths[g]
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "sonnet_jax_version": _version(),
        "model": {
            "name": name,
            "config": model_config_dict(mcfg),
            "output": "logit; probability = sigmoid(logit)",
        },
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
            "values (OpenPose, speaking) 0; infinite values count as missing",
        },
        "scaler": {
            "applied": bool(parts.scaled),
            "kind": "minmax" if parts.scaled else "identity",
            "granularity": granularity,
            "tensors": {"lo": "scaler/lo", "hi": "scaler/hi"},
            "slots": ["target", "left", "right"],
            "eps": SCALER_EPS,
            "formula": "(x - lo[slot]) / max(hi[slot] - lo[slot], eps) per "
            + ("column" if granularity == "column" else "(frame, column)")
            + "; bite features never scaled",
        },
        "decision": {"threshold": DECISION_THRESHOLD, "rule": "feed when probability >= threshold"},
        "robot": {
            "time_since_last_bite_factor": TSLB_FACTOR,
            "sample_every_s": SAMPLE_EVERY_S,
            "note": "the robot feeds 5x slower than a person eats: at run time the time since the last "
            "bite is multiplied by this factor before it enters the model",
        },
        "training": parts.training,
    }


def write_bundle(folder: str | os.PathLike, parts: ModelParts, *, onnx: bool = False) -> dict:
    """Write the bundle files of ``parts`` into the existing empty ``folder``; returns the manifest.
    With ``onnx`` also the ONNX graph, checked against the numpy runtime first."""
    folder = Path(folder)
    flat = flatten(parts.variables, "v")
    tensors = {k[2:]: np.asarray(v, np.float32) for k, v in flat.items()}
    tensors["scaler/lo"], tensors["scaler/hi"] = np.asarray(parts.lo, np.float32), np.asarray(parts.hi, np.float32)
    manifest = build_manifest(parts)
    write_safetensors(folder / WEIGHTS, tensors, {"format": FORMAT, "model": parts.name})
    files = {WEIGHTS: folder / WEIGHTS}
    if onnx:
        graph = onnx_mod.onnx_graph(
            parts.name, parts.mcfg, parts.spec, parts.variables, parts.lo, parts.hi, parts.scaled, SCALER_EPS
        )
        _seal(folder, manifest, files)  # a numpy-only bundle first: the graph is checked against it
        numpy_pred = Predictor(load_bundle(folder), backend="numpy")
        err = onnx_mod.check_graph(graph, numpy_pred)
        check_logits = numpy_pred.logits(*check_windows(numpy_pred.bundle))
        (folder / ONNX).write_bytes(graph)
        files[ONNX] = folder / ONNX
        manifest["onnx"] = {
            "file": ONNX,
            "opset": onnx_mod.OPSET,
            "inputs": list(ONNX_INPUTS),
            "output": ONNX_OUTPUT,
            "includes_scaler": True,
            "conv_impl": "lax",
            "shapes": {
                "target": ["B", parts.spec.frames, parts.spec.width],
                "left": ["B", parts.spec.frames, parts.spec.width],
                "right": ["B", parts.spec.frames, parts.spec.width],
                "bite": ["B", 2],
                "logit": ["B"],
            },
            "exporter": onnx_mod.versions(),
            "logit_rel_diff_vs_numpy": err,
            "check_logits": [float(v) for v in check_logits],
        }
    _seal(folder, manifest, files)
    return manifest


def _seal(folder: Path, manifest: dict, files: dict[str, Path]) -> None:
    manifest["files"] = {n: {"sha256": file_sha256(p), "bytes": p.stat().st_size} for n, p in files.items()}
    manifest.pop("manifest_sha256", None)
    manifest["manifest_sha256"] = manifest_digest(manifest)
    (folder / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))


def export_bundle(
    run_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    fold: str | None = None,
    *,
    onnx: bool = False,
    overwrite: bool = False,
) -> Path:
    """Write the bundle of ``run_dir``'s checkpoint (fold "all" of a train-deploy run by default,
    or LOSO fold ``fold``) to ``out_dir`` (the module doc's output policy); verifies it with the
    runtime loader before it replaces anything."""
    run, out = Path(run_dir), Path(out_dir)
    state = check_output(out, "bundle", protect=(run,), what="the bundle")
    if state == "same" and not overwrite:
        raise OutputError(f"{out}: already holds a bundle; pass --overwrite to replace it, or choose another --out")
    parts = read_run(run, fold)
    with LockedOutput(out, "bundle"):
        state = check_output(out, "bundle", protect=(run,), what="the bundle")  # under the lock, again
        if state == "same" and not overwrite:
            raise OutputError(f"{out}: already holds a bundle; pass --overwrite to replace it")
        tmp = temp_sibling(out)
        try:
            write_bundle(tmp, parts, onnx=onnx)
            load_bundle(tmp, expected_spec=parts.spec)  # what we wrote, the runtime accepts
            replace_dir(tmp, out, "bundle")
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out
