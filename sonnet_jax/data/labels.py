"""Positive/negative windows from food_lifted events, and the reference label table.

Label table (CSV, the reference pipeline's format): an unnamed row index, then
`Name` ("01_1"), `Session Number` ("01"), `Person Number` (1-3), `Start Frame`
(30 fps index of the window's first frame; negative rows are dropped), `label` (1/0).

Windows (hhcd.md): a positive is the window that ends where a food_lifted
annotation starts. A negative lies between two consecutive food_lifted events of
the same diner: one per gap, starting one window after the earlier event, only
where it also ends at least one window before the later event (gap >= 3 windows),
so it is away from both. This reading reproduces HHCD's totals (6,830 positives,
2,486 negatives, 73 % positive); filling long gaps with a negative every window
would give about 33 % positive on HHCD's gap distribution. `negatives_per_gap`
other than 1 ("all" = every window that fits) is available for experiments.

Placement (`negative_start`): "reference" starts the negative(s) one window after the earlier
event, as the reference does. Every such negative then has `time_since_last_bite` = 12 s exactly
at its last frame, which a nonlinear model reads off the bite features alone (on the synthetic
quick preset a gradient-boosted classifier on the two bite features reached nMCC 0.997).
"random" keeps the same count and spacing but shifts them by a seeded uniform offset within the
gap's free span, so a negative's time since the last bite is spread over [12 s, gap - 6 s]. The
synthetic generator uses "random" (docs/synthetic.md); real data defaults to "reference".
"""
from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.session import DataError
from sonnet_jax.spec import SOURCE_FPS, WINDOW_SECONDS, parse_diner_id

LABEL_COLUMNS = ("Name", "Session Number", "Person Number", "Start Frame", "label")


def derive_labels(events: pd.DataFrame, *, fps: float = SOURCE_FPS, window_seconds: float = WINDOW_SECONDS,
                  n_frames: dict[str, int] | None = None, negatives_per_gap: int | str = 1,
                  negative_start: str = "reference", seed: int = 0) -> pd.DataFrame:
    """Label table from an events table (columns session, diner, tier, start_ms, ...).

    `n_frames` (session -> frames at `fps`) drops windows that run past the recording's end.
    `negative_start` "reference" | "random" (module docstring); `seed` drives "random" (per diner).
    """
    if negative_start not in ("reference", "random"):
        raise ValueError(f"negative_start must be 'reference' or 'random', got {negative_start!r}")
    if negatives_per_gap != "all" and (not isinstance(negatives_per_gap, (int, np.integer)) or negatives_per_gap < 0):
        raise ValueError(f"negatives_per_gap must be an int >= 0 or 'all', got {negatives_per_gap!r}")
    win = int(round(window_seconds * fps))
    limit = float("inf") if negatives_per_gap == "all" else int(negatives_per_gap)
    rows = []
    lifted = events[events["tier"] == "food_lifted"]
    for diner, ev in lifted.groupby("diner", sort=True):
        session, pos = parse_diner_id(diner)
        rng = np.random.default_rng([int(seed), zlib.crc32(str(diner).encode())])
        frames = np.sort(np.round(ev["start_ms"].to_numpy(np.float64) / 1000.0 * fps).astype(np.int64))
        for f in frames:
            rows.append((diner, session, pos, int(f - win), 1))
        for f1, f2 in zip(frames[:-1], frames[1:]):
            # n negatives one window apart in [f1 + win, f2 - win]: the k-th starts at f1 + k * win
            n = 0
            while n + 1 <= limit and f1 + win * (n + 1) + win <= f2 - win:
                n += 1
            if n == 0:
                continue
            slack = int((f2 - win) - (f1 + win * n + win))  # frames the block can move right
            off = int(rng.integers(0, slack + 1)) if negative_start == "random" else 0
            for k in range(1, n + 1):
                rows.append((diner, session, pos, int(f1 + win * k + off), 0))
    df = pd.DataFrame(rows, columns=list(LABEL_COLUMNS))
    df = df[df["Start Frame"] >= 0]
    if n_frames is not None:
        limit = df["Session Number"].map(n_frames)
        if limit.isna().any():
            raise DataError(f"events name session(s) without features: {sorted(df.loc[limit.isna(), 'Session Number'].unique())}")
        df = df[df["Start Frame"] + win <= limit]
    df = df.sort_values(["Name", "Start Frame", "label"], kind="stable").reset_index(drop=True)
    df["Person Number"] = df["Person Number"].astype("int64")
    return df


def read_label_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a reference label table. Ids stay strings; negative start frames are dropped."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such label table")
    try:
        df = pd.read_csv(path, index_col=0, dtype={"Name": str, "Session Number": str}, keep_default_na=False)
    except pd.errors.ParserError as e:
        raise DataError(f"{path}: not a readable CSV ({e})") from e
    except pd.errors.EmptyDataError as e:
        raise DataError(f"{path}: empty file") from e
    missing = [c for c in LABEL_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; expected {list(LABEL_COLUMNS)} after an unnamed index")
    sess = df["Session Number"].astype(str)
    bad = ~sess.str.fullmatch(r"\d\d")
    if bad.any():
        raise DataError(f"{path}: 'Session Number' must be a zero-padded 2-digit string like '09', got "
                        f"{sess[bad].iloc[0]!r} (row {df.index[bad][0]}); was the file saved with ids as numbers?")
    for name in df["Name"].unique():
        try:
            parse_diner_id(name)
        except ValueError as e:
            raise DataError(f"{path}: column 'Name': {e}") from None
    mismatch = df["Name"].str[:2] != sess
    if mismatch.any():
        r = df[mismatch].iloc[0]
        raise DataError(f"{path}: row with Name {r['Name']!r} has Session Number {r['Session Number']!r}")
    for c in ("Person Number", "Start Frame", "label"):
        v = pd.to_numeric(df[c], errors="coerce")
        if v.isna().any():
            raise DataError(f"{path}: column {c!r} has non-numeric or empty values (row {df.index[v.isna()][0]})")
        df[c] = v.astype("int64")
    if not df["label"].isin([0, 1]).all():
        raise DataError(f"{path}: column 'label' must be 0 or 1, got {sorted(df.loc[~df['label'].isin([0, 1]), 'label'].unique())}")
    if not (df["Name"].str[3].astype(int) == df["Person Number"]).all():
        raise DataError(f"{path}: 'Person Number' disagrees with the position in 'Name'")
    df["Session Number"] = sess
    df = df[df["Start Frame"] >= 0].reset_index(drop=True)
    return df.loc[:, list(LABEL_COLUMNS)]


def write_label_table(df: pd.DataFrame, path: str | os.PathLike) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    df.loc[:, list(LABEL_COLUMNS)].reset_index(drop=True).to_csv(tmp, index=True, lineterminator="\n")
    os.replace(tmp, path)
