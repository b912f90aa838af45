"""Deployment bundles: reading (and verifying) what ``sonnet_jax.deploy.export`` writes. NumPy only.

A bundle is a directory::

    BUNDLE/manifest.json        what the model is and expects (see docs/deploy.md), the sha256 of
                                every other file, and ``manifest_sha256`` over its own content
    BUNDLE/weights.safetensors  parameters and BN statistics ("params/conv_a1/kernel",
                                "batch_stats/bn_x1/mean", ...) and the input scaler ("scaler/lo",
                                "scaler/hi", (3, W) per diner slot target/left/right)

``load_bundle`` refuses a bundle it cannot trust: an unknown format or version, a file whose
checksum differs from the manifest's, a manifest edited after export, missing tensors, or a
feature layout different from the caller's.
"""
from __future__ import annotations

import hashlib
import json
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "sonnet-jax-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"

_DTYPES = {"F16": "<f2", "F32": "<f4", "F64": "<f8", "I8": "i1", "I16": "<i2", "I32": "<i4", "I64": "<i8",
           "U8": "u1", "U16": "<u2", "U32": "<u4", "U64": "<u8", "BOOL": "?"}
_DTYPE_NAMES = {np.dtype(v).str: k for k, v in _DTYPES.items()}


class BundleError(ValueError):
    """A bundle that cannot be trusted or used; the message names the file and the problem."""


class SpecMismatchError(BundleError):
    """The caller's feature layout differs from the bundle's."""


# ------------------------------------------------------------------------------------------ safetensors


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a .safetensors file, read with numpy only."""
    path = Path(path)
    data = path.read_bytes()
    if len(data) < 8:
        raise BundleError(f"{path}: not a safetensors file (only {len(data)} bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise BundleError(f"{path}: not a safetensors file (header of {n} bytes in a {len(data)}-byte file)")
    try:
        header = json.loads(data[8:8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{path}: unreadable safetensors header ({e})") from None
    meta = header.pop("__metadata__", {}) or {}
    body = memoryview(data)[8 + n:]
    out = {}
    for name, info in header.items():
        try:
            dt = np.dtype(_DTYPES[info["dtype"]])
            a, b = (int(v) for v in info["data_offsets"])
            shape = tuple(int(s) for s in info["shape"])
        except (KeyError, TypeError, ValueError):
            raise BundleError(f"{path}: bad safetensors entry for tensor {name!r}: {info!r}") from None
        if not 0 <= a <= b <= len(body) or (b - a) != dt.itemsize * int(np.prod(shape, dtype=np.int64)):
            raise BundleError(f"{path}: tensor {name!r} has offsets {a}..{b} that do not fit its shape {shape} "
                              f"or the file ({len(body)} data bytes)")
        out[name] = np.frombuffer(body[a:b], dtype=dt).reshape(shape).copy()
    return out, {str(k): str(v) for k, v in meta.items()}


def write_safetensors(path: str | os.PathLike, tensors: dict[str, np.ndarray], metadata: dict | None = None) -> None:
    """Write a .safetensors file (standard layout: sorted names, 8-byte aligned header)."""
    header, offset, blobs = {}, 0, []
    for name in sorted(tensors):
        arr = np.ascontiguousarray(tensors[name])
        arr = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
        key = _DTYPE_NAMES.get(arr.dtype.str)
        if key is None:
            raise ValueError(f"write_safetensors: unsupported dtype {arr.dtype} of tensor {name!r}")
        raw = arr.tobytes()
        header[name] = {"dtype": key, "shape": list(arr.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as fh:
        fh.write(struct.pack("<Q", len(h)))
        fh.write(h)
        for raw in blobs:
            fh.write(raw)


def unflatten(flat: dict[str, np.ndarray], prefix: str) -> dict:
    """{"params/conv_a1/kernel": a, ...} -> {"conv_a1": {"kernel": a}} for ``prefix`` "params"."""
    out: dict = {}
    for key, value in flat.items():
        parts = key.split("/")
        if parts[0] != prefix:
            continue
        node = out
        for p in parts[1:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = value
    return out


def flatten(tree: dict, prefix: str) -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}/{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key))
        else:
            out[key] = np.asarray(v)
    return out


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


# ------------------------------------------------------------------------------------------ the bundle


@dataclass
class Bundle:
    """A verified bundle: its manifest, weights (numpy) and the derived input description."""

    path: Path
    manifest: dict
    params: dict
    batch_stats: dict
    scaler_lo: np.ndarray      # (3, W) per diner slot (target, left, right)
    scaler_hi: np.ndarray

    @property
    def model_name(self) -> str:
        return self.manifest["model"]["name"]

    @property
    def model_config(self) -> dict:
        return self.manifest["model"]["config"]

    @property
    def groups(self) -> list[tuple[str, int]]:
        """Per-diner frame layout, in column order: [(group, width), ...]."""
        return [(g["name"], int(g["width"])) for g in self.manifest["inputs"]["groups"]]

    @property
    def width(self) -> int:
        return int(self.manifest["inputs"]["width"])

    @property
    def full_frame_groups(self) -> list[tuple[str, int]]:
        """The extractor's complete frame layout the kept groups are selected from."""
        return [(g["name"], int(g["width"])) for g in self.manifest["inputs"]["full_frame"]]

    @property
    def fps(self) -> float:
        return float(self.manifest["inputs"]["fps"])

    @property
    def frames(self) -> int:
        return int(self.manifest["inputs"]["window_frames"])

    @property
    def window_seconds(self) -> float:
        return float(self.manifest["inputs"]["window_seconds"])

    @property
    def use_bite(self) -> bool:
        return bool(self.manifest["inputs"]["use_bite"])

    @property
    def gamma(self) -> int:
        return int(self.manifest["model"]["gamma"])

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

    def full_frame_columns(self) -> list[int]:
        """Indices of the kept columns within a full extractor frame."""
        offs, o = {}, 0
        for name, w in self.full_frame_groups:
            offs[name] = (o, o + w)
            o += w
        return [c for name, _ in self.groups for c in range(*offs[name])]


def _require(manifest: dict, path: Path, *keys: str) -> None:
    for dotted in keys:
        node = manifest
        for k in dotted.split("."):
            if not isinstance(node, dict) or k not in node:
                raise BundleError(f"{path}: manifest lacks {dotted!r} (not a sonnet-jax bundle, or a damaged one)")
            node = node[k]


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
        manifest = json.loads(mpath.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{mpath}: unreadable manifest ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(f"{mpath}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}, "
                          f"expected {FORMAT!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleError(f"{mpath}: bundle format version {version!r}; this runtime reads version {FORMAT_VERSION} "
                          "(re-export the run with this sonnet-jax version)")
    want = manifest.get("manifest_sha256")
    if want != manifest_digest(manifest):
        raise BundleError(f"{mpath}: manifest checksum mismatch: the manifest was modified after export "
                          "(or is damaged); refusing to use it")
    _require(manifest, mpath, "files", "model.name", "model.config", "model.gamma", "inputs.groups", "inputs.width",
             "inputs.fps", "inputs.window_frames", "inputs.use_bite", "decision.threshold",
             "robot.time_since_last_bite_factor", "scaler.applied")
    files = manifest["files"]
    if WEIGHTS not in files:
        raise BundleError(f"{mpath}: lists no {WEIGHTS}")
    for name, info in sorted(files.items()):
        fp = path / name
        if not fp.is_file():
            raise BundleError(f"{fp}: missing (listed in {MANIFEST})")
        got = file_sha256(fp)
        if got != info.get("sha256"):
            raise BundleError(f"{fp}: checksum mismatch (sha256 {got[:16]}..., manifest says "
                              f"{str(info.get('sha256'))[:16]}...): the file was modified or damaged; refusing to use it")
    flat, _ = read_safetensors(path / WEIGHTS)
    params, stats = unflatten(flat, "params"), unflatten(flat, "batch_stats")
    if not params:
        raise BundleError(f"{path / WEIGHTS}: holds no 'params/...' tensors")
    b = Bundle(path=path, manifest=manifest, params=params, batch_stats=stats,
               scaler_lo=flat.get("scaler/lo"), scaler_hi=flat.get("scaler/hi"))
    if b.model_name not in ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn"):
        raise BundleError(f"{mpath}: unknown model {b.model_name!r}")
    if sum(w for _, w in b.groups) != b.width:
        raise BundleError(f"{mpath}: group widths {b.groups} do not add up to the width {b.width}")
    if b.scaler_lo is None or b.scaler_hi is None or b.scaler_lo.shape != (3, b.width) \
            or b.scaler_hi.shape != (3, b.width):
        raise BundleError(f"{path / WEIGHTS}: scaler/lo and scaler/hi must be (3, {b.width})")
    if expected_spec is not None:
        check_spec(b, expected_spec)
    return b


def _spec_layout(expected) -> tuple[list[tuple[str, int]], dict]:
    """(layout, extras) from a FeatureSpec, its dict, or [(group, width), ...]."""
    if hasattr(expected, "groups") and hasattr(expected, "fps"):
        from sonnet_jax.spec import FEATURE_GROUPS  # pure python
        widths = dict(FEATURE_GROUPS)
        return [(g, widths[g]) for g in expected.groups], {"fps": float(expected.fps),
                                                           "use_bite": bool(expected.use_bite),
                                                           "frames": int(expected.frames)}
    if isinstance(expected, dict):
        groups = expected.get("groups")
        if groups is None:
            raise ValueError(f"expected_spec dict needs 'groups', got keys {sorted(expected)}")
        if groups and isinstance(groups[0], dict):
            layout = [(g["name"], int(g["width"])) for g in groups]
        elif "widths" in expected:
            layout = [(g, int(expected["widths"][g])) for g in groups]
        else:
            from sonnet_jax.spec import FEATURE_GROUPS
            widths = dict(FEATURE_GROUPS)
            layout = [(g, widths[g]) for g in groups]
        extras = {k: expected[k] for k in ("fps", "use_bite", "frames") if k in expected}
        return layout, extras
    layout = [(str(n), int(w)) for n, w in expected]
    return layout, {}


def check_spec(bundle: Bundle, expected) -> None:
    """Raise SpecMismatchError naming the difference between the caller's layout and the bundle's."""
    layout, extras = _spec_layout(expected)
    have = bundle.groups
    where = bundle.path / MANIFEST
    if [n for n, _ in layout] != [n for n, _ in have]:
        raise SpecMismatchError(f"{where}: feature groups differ: the bundle expects {[n for n, _ in have]} in this "
                                f"order, the caller sends {[n for n, _ in layout]}")
    for (n, w), (_, wb) in zip(layout, have):
        if w != wb:
            raise SpecMismatchError(f"{where}: feature group {n!r} is {wb} wide in the bundle, the caller's is {w}")
    if "fps" in extras and abs(float(extras["fps"]) - bundle.fps) > 1e-9:
        raise SpecMismatchError(f"{where}: the bundle's windows are at {bundle.fps:g} fps, the caller's spec at "
                                f"{float(extras['fps']):g} fps (the streaming predictor resamples; batch windows "
                                "must be at the bundle's rate)")
    if "use_bite" in extras and bool(extras["use_bite"]) != bundle.use_bite:
        raise SpecMismatchError(f"{where}: bundle use_bite={bundle.use_bite}, caller's spec "
                                f"use_bite={bool(extras['use_bite'])}")
    if "frames" in extras and int(extras["frames"]) != bundle.frames:
        raise SpecMismatchError(f"{where}: bundle windows have {bundle.frames} frames, the caller's {extras['frames']}")
