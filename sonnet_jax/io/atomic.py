"""Atomic file writes (a temporary sibling, then one rename): a killed process never leaves half a file."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np


def jsonable(o):
    """Dataclasses, tuples and numpy scalars as plain JSON values."""
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return {k: jsonable(v) for k, v in dataclasses.asdict(o).items()}
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    return o


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_text(path: str | os.PathLike, text: str) -> None:
    path = Path(path)
    tmp = _tmp(path)
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    tmp = _tmp(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json(path: str | os.PathLike, obj) -> None:
    write_text(path, json.dumps(jsonable(obj), indent=2, sort_keys=True, allow_nan=True))


def write_csv(path: str | os.PathLike, df, index: bool = False) -> None:
    path = Path(path)
    tmp = _tmp(path)
    df.to_csv(tmp, index=index, lineterminator="\n")
    os.replace(tmp, path)
