"""What the format loaders share: diner-id checks, CSV reading, finding files named by diner id."""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

from sonnet_jax.data.errors import DataError, check_text_bytes
from sonnet_jax.spec import parse_diner_id

# Names that look like a diner id but are not one ("7_2", "007_2", "07_4"): ids read as numbers etc.
_ID_LIKE = re.compile(r"^\d+_\d+$")


def check_diner(name: str, where: str) -> tuple[str, int]:
    """`spec.parse_diner_id`, raising DataError naming `where`."""
    try:
        return parse_diner_id(name)
    except ValueError as e:
        raise DataError(f"{where}: {e} (ids must stay strings: '09_1', not '9_1')") from None


def read_csv(path: Path, what: str, **kw) -> pd.DataFrame:
    """A UTF-8 CSV as text columns (no NA conversion), raising DataError naming the file."""
    if not path.is_file():
        raise DataError(f"{path}: no such {what} file")
    check_text_bytes(path, f"{what} CSV")
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8", **kw)
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: empty {what} file") from None
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: {what} file is not UTF-8 text ({e})") from None
    except (pd.errors.ParserError, ValueError) as e:
        raise DataError(f"{path}: not a readable CSV ({e})") from None


def find_by_diner(root: Path, suffixes: tuple[str, ...], what: str, dirs: bool = False) -> dict[str, Path]:
    """Entries of `root` named '{diner_id}{suffix}' (or directories '{diner_id}' / '{diner_id}.mp4')."""
    if not root.is_dir():
        raise DataError(f"{root}: no such {what} directory")
    found: dict[str, Path] = {}
    for p in sorted(root.iterdir()):
        if p.name.startswith("."):
            continue
        if dirs:
            if not p.is_dir():
                continue
            stem = p.name[:-4] if p.name.endswith(".mp4") else p.name
        else:
            if not p.is_file() or p.suffix.lower() not in suffixes:
                continue
            stem = p.stem
        if not _ID_LIKE.match(stem):
            continue
        check_diner(stem, f"{p}: name")
        if stem in found:
            raise DataError(f"{root}: more than one {what} entry for diner {stem}: {found[stem].name}, {p.name}")
        found[stem] = p
    return found
