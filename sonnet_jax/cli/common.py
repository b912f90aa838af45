"""Helpers shared by the command modules."""
from __future__ import annotations

PRESETS = ("tiny", "quick", "paper")


def csv_list(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip()) if s else ()
