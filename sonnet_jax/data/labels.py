"""Label windows from food_lifted events, and the reference pipeline's label table.

Label table (CSV, the reference pipeline's format): an unnamed row index, then `Name` ("01_1"),
`Session Number` ("01"), `Person Number` (1-3), `Start Frame` (30 fps index of the window's first
frame), `label` (1/0). `write_label_table` writes the rows sorted by (Name, Start Frame, label);
the reference's own labels.csv lists its positives, then its negatives, each with its own index.

`read_label_table` reads every field as text and accepts only what it can read exactly: ids as
strings ("09", "09_2", never 9), `Person Number`, `Start Frame` and `label` as plain integers
(`1204`; `1204.7`, `0.7`, `1e3` or an empty cell are errors), frames within +-2**31, labels 0 or 1,
no row twice and no window labelled both 0 and 1. Errors name the file, the line and the field.
Rows with a negative `Start Frame` (a window that would start before the recording) are dropped,
as the reference does.

Windows (`derive_labels`). Frames are 30 fps indices truncated as the reference computes them,
`int(ms * 0.030)`. For each diner, with L the sorted food_lifted start frames:

- positive: the 6 s window that ends where a food_lifted starts, `Start Frame = L[i] - 180`;
- negatives, `negatives="reference"` (the default; the rule that made the reference's published
  negative_labels.csv, src/preprocessing/elan_dataset_extraction.ipynb): for each pair of
  consecutive lifts, `n = int((L[i+1] - L[i]) / 931)` windows starting at `L[i] + 465 * (j + 1)`,
  j = 0..n-1. A gap shorter than 931 frames (31.03 s) has none, one of 62.1 s has two;
- windows that start before the recording are dropped; with `n_frames`, so are windows that end
  after it. Two food_lifted annotations of one diner in the same frame give one positive (the
  reference would write the row twice, which `read_label_table` refuses).

At another `fps` (frames of that rate) every constant is scaled from its 30 fps value: frame =
`floor(ms * fps / 1000)`, window `round(6 * fps)`, minimum gap `931 * fps / 30` frames, step
`465 * fps / 30` frames (the j-th offset truncated), so fps=30 is exactly the reference.

`negatives="random"` (the project's alternative): the same number of negatives in each gap, but
at seeded random places. WHY: the reference's fixed offsets put every negative's last frame
21.47 s after a lift, then at +15.5 s steps, so a model can read the label off the bite features
(time since the last bite) alone, and its score then says little about the social signals. The
random placement draws the n windows uniformly (sorted, non-overlapping) over the whole free span
of the gap, from one window after the earlier lift to one window before the next lift (the
negative ends before the next positive begins), so their times since the last bite spread over
[12 s, gap - 6 s] instead of sitting on a fixed grid. `seed` and the diner id seed each diner's
draws, so a diner's negatives do not depend on the other diners.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError, check_text_bytes
from sonnet_jax.data.events import check_events
from sonnet_jax.io.outdir import OutputError, clean_stale_temps
from sonnet_jax.spec import SOURCE_FPS, WINDOW_SECONDS, parse_diner_id, shown

LABEL_COLUMNS = ("Name", "Session Number", "Person Number", "Start Frame", "label")
NEGATIVES = ("reference", "random")
# The reference rule's constants, in 30 fps frames (the reference pipeline, elan_dataset_extraction.ipynb).
REF_FPS = 30.0
NEG_MIN_GAP_30 = 931  # frames between two lifts per negative
NEG_STEP_30 = 465  # frames from the earlier lift to the first negative, and between negatives
MAX_FRAME = 2**31  # |Start Frame| must stay below this (a label table of a 2-year recording at 30 fps)
_INT_RE = r"[+-]?\d+"


# ============================================================================ deriving windows


def frames_of_ms(ms, fps: float = SOURCE_FPS) -> np.ndarray:
    """Frame indices of times in ms, truncated: `int(ms * 0.030)` at 30 fps (int64)."""
    return np.floor(np.asarray(ms, dtype=np.float64) * (float(fps) / 1000.0)).astype(np.int64)


def window_frames(fps: float = SOURCE_FPS) -> int:
    return int(round(WINDOW_SECONDS * float(fps)))


def reference_negative_starts(lifts: np.ndarray, fps: float = SOURCE_FPS) -> np.ndarray:
    """Start frames of the reference rule's negatives for one diner's sorted lift frames."""
    gap_div = NEG_MIN_GAP_30 * float(fps) / REF_FPS
    step = NEG_STEP_30 * float(fps) / REF_FPS
    out = []
    for a, b in zip(lifts[:-1], lifts[1:]):
        n = int((int(b) - int(a)) / gap_div)
        out += [int(a) + int((j + 1) * step) for j in range(n)]
    return np.asarray(out, dtype=np.int64)


def random_negative_starts(lifts: np.ndarray, rng: np.random.Generator, fps: float = SOURCE_FPS) -> np.ndarray:
    """As many negatives per gap as the reference rule, placed uniformly at random (sorted,
    non-overlapping) with starts in [L[i] + W, L[i+1] - 2W] (W = one window)."""
    gap_div = NEG_MIN_GAP_30 * float(fps) / REF_FPS
    w = window_frames(fps)
    out = []
    for a, b in zip(lifts[:-1], lifts[1:]):
        a, b = int(a), int(b)
        n = int((b - a) / gap_div)
        lo, hi = a + w, b - 2 * w
        if n == 0 or hi < lo:
            continue
        n = min(n, (hi - lo) // w + 1)  # only binds at odd frame rates: the reference's n always fits
        slack = (hi - lo) - (n - 1) * w  # room left once n windows sit back to back
        u = np.sort(rng.integers(0, slack + 1, n))
        out += [lo + int(u[k]) + k * w for k in range(n)]
    return np.asarray(out, dtype=np.int64)


def diner_rng(seed: int, diner: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(str(diner).encode())])


def derive_labels(
    events: pd.DataFrame,
    *,
    fps: float = SOURCE_FPS,
    n_frames: dict[str, int] | None = None,
    negatives: str = "reference",
    seed: int = 0,
) -> pd.DataFrame:
    """Label table from an events table (columns session, diner, tier, start_ms, ...; module docstring).

    `n_frames` (session -> frames at `fps`) also drops windows that run past the recording's end.
    `negatives` "reference" | "random"; `seed` drives "random". Rows sorted by (Name, Start Frame, label).
    """
    if negatives not in NEGATIVES:
        raise ValueError(f"negatives must be one of {NEGATIVES}, got {negatives!r}")
    try:
        ok = bool(np.isfinite(float(fps)) and float(fps) > 0)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
    fps = float(fps)
    w = window_frames(fps)
    rows = []
    lifted = events[events["tier"] == "food_lifted"]
    for diner, ev in lifted.groupby("diner", sort=True):
        session, pos = parse_diner_id(diner)
        lifts = np.unique(frames_of_ms(ev["start_ms"].to_numpy(), fps))
        neg = (
            reference_negative_starts(lifts, fps)
            if negatives == "reference"
            else random_negative_starts(lifts, diner_rng(seed, diner), fps)
        )
        rows += [(diner, session, pos, int(f - w), 1) for f in lifts]
        rows += [(diner, session, pos, int(f), 0) for f in neg]
    df = pd.DataFrame(rows, columns=list(LABEL_COLUMNS))
    df = df[df["Start Frame"] >= 0]
    if n_frames is not None:
        limit = df["Session Number"].map(n_frames)
        if limit.isna().any():
            raise DataError(
                f"events name session(s) without features: {sorted(df.loc[limit.isna(), 'Session Number'].unique())}"
            )
        df = df[df["Start Frame"] + w <= limit]
    df = df.sort_values(["Name", "Start Frame", "label"], kind="stable").reset_index(drop=True)
    for c in ("Person Number", "Start Frame", "label"):
        df[c] = df[c].astype("int64")
    return df


def label_counts(labels: pd.DataFrame, events: pd.DataFrame, fps: float = SOURCE_FPS) -> dict:
    """Counts for a derived table: positives, negatives, positives dropped (window before the
    recording or past its end), lifts merged (same diner, same frame), and per session."""
    lifted = events[events["tier"] == "food_lifted"]
    frames = pd.Series(frames_of_ms(lifted["start_ms"].to_numpy(), fps), index=lifted.index)
    unique_lifts = int(pd.DataFrame({"d": lifted["diner"], "f": frames}).drop_duplicates().shape[0])
    pos = int((labels["label"] == 1).sum())
    per = labels.groupby("Session Number")["label"].agg(["sum", "count"])
    return {
        "positives": pos,
        "negatives": int((labels["label"] == 0).sum()),
        "lifts": int(len(lifted)),
        "merged_lifts": int(len(lifted)) - unique_lifts,
        "dropped_positives": unique_lifts - pos,
        "per_session": {
            s: {"positives": int(r["sum"]), "negatives": int(r["count"] - r["sum"])} for s, r in per.iterrows()
        },
    }


# ============================================================================ events table file


def read_events_table(path: str | os.PathLike) -> pd.DataFrame:
    """An events.csv (columns session, diner, tier, start_ms, end_ms, value; ids as text), checked by
    `events.check_events`, as every reader of events does: whole ms, diner ids that parse and belong
    to the row's session, no duplicate event."""
    path = Path(path)
    df = _read_csv_text(path, "events table", index_col=None)
    return check_events(df, str(path))


# ============================================================================ label table file


def _read_csv_text(path: Path, what: str, index_col) -> pd.DataFrame:
    if not path.exists():
        raise DataError(f"{path}: no such {what}")
    if not path.is_file():
        raise DataError(f"{path}: not a file (expected a {what} CSV)")
    check_text_bytes(path, f"{what} CSV")
    try:
        return pd.read_csv(path, index_col=index_col, dtype=str, keep_default_na=False, encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); expected a {what} CSV") from None
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: empty file (expected a {what} CSV with a header row)") from None
    except pd.errors.ParserError as e:
        raise DataError(f"{path}: not a readable CSV ({e})") from None


def _exact_ints(df: pd.DataFrame, col: str, path: Path, bound: int) -> np.ndarray:
    """Column `col` as int64; every cell must be a plain integer (no decimals, exponent or blank) below `bound`."""
    s = df[col].astype(str).str.strip()
    bad = ~s.str.fullmatch(_INT_RE)
    if bad.any():
        k = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(
            f"{path}: line {k + 2}, column {col!r}: {shown(df[col].iloc[k])} is not an integer "
            "(a whole number written without decimals)"
        )
    big = s.str.lstrip("+-").str.lstrip("0").str.len() > len(str(bound))
    vals = np.array([int(v) for v in s.where(~big, "0")], dtype=object)
    over = big.to_numpy() | (np.abs(vals.astype(float)) >= bound)
    if over.any():
        k = int(np.flatnonzero(over)[0])
        raise DataError(
            f"{path}: line {k + 2}, column {col!r}: {shown(df[col].iloc[k])} is out of range "
            f"(|value| must be below {bound})"
        )
    return vals.astype(np.int64)


def read_label_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read and validate a reference label table (module docstring). Negative start frames are dropped."""
    path = Path(path)
    df = _read_csv_text(path, "label table", index_col=0)
    missing = [c for c in LABEL_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; expected {list(LABEL_COLUMNS)} after an unnamed index")
    sess = df["Session Number"].astype(str)
    bad = ~sess.str.fullmatch(r"\d\d")
    if bad.any():
        k = int(np.flatnonzero(bad.to_numpy())[0])
        raise DataError(
            f"{path}: line {k + 2}, column 'Session Number': must be a zero-padded 2-digit string "
            f"like '09', got {shown(sess.iloc[k])}; was the file saved with ids as numbers?"
        )
    for k, name in enumerate(df["Name"]):
        try:
            parse_diner_id(name)
        except ValueError as e:
            raise DataError(f"{path}: line {k + 2}, column 'Name': {e}") from None
    mismatch = (df["Name"].str[:2] != sess).to_numpy()
    if mismatch.any():
        k = int(np.flatnonzero(mismatch)[0])
        raise DataError(
            f"{path}: line {k + 2}: Name {shown(df['Name'].iloc[k])} has Session Number {shown(sess.iloc[k])}"
        )
    out = pd.DataFrame({"Name": df["Name"].to_numpy(), "Session Number": sess.to_numpy()})
    out["Person Number"] = _exact_ints(df, "Person Number", path, 10)
    out["Start Frame"] = _exact_ints(df, "Start Frame", path, MAX_FRAME)
    out["label"] = _exact_ints(df, "label", path, 10)
    bad = (~out["label"].isin([0, 1])).to_numpy()
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: line {k + 2}, column 'label': must be 0 or 1, got {shown(df['label'].iloc[k])}")
    bad = (out["Name"].str[3].astype(int) != out["Person Number"]).to_numpy()
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: line {k + 2}: 'Person Number' {out['Person Number'].iloc[k]} disagrees with "
            f"the position in Name {out['Name'].iloc[k]!r}"
        )
    _refuse_repeats(out, ["Name", "Start Frame", "label"], path, "the same row appears twice")
    _refuse_repeats(out, ["Name", "Start Frame"], path, "one window is labelled both 0 and 1")
    out = out[out["Start Frame"] >= 0].reset_index(drop=True)
    return out.loc[:, list(LABEL_COLUMNS)]


def _refuse_repeats(df: pd.DataFrame, key: list[str], path: Path, what: str) -> None:
    dup = df.duplicated(key, keep=False).to_numpy()
    if dup.any():
        k = int(np.flatnonzero(dup)[0])
        same = (df.loc[:, key] == df.loc[k, key]).all(axis=1).to_numpy()
        lines = ", ".join(str(i + 2) for i in np.flatnonzero(same)[:5])
        desc = ", ".join(
            f"{c} {v!r}" if isinstance(v, str) else f"{c} {int(v)}" for c, v in ((c, df[c].iloc[k]) for c in key)
        )
        raise DataError(f"{path}: {what} ({desc}) at lines {lines}")


def write_label_table(df: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write (or replace) a label table atomically: a temporary sibling, then one rename."""
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}")
    try:
        df.loc[:, list(LABEL_COLUMNS)].reset_index(drop=True).to_csv(tmp, index=True, lineterminator="\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def is_label_table(path: str | os.PathLike) -> bool:
    """Does the file's header row say it is a label table (what `write_label_table` writes)?"""
    try:
        with open(path, encoding="utf-8") as fh:
            head = fh.readline().rstrip("\r\n")
    except (OSError, UnicodeDecodeError):
        return False
    cols = [c.strip().strip('"') for c in head.split(",")]
    return cols[1:] == list(LABEL_COLUMNS)


def write_label_file(
    df: pd.DataFrame, path: str | os.PathLike, *, overwrite: bool = False, protect: tuple = ()
) -> Path:
    """`write_label_table` under the output policy for a file (sonnet_jax/io/outdir.py's, for a file):
    an existing file is replaced only with `overwrite` and only if it is a label table itself; never
    a folder, never one of the `protect` inputs. Stale temporaries of dead processes are removed."""
    path = Path(path)
    for src in protect:
        if src is not None and Path(src).resolve() == path.resolve():
            raise OutputError(f"{path}: is the input {src}; choose another --out")
    if path.is_symlink() and not path.exists():
        raise OutputError(f"{path}: a dangling symbolic link; remove it or choose another --out")
    if path.is_dir():
        raise OutputError(f"{path}: is a folder; the label table is a file: choose a file name for --out")
    if path.exists():
        if not is_label_table(path):
            raise OutputError(
                f"{path}: exists and is not a label table (its header is not "
                f"',{','.join(LABEL_COLUMNS)}'); it is left as it is: choose another --out"
            )
        if not overwrite:
            raise OutputError(f"{path}: exists; pass --overwrite to replace it")
    if not path.parent.is_dir():
        raise OutputError(f"{path.parent}: no such folder for --out")
    clean_stale_temps(path)
    write_label_table(df, path)
    return path
