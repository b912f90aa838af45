"""The error every data reader raises, and the check every text reader makes first.

A `DataError` (a ValueError) names the file and the field it refuses; the CLI prints its message
without a traceback. Raised by the sessions directory (`session`), the events and label tables
(`events`, `labels`), the window cache (`windows`, `cache`) and the real formats (`formats/`).
"""

from __future__ import annotations

import os
from pathlib import Path


class DataError(ValueError):
    """Bad or damaged input; the message names the file and the problem."""


def check_text_bytes(path: Path, what: str, block: int = 1 << 20) -> None:
    """Refuse a CSV holding a NUL byte before any parser reads it: text never has one, and a damaged
    or sparse file of zeros would otherwise be parsed into one field as long as the file. Reads the
    file once, a block at a time, and stops at the first NUL (memory: one block)."""
    with open(path, "rb") as f:
        at = 0
        while chunk := f.read(block):
            k = chunk.find(b"\0")
            if k >= 0:
                raise DataError(
                    f"{path}: byte {at + k} of {os.fstat(f.fileno()).st_size} is a NUL byte: not a text {what} "
                    "(a damaged, truncated-then-extended or sparse file?)"
                )
            at += len(chunk)
