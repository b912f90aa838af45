"""The safetensors codec of the bundle's weights, in numpy only (no safetensors package, no pickle).

    tensors, metadata = read_safetensors("BUNDLE/weights.safetensors")
    write_safetensors(path, {"params/out/kernel": a, ...}, {"format": ...})

The reader refuses a damaged or forged file with a :class:`BundleError` naming it: a header that
is not a JSON object, an entry whose shape is not a list of whole numbers, offsets that do not fit
the shape or the file, a byte count (computed exactly, so that 2^32 x 2^32 x 4 cannot wrap around
to 0) beyond the file, tensors whose bytes overlap or data bytes that belong to no tensor.
``flatten``/``unflatten`` convert between nested dicts and the flat ``"params/conv_a1/kernel"``
names a bundle stores.
"""

from __future__ import annotations

import json
import math
import os
import struct
from pathlib import Path

import numpy as np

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


def is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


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
    out, spans = {}, []
    for name, info in header.items():
        try:
            dt = np.dtype(_DTYPES[info["dtype"]])
            offs, shape = info["data_offsets"], info["shape"]
            if not (isinstance(offs, list) and len(offs) == 2 and isinstance(shape, list)):
                raise ValueError
            if not all(is_int(v) and v >= 0 for v in offs + shape):  # whole numbers, not 2.5 or true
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
        spans.append((a, b, name))
        out[name] = np.frombuffer(body[a:b], dtype=dt).reshape(shape).copy()
    # every data byte belongs to exactly one tensor, as safetensors itself requires: no overlaps, no holes
    end, last = 0, None
    for a, b, name in sorted(spans):
        if a < end:
            raise BundleError(
                f"{path}: tensor {name!r} has offsets {a}..{b} that overlap tensor {last!r} (which ends at {end}): "
                "a damaged or forged header"
            )
        end, last = max(end, b), name if b > a else last
    end = 0
    for a, b, _ in sorted(spans):
        if a != end:
            raise BundleError(f"{path}: bytes {end}..{a} belong to no tensor: a damaged or forged header")
        end = b
    if end != len(body):
        raise BundleError(f"{path}: bytes {end}..{len(body)} belong to no tensor: a damaged or forged header")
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
