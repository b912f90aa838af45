"""ELAN annotation files (one .eaf per diner, read with pympi-ling) -> the events table (docs/formats.md)."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pandas as pd
import pympi  # pympi-ling

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.events import EVENT_COLUMNS, check_events
from sonnet_jax.data.formats.common import check_diner, find_by_diner

EAF_TIERS = (
    "mouth_open",
    "food_to_mouth",
    "food_entered",
    "food_lifted",
    "drink_to_mouth",
    "drink_entered",
    "drink_lifted",
    "napkin_to_mouth",
    "napkin_entered",
    "napkin_lifted",
    "disruption",
)
# "" (no value) is read as "empty" too.
FOOD_LIFTED_VALUES = ("fork", "knife", "spoon", "chopsticks", "hand", "empty")


def load_eaf(path: str | os.PathLike, diner: str, *, required_tiers: tuple[str, ...] = EAF_TIERS) -> pd.DataFrame:
    """One diner's ELAN .eaf -> events table (session, diner, tier, start_ms, end_ms, value).

    Only the tiers of EAF_TIERS are read (others, e.g. ELAN's 'default', are ignored); every tier of
    ``required_tiers`` must exist (the reference pipeline asserts all 11). Values are stripped;
    food_lifted values are lower-cased, '' becomes 'empty', and must be one of FOOD_LIFTED_VALUES.
    An annotation whose time slot is not defined in the file's TIME_ORDER, or has no time, is an error.
    """
    path = Path(path)
    session, _ = check_diner(diner, f"{path}: diner")
    if not path.is_file():
        raise DataError(f"{path}: no such .eaf file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pympi warns about unknown ELAN versions
            eaf = pympi.Elan.Eaf(str(path))
    except Exception as e:  # pympi raises a bare Exception (or KeyError/ValueError) on bad XML
        raise DataError(f"{path}: not a readable ELAN .eaf file ({type(e).__name__}: {e})") from None
    tiers = set(eaf.get_tier_names())
    missing = [t for t in required_tiers if t not in tiers]
    if missing:
        raise DataError(f"{path}: missing tier(s) {missing}; has {sorted(tiers)}")
    rows = []
    for tier in EAF_TIERS:
        if tier not in tiers:
            continue
        try:
            anns = eaf.get_annotation_data_for_tier(tier)
        except KeyError as e:
            raise DataError(
                f"{path}: tier {tier!r} refers to time slot or annotation {e.args[0]!r}, which the "
                "file does not define (dangling reference)"
            ) from None
        except (ValueError, TypeError, IndexError) as e:
            raise DataError(f"{path}: tier {tier!r} cannot be read ({type(e).__name__}: {e})") from None
        for ann in anns:
            start, end, value = ann[0], ann[1], ann[2]
            if start is None or end is None:
                raise DataError(f"{path}: tier {tier!r} has an annotation without a time (unaligned time slot)")
            start, end = int(start), int(end)
            if start < 0 or end < start:
                raise DataError(
                    f"{path}: tier {tier!r} annotation {start}-{end} ms: times must satisfy 0 <= start <= end"
                )
            value = "" if value is None else str(value).strip()
            if tier == "food_lifted":
                value = value.lower() or "empty"
                if value not in FOOD_LIFTED_VALUES:
                    raise DataError(
                        f"{path}: food_lifted annotation at {start} ms has value {value!r}; "
                        f"expected one of {list(FOOD_LIFTED_VALUES)} (or empty)"
                    )
            rows.append((session, diner, tier, start, end, value))
    seen: dict[tuple[str, int], tuple[int, str]] = {}
    for _, _, tier, start, end, value in rows:  # one annotation per tier and start: a bite counts once
        if (tier, start) in seen:
            e0, v0 = seen[(tier, start)]
            kind = "a duplicate annotation" if (e0, v0) == (end, value) else "two annotations at one start"
            raise DataError(
                f"{path}: tier {tier!r} has two annotations starting at {start} ms ({start}-{e0} ms {v0!r} "
                f"and {start}-{end} ms {value!r}: {kind}); remove one in ELAN"
            )
        seen[(tier, start)] = (end, value)
    ev = pd.DataFrame(rows, columns=list(EVENT_COLUMNS))
    if not len(ev):
        ev = ev.astype({"start_ms": "int64", "end_ms": "int64"})
    return check_events(ev, str(path))


def find_eaf_files(eaf_root: str | os.PathLike) -> dict[str, Path]:
    """``eaf_root/{diner_id}.eaf`` -> {diner_id: path}. A near-miss name ('7_2.eaf') is an error."""
    return find_by_diner(Path(eaf_root), (".eaf",), "ELAN")
