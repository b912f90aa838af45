"""A bundle's manifest: its schema, the checks of every field the runtime reads, and the tensors the
model config implies. NumPy and pure Python only.

The manifest stores what the runtime cannot derive (docs/deploy.md lists the fields): the model's
name and ModelConfig, the feature layout, the scaler, the decision and robot settings, provenance
and the files' checksums. Everything the architecture implies (filter widths, kernel and pool
sizes, BN epsilon, the name and shape of every tensor) is derived here from ``model.config`` with
:mod:`sonnet_jax.arch`, the rules the JAX models use, and the weights are checked against it.
``model.config`` is checked by :class:`sonnet_jax.config.ModelConfig` itself (the trainer's own
validation; fields it lacks take their defaults).

:func:`check_manifest` raises a :class:`BundleError` naming the field: missing, of the wrong type
or out of range. :func:`check_tensors` raises one naming the weights file: a tensor missing, extra,
not float32, of another shape than the config implies, non-finite, or a negative BN variance.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from pathlib import Path

import numpy as np

from sonnet_jax.arch import MODEL_NAMES, SCALER_GRANULARITIES, param_shapes, scaler_shape
from sonnet_jax.config import ConfigError, RunConfig  # pure python, as sonnet_jax.spec
from sonnet_jax.spec import FEATURE_GROUPS

from .codec import BundleError, is_int
from .graph import CHECK_WINDOWS

FORMAT = "sonnet-jax-bundle"
FORMAT_VERSION = 2
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
ONNX = "model.onnx"
ONNX_INPUTS = ("target", "left", "right", "bite")
ONNX_OUTPUT = "logit"
THRESHOLD_RANGE = (0.1, 0.9)  # a decision threshold outside this is close to always / never feed
FILE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # a plain name: no folder, no "..", no "/"


# ------------------------------------------------------------------------------------------ checksums


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_digest(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own ``manifest_sha256`` field."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# ------------------------------------------------------------------------------------------ field checks


def _field(manifest: dict, dotted: str, where: Path):
    node = manifest
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            raise BundleError(f"{where}: manifest lacks {dotted!r} (not a sonnet-jax bundle, or a damaged one)")
        node = node[k]
    return node


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int(manifest: dict, dotted: str, where: Path, lo: int | None = None, hi: int | None = None) -> int:
    v = _field(manifest, dotted, where)
    if not is_int(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f" in [{lo}, {hi}]" if hi is not None else (f" >= {lo}" if lo is not None else "")
        raise BundleError(f"{where}: manifest field {dotted!r} must be an integer{rng}, got {v!r}")
    return v


def _num(
    manifest: dict, dotted: str, where: Path, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False
) -> float:
    """A finite number within [lo, hi] (open ends where asked)."""
    v = _field(manifest, dotted, where)
    ok = _is_num(v) and math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise BundleError(f"{where}: manifest field {dotted!r} must be a finite number in {rng}, got {v!r}")
    return float(v)


def _bool(manifest: dict, dotted: str, where: Path) -> bool:
    v = _field(manifest, dotted, where)
    if not isinstance(v, bool):
        raise BundleError(f"{where}: manifest field {dotted!r} must be true or false, got {v!r}")
    return v


def model_config(manifest: dict, where: Path):
    """The :class:`sonnet_jax.config.ModelConfig` of ``model.name`` and ``model.config``, validated by
    the ModelConfig itself (BundleError naming the field)."""
    name = _field(manifest, "model.name", where)
    if name not in MODEL_NAMES:
        raise BundleError(f"{where}: unknown model {name!r} in 'model.name'; this runtime knows {list(MODEL_NAMES)}")
    cfg = _field(manifest, "model.config", where)
    if not isinstance(cfg, dict):
        raise BundleError(f"{where}: manifest field 'model.config' must be an object")
    if "name" in cfg:
        raise BundleError(f"{where}: 'model.config' must not hold 'name' ('model.name' does)")
    try:
        return RunConfig.from_dict({"model": {"name": name, **cfg}}).model
    except (ConfigError, TypeError, ValueError) as e:
        raise BundleError(f"{where}: manifest field 'model.config' is not a valid {name} config: {e}") from None


def _check_inputs(manifest: dict, where: Path) -> None:
    def layout(dotted):
        v = _field(manifest, dotted, where)
        if not (
            isinstance(v, list)
            and v
            and all(
                isinstance(g, dict) and isinstance(g.get("name"), str) and is_int(g.get("width")) and g["width"] >= 1
                for g in v
            )
        ):
            raise BundleError(
                f"{where}: manifest field {dotted!r} must be a non-empty list of {{{{name, width >= 1}}}} objects"
            )
        names = [g["name"] for g in v]
        if len(set(names)) != len(names):
            raise BundleError(f"{where}: manifest field {dotted!r} names a group twice: {names}")
        return [(g["name"], g["width"]) for g in v]

    groups, full = layout("inputs.groups"), layout("inputs.full_frame")
    width = _int(manifest, "inputs.width", where, 1)
    if sum(w for _, w in groups) != width:
        raise BundleError(f"{where}: group widths {groups} do not add up to the width {width}")
    fw = dict(full)
    for n, w in groups:
        if fw.get(n) != w:
            raise BundleError(
                f"{where}: kept group {n!r} ({w} wide) is not in 'inputs.full_frame' with that width ({full})"
            )
    if full != list(FEATURE_GROUPS):
        raise BundleError(
            f"{where}: 'inputs.full_frame' is {full}, not the extractor's frame layout this runtime reads "
            f"({list(FEATURE_GROUPS)}): a bundle of another layout, or groups swapped in the manifest"
        )
    order = [n for n, _ in full]
    if [n for n, _ in groups] != [n for n in order if n in dict(groups)]:
        raise BundleError(
            f"{where}: 'inputs.groups' {[n for n, _ in groups]} are not in the frame's order {order} "
            "(the model was trained on the kept groups in that order): groups swapped in the manifest"
        )
    start = 0
    for g in manifest["inputs"]["groups"]:
        cols = g.get("columns", [start, start + g["width"]])
        if cols != [start, start + g["width"]]:
            raise BundleError(
                f"{where}: 'inputs.groups' {g['name']!r} says columns {cols!r}; its place in the layout "
                f"gives [{start}, {start + g['width']}]"
            )
        start += g["width"]
    if _field(manifest, "inputs.diner_order", where) != ["target", "left", "right"]:
        raise BundleError(
            f"{where}: 'inputs.diner_order' must be [target, left, right], got {manifest['inputs']['diner_order']!r}"
        )
    fps = _num(manifest, "inputs.fps", where, 0.0, 1000.0, lo_open=True)
    secs = _num(manifest, "inputs.window_seconds", where, 0.0, 600.0, lo_open=True)
    frames = _int(manifest, "inputs.window_frames", where, 1, 1_000_000)
    if frames != int(round(fps * secs)):
        raise BundleError(f"{where}: 'inputs.window_frames' {frames} is not fps x window_seconds ({fps:g} x {secs:g})")
    _bool(manifest, "inputs.use_bite", where)


def _check_files(manifest: dict, where: Path) -> dict:
    files = _field(manifest, "files", where)
    if not isinstance(files, dict) or WEIGHTS not in files:
        raise BundleError(f"{where}: 'files' must list {WEIGHTS}")
    for name, info in files.items():
        if not FILE_NAME_RE.match(name) or ".." in name:
            raise BundleError(
                f"{where}: 'files' entry {name!r} is not a plain file name inside the bundle folder "
                "(no folders, no '..', no absolute paths); refusing to open it"
            )
        if not (
            isinstance(info, dict)
            and isinstance(info.get("sha256"), str)
            and re.fullmatch(r"[0-9a-f]{64}", info["sha256"])
            and is_int(info.get("bytes"))
            and info["bytes"] >= 0
        ):
            raise BundleError(f"{where}: 'files' entry {name!r} needs a 64-hex 'sha256' and an integer 'bytes'")
    return files


def _check_onnx(manifest: dict, files: dict, where: Path) -> None:
    o = manifest["onnx"]
    if not isinstance(o, dict) or o.get("file") not in files:
        got = o.get("file") if isinstance(o, dict) else o
        raise BundleError(f"{where}: 'onnx.file' must name a file listed in 'files', got {got!r}")
    if o.get("inputs") != list(ONNX_INPUTS) or o.get("output") != ONNX_OUTPUT:
        raise BundleError(
            f"{where}: 'onnx' inputs/output must be {list(ONNX_INPUTS)} / {ONNX_OUTPUT!r}, got "
            f"{o.get('inputs')!r} / {o.get('output')!r}"
        )
    if o.get("includes_scaler") is not True:
        raise BundleError(f"{where}: 'onnx.includes_scaler' must be true (the graph takes unscaled windows)")
    if "check_logits" in o:
        z = o["check_logits"]
        if not (isinstance(z, list) and len(z) == CHECK_WINDOWS and all(_is_num(v) and math.isfinite(v) for v in z)):
            raise BundleError(
                f"{where}: 'onnx.check_logits' must be {CHECK_WINDOWS} finite numbers (the numpy forward's "
                f"logits on the check windows), got {z!r}"
            )


def check_version(manifest, where: Path) -> None:
    """BundleError unless ``manifest`` is a sonnet-jax bundle manifest of this runtime's version whose
    ``manifest_sha256`` matches its content."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(
            f"{where}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}, expected {FORMAT!r}"
        )
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleError(
            f"{where}: bundle format version {version!r}; this runtime reads version {FORMAT_VERSION} "
            "(re-export the run with this sonnet-jax version)"
        )
    if manifest.get("manifest_sha256") != manifest_digest(manifest):
        raise BundleError(
            f"{where}: manifest checksum mismatch: the manifest was modified after export "
            "(or is damaged); refusing to use it"
        )


def check_manifest(manifest: dict, where: Path):
    """Every field the runtime reads: present, of its type and in range (BundleError naming it).
    Returns the model's ModelConfig."""
    _check_inputs(manifest, where)
    cfg = model_config(manifest, where)
    _bool(manifest, "scaler.applied", where)
    if scaler_granularity_of(manifest) not in SCALER_GRANULARITIES:
        raise BundleError(
            f"{where}: 'scaler.granularity' must be one of {list(SCALER_GRANULARITIES)}, "
            f"got {manifest['scaler']['granularity']!r}"
        )
    if "eps" in manifest["scaler"]:
        _num(manifest, "scaler.eps", where, 0.0, 1.0, lo_open=True)
    lo, hi = THRESHOLD_RANGE
    _num(manifest, "decision.threshold", where, lo, hi)
    _num(manifest, "robot.time_since_last_bite_factor", where, 0.0, 1.0, lo_open=True)
    _num(manifest, "robot.sample_every_s", where, 1e-3, 600.0)  # as the streaming predictor's bounds
    files = _check_files(manifest, where)
    if "onnx" in manifest:
        _check_onnx(manifest, files, where)
    return cfg


# ------------------------------------------------------------------------------------------ tensors


def scaler_granularity_of(manifest: dict) -> str:
    """The manifest's ``scaler.granularity``; a manifest without the field has a per-column scaler."""
    return manifest["scaler"].get("granularity", "column")


def expected_shapes(cfg, *, frames: int, width: int, use_bite: bool, granularity: str = "column") -> dict[str, tuple]:
    """Every tensor a bundle of model ``cfg.name`` with ModelConfig ``cfg`` holds, with its shape: the
    model's variables (:func:`sonnet_jax.arch.param_shapes`) and the scaler (``scaler/lo``,
    ``scaler/hi``: :func:`scaler_shape`)."""
    s = scaler_shape(granularity, frames=frames, width=width)
    return {**param_shapes(cfg, frames=frames, width=width, use_bite=use_bite), "scaler/lo": s, "scaler/hi": s}


def check_tensors(flat: dict[str, np.ndarray], manifest: dict, cfg, wpath: Path) -> None:
    """The weights ``flat`` against what the manifest's model and inputs imply (BundleError naming ``wpath``)."""
    inp = manifest["inputs"]
    try:
        want = expected_shapes(
            cfg,
            frames=inp["window_frames"],
            width=inp["width"],
            use_bite=inp["use_bite"],
            granularity=scaler_granularity_of(manifest),
        )
    except ValueError as e:  # a SoNNET input too small for its reductions
        raise BundleError(f"{wpath.parent / MANIFEST}: {e}") from None
    have = {k: tuple(v.shape) for k, v in flat.items()}
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    wrong = sorted(k for k in set(want) & set(have) if want[k] != have[k])
    if missing or extra or wrong:
        parts = (
            ([f"missing {missing[:4]}"] if missing else [])
            + ([f"unexpected {extra[:4]}"] if extra else [])
            + [f"{k} is {have[k]}, the model config implies {want[k]}" for k in wrong[:4]]
        )
        raise BundleError(f"{wpath}: tensors do not match {cfg.name} with the manifest's config: " + "; ".join(parts))
    for k, v in sorted(flat.items()):
        if v.dtype != np.float32:
            raise BundleError(f"{wpath}: tensor {k!r} is {v.dtype}, expected float32")
        if not np.isfinite(v).all():
            n = int((~np.isfinite(v)).sum())
            raise BundleError(f"{wpath}: tensor {k!r} holds {n} non-finite value(s) (NaN or Inf); refusing the bundle")
        if k.endswith("/var") and (v < 0).any():
            raise BundleError(f"{wpath}: BN variance {k!r} has negative values; refusing the bundle")
