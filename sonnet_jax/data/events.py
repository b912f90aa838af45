"""The events table: one row per annotation, the input the labels and the bite features derive from.

Columns `session, diner, tier, start_ms, end_ms, value` (EVENT_COLUMNS), ids as text ("09",
"09_2"), times in whole ms. `check_events` is the one check every source and reader applies
(synthetic, ELAN imports, events.csv): whole non-negative ms, diner ids that parse and belong to
the row's session, no event twice, and no two food_lifted (or food_to_mouth) of one diner closer
than MIN_EVENT_GAP_MS.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError
from sonnet_jax.spec import parse_diner_id, shown

EVENT_COLUMNS = ("session", "diner", "tier", "start_ms", "end_ms", "value")


def empty_events() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype="int64" if c.endswith("_ms") else "object") for c in EVENT_COLUMNS})


def check_events(events: pd.DataFrame, source: str = "events") -> pd.DataFrame:
    missing = [c for c in EVENT_COLUMNS if c not in events.columns]
    if missing:
        raise DataError(f"{source}: missing column(s) {missing}; expected {list(EVENT_COLUMNS)}")
    ev = events.loc[:, list(EVENT_COLUMNS)].copy().reset_index(drop=True)  # row k: the k-th row given
    for c in ("session", "diner", "tier", "value"):
        ev[c] = ev[c].astype("object")
    bad = ev[~ev["session"].map(lambda s: isinstance(s, str) and len(s) == 2 and s.isdigit())]
    if len(bad):
        raise DataError(
            f"{source}: session ids must be 2-digit strings (read with dtype=str), got {shown(bad['session'].iloc[0])}"
        )
    ev["value"] = ev["value"].fillna("").astype(str)
    for c in ("start_ms", "end_ms"):  # whole, non-negative ms that float64 holds exactly; row k is CSV line k + 2
        v = pd.to_numeric(ev[c], errors="coerce").to_numpy(np.float64)
        bad = ~(np.isfinite(v) & (v >= 0) & (v == np.floor(v)) & (v < 2.0**53))
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{source}: row {k + 1} (line {k + 2} of a CSV), column {c!r}: {shown(str(ev[c].iloc[k]))} is not "
                "a whole, non-negative number of milliseconds"
            )
        ev[c] = v.astype("int64")
    _check_diners(ev, source)
    _refuse_duplicate_events(ev, source)
    _refuse_close_events(ev, source)
    return ev.sort_values(["session", "diner", "tier", "start_ms"], kind="stable").reset_index(drop=True)


def _row(k: int) -> str:
    return f"row {k + 1} (line {k + 2} of a CSV)"


def _check_diners(ev: pd.DataFrame, source: str) -> None:
    """Every diner id parses ("07_2") and belongs to its row's session."""
    for k, (sess, d) in enumerate(zip(ev["session"].to_numpy(), ev["diner"].to_numpy())):
        if isinstance(d, str) and len(d) == 4 and d[:2] == sess and d[2] == "_" and d[3] in "123":
            continue  # the common case, without the exception machinery
        try:
            s, _ = parse_diner_id(d)
        except ValueError as e:
            raise DataError(f"{source}: {_row(k)}, column 'diner': {e}") from None
        if s != sess:
            raise DataError(f"{source}: {_row(k)}: diner {shown(d)} is not in session {sess!r}")


def _refuse_duplicate_events(ev: pd.DataFrame, source: str) -> None:
    """No row twice, and no two events of one tier and diner at the same start: either would count
    one bite or lift twice (num_bites, the label table, replay's bites)."""
    for key, what in (
        (list(EVENT_COLUMNS), "repeats"),
        (["diner", "tier", "start_ms"], "starts at the same time as"),
    ):
        sub = ev.loc[:, key]
        dup = sub.duplicated(keep="first").to_numpy()
        if dup.any():
            k = int(np.flatnonzero(dup)[0])
            j = int(np.flatnonzero((sub == sub.iloc[k]).all(axis=1).to_numpy())[0])
            r, o = ev.iloc[k], ev.iloc[j]
            extra = "" if what == "repeats" else f" (end_ms {int(o['end_ms'])}, value {shown(o['value'])})"
            raise DataError(
                f"{source}: {_row(k)} {what} row {j + 1}{extra}: {r['tier']} of diner {shown(r['diner'])} at "
                f"{int(r['start_ms'])} ms (end_ms {int(r['end_ms'])}, value {shown(r['value'])}); an event may "
                "appear once"
            )


# The tiers that are counted (food_lifted: a positive window each; food_to_mouth: a bite in num_bites and
# time_since_last_bite) and the least time between two starts of one diner in one of them. HHCD's bite
# takes 1.8 +- 4.0 s from food_lifted to food_to_mouth, and 23.6 +- 39.8 s from lift to lift
# (shared/reference/hhcd.md): two lifts, or two bites, of one diner half a second apart are one
# action annotated twice, not two.
COUNTED_TIERS = ("food_lifted", "food_to_mouth")
MIN_EVENT_GAP_MS = 500


def _refuse_close_events(ev: pd.DataFrame, source: str) -> None:
    """No two events of one counted tier and diner starting less than MIN_EVENT_GAP_MS apart."""
    sub = ev[ev["tier"].isin(COUNTED_TIERS)]
    if not len(sub):
        return
    order = sub.sort_values(["diner", "tier", "start_ms"], kind="stable")
    same = (order["diner"].to_numpy()[1:] == order["diner"].to_numpy()[:-1]) & (
        order["tier"].to_numpy()[1:] == order["tier"].to_numpy()[:-1]
    )
    gap = np.diff(order["start_ms"].to_numpy())
    close = np.flatnonzero(same & (gap < MIN_EVENT_GAP_MS))
    if len(close):
        i = int(close[0])
        j, k = sorted((int(order.index[i]), int(order.index[i + 1])))
        a, b = ev.iloc[j], ev.iloc[k]
        raise DataError(
            f"{source}: {_row(k)} starts {abs(int(b['start_ms']) - int(a['start_ms']))} ms from row {j + 1}: "
            f"{a['tier']} of diner {shown(a['diner'])} at {int(a['start_ms'])} and {int(b['start_ms'])} ms; two "
            f"{' or '.join(COUNTED_TIERS)} events of one diner must start at least {MIN_EVENT_GAP_MS} ms apart "
            "(one action annotated twice would count twice)"
        )
