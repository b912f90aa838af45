"""Deployment bundles: reading (and verifying) what ``sonnet_jax.deploy.export`` writes. NumPy only.

A bundle is a directory::

    BUNDLE/manifest.json        what the model is and expects (see docs/deploy.md), the sha256 and
                                size of every other file, and ``manifest_sha256`` over its own content
    BUNDLE/weights.safetensors  parameters and BN statistics ("params/conv_a1/kernel",
                                "batch_stats/bn_x1/mean", ...) and the input scaler ("scaler/lo",
                                "scaler/hi", (3, W) per diner slot target/left/right)
    BUNDLE/model.onnx           optional (``export --onnx``): the same model as an ONNX graph, inputs
                                target/left/right (B, T, W) cleaned and unscaled, bite (B, 2); output
                                logit (B,); the scaler is inside the graph (manifest field ``onnx``)

``load_bundle`` refuses a bundle it cannot trust, before any prediction:

- an unknown format or version, a manifest edited after export (``manifest_sha256``);
- a listed file that is not a plain file name inside the bundle folder (``..``, a path, an
  absolute path, a symbolic link), missing, of another size or checksum than the manifest says;
- a manifest field that is missing, of the wrong type or out of range (``check_manifest``: e.g. a
  decision threshold outside [0.1, 0.9], a non-positive fps or sampling period);
- a tensor missing, extra, of another dtype than float32 or of another shape than the manifest's
  model config implies (``sonnet_jax.runtime.models.expected_shapes``), non-finite weights or
  scaler, a negative BN variance;
- an ONNX graph holding non-finite or external tensors (``sonnet_jax.runtime.graph``); the graph's
  output is checked against the numpy forward when a ``Predictor`` runs it (``backend="onnx"``);
- a feature layout different from the caller's (``expected_spec``).

The digest catches accidents, not edits: anyone can recompute it, so every field is checked on
its own. Files are read once: the bytes that were checksummed are the bytes that are used.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .graph import CHECK_WINDOWS, graph_tensor_problem
from .models import MODEL_NAMES, expected_shapes, small_input_rules, sonnet_filters

FORMAT = "sonnet-jax-bundle"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.safetensors"
ONNX = "model.onnx"
ONNX_INPUTS = ("target", "left", "right", "bite")
ONNX_OUTPUT = "logit"
THRESHOLD_RANGE = (0.1, 0.9)  # a decision threshold outside this is close to always / never feed
FILE_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")  # a plain name: no folder, no "..", no "/"

_DTYPES = {
    "F16": "<f2",
    "F32": "<f4",
    "F64": "<f8",
    "I8": "i1",
    "I16": "<i2",
    "I32": "<i4",
    "I64": "<i8",
    "U8": "u1",
    "U16": "<u2",
    "U32": "<u4",
    "U64": "<u8",
    "BOOL": "?",
}
_DTYPE_NAMES = {np.dtype(v).str: k for k, v in _DTYPES.items()}


class BundleError(ValueError):
    """A bundle that cannot be trusted or used; the message names the file and the problem."""


class SpecMismatchError(BundleError):
    """The caller's feature layout differs from the bundle's."""


# ------------------------------------------------------------------------------------------ safetensors


def read_safetensors(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of a .safetensors file, read with numpy only."""
    path = Path(path)
    return parse_safetensors(path.read_bytes(), path)


def parse_safetensors(data: bytes, path: str | os.PathLike = "<bytes>") -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """(tensors, metadata) of the bytes of a .safetensors file; ``path`` names it in errors."""
    if len(data) < 8:
        raise BundleError(f"{path}: not a safetensors file (only {len(data)} bytes)")
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8:
        raise BundleError(f"{path}: not a safetensors file (header of {n} bytes in a {len(data)}-byte file)")
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{path}: unreadable safetensors header ({e})") from None
    if not isinstance(header, dict):
        raise BundleError(f"{path}: unreadable safetensors header (not a JSON object)")
    meta = header.pop("__metadata__", {}) or {}
    if not isinstance(meta, dict):
        raise BundleError(f"{path}: safetensors __metadata__ is not a JSON object")
    body = memoryview(data)[8 + n :]
    out = {}
    for name, info in header.items():
        try:
            dt = np.dtype(_DTYPES[info["dtype"]])
            offs, shape = info["data_offsets"], info["shape"]
            if not (isinstance(offs, list) and len(offs) == 2 and isinstance(shape, list)):
                raise ValueError
            if not all(_is_int(v) and v >= 0 for v in offs + shape):  # whole numbers, not 2.5 or true
                raise ValueError
            a, b = offs
            shape = tuple(shape)
        except (KeyError, TypeError, ValueError):
            raise BundleError(f"{path}: bad safetensors entry for tensor {name!r}: {info!r}") from None
        nbytes = dt.itemsize * math.prod(shape)  # exact (Python integers): a huge shape cannot wrap around
        if nbytes > len(body) or max(shape, default=0) > 2**62:
            raise BundleError(
                f"{path}: tensor {name!r} has shape {list(shape)} ({nbytes} bytes), more than the file's "
                f"{len(body)} data bytes: a damaged or forged header"
            )
        if not 0 <= a <= b <= len(body) or (b - a) != nbytes:
            raise BundleError(
                f"{path}: tensor {name!r} has offsets {a}..{b} that do not fit its shape {shape} "
                f"or the file ({len(body)} data bytes)"
            )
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
    scaler_lo: np.ndarray  # (3, W) per diner slot (target, left, right)
    scaler_hi: np.ndarray
    onnx_bytes: bytes | None = None  # the verified ONNX graph, when the bundle has one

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

    @property
    def scaler_eps(self) -> float:
        return float(self.manifest["scaler"].get("eps", 1e-6))

    @property
    def has_onnx(self) -> bool:
        return self.onnx_bytes is not None

    def full_frame_columns(self) -> list[int]:
        """Indices of the kept columns within a full extractor frame."""
        offs, o = {}, 0
        for name, w in self.full_frame_groups:
            offs[name] = (o, o + w)
            o += w
        return [c for name, _ in self.groups for c in range(*offs[name])]


# ------------------------------------------------------------------------------------------ manifest checks


def _field(manifest: dict, dotted: str, where: Path):
    node = manifest
    for k in dotted.split("."):
        if not isinstance(node, dict) or k not in node:
            raise BundleError(f"{where}: manifest lacks {dotted!r} (not a sonnet-jax bundle, or a damaged one)")
        node = node[k]
    return node


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int(manifest: dict, dotted: str, where: Path, lo: int | None = None, hi: int | None = None) -> int:
    v = _field(manifest, dotted, where)
    if not _is_int(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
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


def _check_config(manifest: dict, where: Path) -> None:
    name = _field(manifest, "model.name", where)
    if name not in MODEL_NAMES:
        raise BundleError(f"{where}: unknown model {name!r} in 'model.name'; this runtime knows {list(MODEL_NAMES)}")
    if not isinstance(_field(manifest, "model.config", where), dict):
        raise BundleError(f"{where}: manifest field 'model.config' must be an object")
    gamma = _int(manifest, "model.config.gamma", where, 0, 100_000)
    if _int(manifest, "model.gamma", where, 0, 100_000) != gamma:
        raise BundleError(
            f"{where}: 'model.gamma' ({manifest['model']['gamma']}) differs from 'model.config.gamma' ({gamma})"
        )
    bs = _field(manifest, "model.config.bite_scale", where)
    if not (isinstance(bs, list) and len(bs) == 2 and all(_is_num(v) and math.isfinite(v) and v > 0 for v in bs)):
        raise BundleError(f"{where}: 'model.config.bite_scale' must be two finite positive numbers, got {bs!r}")
    _num(manifest, "architecture.bn_eps", where, 0.0, 1.0, lo_open=True)
    width = _int(manifest, "inputs.width", where, 1)
    arch = manifest["architecture"]
    if "sonnet" in name:
        w = _num(manifest, "model.config.w", where, 0.0, 64.0, lo_open=True)
        k, pool = small_input_rules(width)
        if arch.get("kernel", k) != k or arch.get("pool", pool) != pool:
            raise BundleError(
                f"{where}: 'architecture' kernel/pool {arch.get('kernel')}/{arch.get('pool')} differ "
                f"from the model's rule for {width} features ({k}/{pool})"
            )
        if "filters" in arch and arch["filters"] != list(sonnet_filters(w)):
            raise BundleError(
                f"{where}: 'architecture.filters' {arch['filters']} differ from w = {w:g} ({list(sonnet_filters(w))})"
            )
    else:
        _int(manifest, "model.config.tcn_filters", where, 1, 100_000)
        _int(manifest, "model.config.tcn_kernel", where, 1, 1000)
        d = _field(manifest, "model.config.tcn_dilations", where)
        if not (isinstance(d, list) and d and all(_is_int(v) and 1 <= v <= 100_000 for v in d)):
            raise BundleError(
                f"{where}: 'model.config.tcn_dilations' must be a non-empty list of positive integers, got {d!r}"
            )


def _check_inputs(manifest: dict, where: Path) -> None:
    def layout(dotted):
        v = _field(manifest, dotted, where)
        if not (
            isinstance(v, list)
            and v
            and all(
                isinstance(g, dict) and isinstance(g.get("name"), str) and _is_int(g.get("width")) and g["width"] >= 1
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


def check_manifest(manifest: dict, where: Path) -> None:
    """Every field the runtime reads: present, of its type and in range (BundleError naming it)."""
    _check_inputs(manifest, where)
    _check_config(manifest, where)
    _bool(manifest, "scaler.applied", where)
    if "eps" in manifest["scaler"]:
        _num(manifest, "scaler.eps", where, 0.0, 1.0, lo_open=True)
    lo, hi = THRESHOLD_RANGE
    _num(manifest, "decision.threshold", where, lo, hi)
    _num(manifest, "robot.time_since_last_bite_factor", where, 0.0, 1.0, lo_open=True)
    _num(manifest, "robot.sample_every_s", where, 1e-3, 600.0)  # as the streaming predictor's bounds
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
            and _is_int(info.get("bytes"))
            and info["bytes"] >= 0
        ):
            raise BundleError(f"{where}: 'files' entry {name!r} needs a 64-hex 'sha256' and an integer 'bytes'")
    tensors = _field(manifest, "tensors", where)
    if not isinstance(tensors, dict) or not all(
        isinstance(v, list) and all(_is_int(d) and d >= 0 for d in v) for v in tensors.values()
    ):
        raise BundleError(f"{where}: 'tensors' must map tensor names to shapes (lists of integers)")
    if "onnx" in manifest:
        o = manifest["onnx"]
        if not isinstance(o, dict) or o.get("file") not in files:
            raise BundleError(
                f"{where}: 'onnx.file' must name a file listed in 'files', got "
                f"{o.get('file') if isinstance(o, dict) else o!r}"
            )
        if o.get("inputs") != list(ONNX_INPUTS) or o.get("output") != ONNX_OUTPUT:
            raise BundleError(
                f"{where}: 'onnx' inputs/output must be {list(ONNX_INPUTS)} / {ONNX_OUTPUT!r}, got "
                f"{o.get('inputs')!r} / {o.get('output')!r}"
            )
        if o.get("includes_scaler") is not True:
            raise BundleError(f"{where}: 'onnx.includes_scaler' must be true (the graph takes unscaled windows)")
        if "check_logits" in o:
            z = o["check_logits"]
            if not (
                isinstance(z, list) and len(z) == CHECK_WINDOWS and all(_is_num(v) and math.isfinite(v) for v in z)
            ):
                raise BundleError(
                    f"{where}: 'onnx.check_logits' must be {CHECK_WINDOWS} finite numbers (the numpy forward's "
                    f"logits on the check windows), got {z!r}"
                )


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


def _check_tensors(flat: dict[str, np.ndarray], manifest: dict, wpath: Path, mpath: Path) -> None:
    inp = manifest["inputs"]
    want = expected_shapes(
        manifest["model"]["name"],
        manifest["model"]["config"],
        frames=inp["window_frames"],
        width=inp["width"],
        use_bite=inp["use_bite"],
    )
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
        raise BundleError(
            f"{wpath}: tensors do not match {manifest['model']['name']} with the manifest's config: " + "; ".join(parts)
        )
    listed = {k: tuple(v) for k, v in manifest["tensors"].items()}
    if listed != have:
        diff = sorted(set(listed.items()) ^ set(have.items()))[:4]
        raise BundleError(f"{mpath}: 'tensors' differs from {WEIGHTS}: {diff}")
    for k, v in sorted(flat.items()):
        if v.dtype != np.float32:
            raise BundleError(f"{wpath}: tensor {k!r} is {v.dtype}, expected float32")
        if not np.isfinite(v).all():
            n = int((~np.isfinite(v)).sum())
            raise BundleError(f"{wpath}: tensor {k!r} holds {n} non-finite value(s) (NaN or Inf); refusing the bundle")
        if k.endswith("/var") and (v < 0).any():
            raise BundleError(f"{wpath}: BN variance {k!r} has negative values; refusing the bundle")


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
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise BundleError(
            f"{mpath}: format {manifest.get('format') if isinstance(manifest, dict) else None!r}, expected {FORMAT!r}"
        )
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise BundleError(
            f"{mpath}: bundle format version {version!r}; this runtime reads version {FORMAT_VERSION} "
            "(re-export the run with this sonnet-jax version)"
        )
    want = manifest.get("manifest_sha256")
    if want != manifest_digest(manifest):
        raise BundleError(
            f"{mpath}: manifest checksum mismatch: the manifest was modified after export "
            "(or is damaged); refusing to use it"
        )
    check_manifest(manifest, mpath)
    files = manifest["files"]
    data = {name: _read_listed(path, name, info) for name, info in sorted(files.items())}
    flat, _ = parse_safetensors(data[WEIGHTS], path / WEIGHTS)
    _check_tensors(flat, manifest, path / WEIGHTS, mpath)
    params, stats = unflatten(flat, "params"), unflatten(flat, "batch_stats")
    onnx = data[manifest["onnx"]["file"]] if "onnx" in manifest else None
    if onnx is not None:
        check_graph_tensors(onnx, path / manifest["onnx"]["file"])
    b = Bundle(
        path=path,
        manifest=manifest,
        params=params,
        batch_stats=stats,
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
        from sonnet_jax.spec import FEATURE_GROUPS  # pure python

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
        raise SpecMismatchError(
            f"{where}: feature groups differ: the bundle expects {[n for n, _ in have]} in this "
            f"order, the caller sends {[n for n, _ in layout]}"
        )
    for (n, w), (_, wb) in zip(layout, have):
        if w != wb:
            raise SpecMismatchError(f"{where}: feature group {n!r} is {wb} wide in the bundle, the caller's is {w}")
    if "fps" in extras and abs(float(extras["fps"]) - bundle.fps) > 1e-9:
        raise SpecMismatchError(
            f"{where}: the bundle's windows are at {bundle.fps:g} fps, the caller's spec at "
            f"{float(extras['fps']):g} fps (the streaming predictor resamples; batch windows "
            "must be at the bundle's rate)"
        )
    if "use_bite" in extras and bool(extras["use_bite"]) != bundle.use_bite:
        raise SpecMismatchError(
            f"{where}: bundle use_bite={bundle.use_bite}, caller's spec use_bite={bool(extras['use_bite'])}"
        )
    if "frames" in extras and int(extras["frames"]) != bundle.frames:
        raise SpecMismatchError(f"{where}: bundle windows have {bundle.frames} frames, the caller's {extras['frames']}")
