"""Deployment bundles: loading (and verifying) what ``sonnet_jax.deploy.export`` writes. NumPy only.

A bundle is a directory::

    BUNDLE/manifest.json        what the model is and expects (see docs/deploy.md), the sha256 and
                                size of every other file, and ``manifest_sha256`` over its own content
    BUNDLE/weights.safetensors  parameters and BN statistics ("params/conv_a1/kernel",
                                "batch_stats/bn_x1/mean", ...) and the input scaler ("scaler/lo",
                                "scaler/hi", (3, W), or (3, T, W) per frame, per diner slot target/left/right)
    BUNDLE/model.onnx           optional (``export --onnx``): the same model as an ONNX graph, inputs
                                target/left/right (B, T, W) cleaned and unscaled, bite (B, 2); output
                                logit (B,); the scaler is inside the graph (manifest field ``onnx``)

``load_bundle`` refuses a bundle it cannot trust, before any prediction:

- an unknown format or version, a manifest edited after export (``manifest_sha256``);
- a listed file that is not a plain file name inside the bundle folder (``..``, a path, an
  absolute path, a symbolic link), missing, of another size or checksum than the manifest says;
- a manifest field that is missing, of the wrong type or out of range (``.manifest.check_manifest``:
  e.g. a decision threshold outside [0.1, 0.9], a non-positive fps or sampling period, a
  ``model.config`` that ``sonnet_jax.config.ModelConfig`` refuses, feature groups out of the
  extractor's order);
- a safetensors file whose tensors overlap or leave bytes unused (``.codec``);
- a tensor missing, extra, of another dtype than float32 or of another shape than the manifest's
  model config implies (``.manifest.check_tensors``: the shapes ``sonnet_jax.arch.param_shapes``
  derives), non-finite weights or scaler, a negative BN variance;
- an ONNX graph holding non-finite or external tensors (``sonnet_jax.runtime.graph``); the graph's
  output is checked against the numpy forward when a ``Predictor`` runs it (``backend="onnx"``);
- a feature layout different from the caller's (``expected_spec``).

The digest catches accidents, not edits: anyone can recompute it, so every field is checked on
its own. Files are read once: the bytes that were checksummed are the bytes that are used. The
safetensors codec is ``.codec``, the manifest's schema and checks ``.manifest``.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sonnet_jax.spec import FEATURE_GROUPS

from .codec import BundleError, parse_safetensors, unflatten
from .graph import graph_tensor_problem
from .manifest import MANIFEST, WEIGHTS, check_manifest, check_tensors, check_version


class SpecMismatchError(BundleError):
    """The caller's feature layout differs from the bundle's."""


@dataclass(frozen=True)
class Inputs:
    """What the model expects of a window (the manifest's ``inputs``): the per-diner frame layout,
    its rate and length, and whether the bite features are used."""

    groups: list[tuple[str, int]]  # per-diner frame layout, in column order: [(group, width), ...]
    full_frame_groups: list[tuple[str, int]]  # the extractor's complete frame the kept groups come from
    width: int
    fps: float
    frames: int
    window_seconds: float
    use_bite: bool

    @classmethod
    def from_manifest(cls, manifest: dict) -> Inputs:
        i = manifest["inputs"]
        return cls(
            groups=[(g["name"], int(g["width"])) for g in i["groups"]],
            full_frame_groups=[(g["name"], int(g["width"])) for g in i["full_frame"]],
            width=int(i["width"]),
            fps=float(i["fps"]),
            frames=int(i["window_frames"]),
            window_seconds=float(i["window_seconds"]),
            use_bite=bool(i["use_bite"]),
        )

    def full_frame_columns(self) -> list[int]:
        """Indices of the kept columns within a full extractor frame."""
        offs, o = {}, 0
        for name, w in self.full_frame_groups:
            offs[name] = (o, o + w)
            o += w
        return [c for name, _ in self.groups for c in range(*offs[name])]


@dataclass
class Bundle:
    """A verified bundle: its manifest, weights (numpy), the input description (``inputs``) and the
    decision and robot settings."""

    path: Path
    manifest: dict
    config: object  # sonnet_jax.config.ModelConfig of model.name and model.config
    inputs: Inputs
    params: dict
    batch_stats: dict
    scaler_lo: np.ndarray  # (3, W) or (3, T, W) per diner slot (target, left, right)
    scaler_hi: np.ndarray
    onnx_bytes: bytes | None = None  # the verified ONNX graph, when the bundle has one

    @property
    def model_name(self) -> str:
        return self.manifest["model"]["name"]

    @property
    def gamma(self) -> int:
        return int(self.config.gamma)

    @property
    def threshold(self) -> float:
        return float(self.manifest["decision"]["threshold"])

    @property
    def tslb_factor(self) -> float:
        """Multiplier on time since the last bite at run time (1/5: the robot feeds 5x slower)."""
        return float(self.manifest["robot"]["time_since_last_bite_factor"])

    @property
    def sample_every_s(self) -> float:
        return float(self.manifest["robot"]["sample_every_s"])

    @property
    def scaled(self) -> bool:
        return bool(self.manifest["scaler"]["applied"])

    @property
    def scaler_eps(self) -> float:
        return float(self.manifest["scaler"].get("eps", 1e-6))

    @property
    def has_onnx(self) -> bool:
        return self.onnx_bytes is not None


def _read_listed(root: Path, name: str, info: dict) -> bytes:
    """The bytes of listed file ``name``: a regular file directly inside ``root``, of the listed
    size and sha256."""
    fp = root / name
    if fp.is_symlink():
        raise BundleError(f"{fp}: a symbolic link; bundle files must be regular files inside the bundle folder")
    try:
        inside = fp.resolve().parent == root.resolve()
    except OSError:
        inside = False
    if not inside:
        raise BundleError(f"{fp}: resolves outside the bundle folder {root}; refusing to open it")
    if not fp.is_file():
        raise BundleError(f"{fp}: missing (listed in {MANIFEST})")
    size = fp.stat().st_size
    if size != info["bytes"]:
        raise BundleError(
            f"{fp}: {size} bytes, the manifest says {info['bytes']}: the file was modified or damaged; "
            "refusing to use it"
        )
    data = fp.read_bytes()
    got = hashlib.sha256(data).hexdigest()
    if got != info["sha256"]:
        raise BundleError(
            f"{fp}: checksum mismatch (sha256 {got[:16]}..., manifest says {info['sha256'][:16]}...): "
            "the file was modified or damaged; refusing to use it"
        )
    return data


def check_graph_tensors(data: bytes, where) -> None:
    """BundleError naming ``where`` when the ONNX graph ``data`` holds non-finite or external tensors
    (``sonnet_jax.runtime.graph``)."""
    problem = graph_tensor_problem(data)
    if problem:
        raise BundleError(f"{where}: the ONNX graph is refused: {problem}")


def load_bundle(path: str | os.PathLike, expected_spec=None) -> Bundle:
    """Open and verify a bundle directory; with ``expected_spec`` also check the caller's feature layout.

    ``expected_spec``: a ``sonnet_jax.spec.FeatureSpec`` (groups in order, widths, fps, bite on/off),
    its ``to_dict()``, or a list of ``(group, width)`` pairs (layout only). Raises BundleError
    (SpecMismatchError for a layout difference).
    """
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise BundleError(f"{path}: not a bundle (no {MANIFEST}; write one with `sonnet-jax export RUN --out DIR`)")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{mpath}: unreadable manifest ({e})") from None
    check_version(manifest, mpath)
    cfg = check_manifest(manifest, mpath)
    files = manifest["files"]
    data = {name: _read_listed(path, name, info) for name, info in sorted(files.items())}
    flat, _ = parse_safetensors(data[WEIGHTS], path / WEIGHTS)
    check_tensors(flat, manifest, cfg, path / WEIGHTS)
    onnx = data[manifest["onnx"]["file"]] if "onnx" in manifest else None
    if onnx is not None:
        check_graph_tensors(onnx, path / manifest["onnx"]["file"])
    b = Bundle(
        path=path,
        manifest=manifest,
        config=cfg,
        inputs=Inputs.from_manifest(manifest),
        params=unflatten(flat, "params"),
        batch_stats=unflatten(flat, "batch_stats"),
        scaler_lo=flat["scaler/lo"],
        scaler_hi=flat["scaler/hi"],
        onnx_bytes=onnx,
    )
    if expected_spec is not None:
        check_spec(b, expected_spec)
    return b


def _spec_layout(expected) -> tuple[list[tuple[str, int]], dict]:
    """(layout, extras) from a FeatureSpec, its dict, or [(group, width), ...]."""
    if hasattr(expected, "groups") and hasattr(expected, "fps"):
        widths = dict(FEATURE_GROUPS)
        return [(g, widths[g]) for g in expected.groups], {
            "fps": float(expected.fps),
            "use_bite": bool(expected.use_bite),
            "frames": int(expected.frames),
        }
    if isinstance(expected, dict):
        groups = expected.get("groups")
        if groups is None:
            raise ValueError(f"expected_spec dict needs 'groups', got keys {sorted(expected)}")
        if groups and isinstance(groups[0], dict):
            layout = [(g["name"], int(g["width"])) for g in groups]
        elif "widths" in expected:
            layout = [(g, int(expected["widths"][g])) for g in groups]
        else:
            widths = dict(FEATURE_GROUPS)
            layout = [(g, widths[g]) for g in groups]
        extras = {k: expected[k] for k in ("fps", "use_bite", "frames") if k in expected}
        return layout, extras
    layout = [(str(n), int(w)) for n, w in expected]
    return layout, {}


def check_spec(bundle: Bundle, expected) -> None:
    """Raise SpecMismatchError naming the difference between the caller's layout and the bundle's."""
    layout, extras = _spec_layout(expected)
    inp = bundle.inputs
    have = inp.groups
    where = bundle.path / MANIFEST
    if [n for n, _ in layout] != [n for n, _ in have]:
        raise SpecMismatchError(
            f"{where}: feature groups differ: the bundle expects {[n for n, _ in have]} in this "
            f"order, the caller sends {[n for n, _ in layout]}"
        )
    for (n, w), (_, wb) in zip(layout, have):
        if w != wb:
            raise SpecMismatchError(f"{where}: feature group {n!r} is {wb} wide in the bundle, the caller's is {w}")
    if "fps" in extras and abs(float(extras["fps"]) - inp.fps) > 1e-9:
        raise SpecMismatchError(
            f"{where}: the bundle's windows are at {inp.fps:g} fps, the caller's spec at "
            f"{float(extras['fps']):g} fps (the streaming predictor resamples; batch windows "
            "must be at the bundle's rate)"
        )
    if "use_bite" in extras and bool(extras["use_bite"]) != inp.use_bite:
        raise SpecMismatchError(
            f"{where}: bundle use_bite={inp.use_bite}, caller's spec use_bite={bool(extras['use_bite'])}"
        )
    if "frames" in extras and int(extras["frames"]) != inp.frames:
        raise SpecMismatchError(f"{where}: bundle windows have {inp.frames} frames, the caller's {extras['frames']}")
