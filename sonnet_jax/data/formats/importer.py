"""`import_real`: the real HHCD files -> a sessions directory (source "hhcd", 30 fps).

The steps, in order: check the output directory (before any file is read), find each root's
files by diner id, check that every file belongs to a session with OpenPose data and select the
sessions, then per session read and align its streams and read its ELAN events, then derive (or
read) the labels and write (`session.write_sessions_dir`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.events import check_events
from sonnet_jax.data.formats.common import check_diner, find_by_diner
from sonnet_jax.data.formats.elan import find_eaf_files, load_eaf
from sonnet_jax.data.formats.openpose import load_openpose_dir
from sonnet_jax.data.formats.rtgene import load_rtgene_csv
from sonnet_jax.data.formats.speaking import find_speaking, load_speaking, load_speaking_status, speaking_of
from sonnet_jax.data.labels import derive_labels, read_label_table
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.io.outdir import OutputError, check_output
from sonnet_jax.spec import (
    FRAME_WIDTH,
    NO_SPEAKING_SESSIONS,
    POSITIONS,
    SOURCE_FPS,
    WINDOW_SECONDS,
    diner_id,
    group_slices,
)


def import_real(
    out_dir: str | os.PathLike,
    *,
    openpose_root: str | os.PathLike,
    rtgene_root: str | os.PathLike,
    speaking_root: str | os.PathLike | None,
    eaf_root: str | os.PathLike | Mapping[str, os.PathLike],
    sessions: list[str] | None = None,
    label_table: str | os.PathLike | None = None,
    max_pad_seconds: float | None = 60.0,
    overwrite: bool = False,
) -> Path:
    """Read the real HHCD files and write a sessions directory (source "hhcd", 30 fps).

    Layout (docs/formats.md): openpose_root/{diner}/*.json (or {diner}.mp4/), rtgene_root/{diner}.csv,
    speaking_root/{session}.npy (the reference's seat status) or {diner}.csv / .npy,
    eaf_root/{diner}.eaf (or a mapping diner -> .eaf path).
    A session's length is its longest stream (OpenPose frame count, speaking length, last RT-GENE frame);
    shorter OpenPose/speaking streams are NaN-padded with a warning, and a shortfall over
    ``max_pad_seconds`` is an error. A session with no speaking files gets has_speaking=False.
    Infinite input values are read as missing; their count per session goes into meta.json
    ("inf_read_as_missing"). Labels: derived from the food_lifted events (derive_labels), or read
    from ``label_table``. Output policy as write_sessions_dir (an existing sessions directory is
    replaced only with ``overwrite``; the inputs are protected); checked before any file is read.
    """
    out_dir = Path(out_dir)
    protect = tuple(Path(p) for p in (openpose_root, rtgene_root, speaking_root, label_table) if p is not None)
    protect += tuple(Path(p) for p in eaf_root.values()) if isinstance(eaf_root, Mapping) else (Path(eaf_root),)
    _check_out_dir(out_dir, protect, overwrite)
    found = _find_inputs(openpose_root, rtgene_root, speaking_root, eaf_root)
    available = _available_sessions(found)
    selected = _select_sessions(sessions, available, found.op_root)

    out_sessions, all_events, n_by_session, inf_by_session = [], [], {}, {}
    for s in selected:
        session, n_inf = _read_session(s, found, max_pad_seconds)
        out_sessions.append(session)
        n_by_session[s] = session.n_frames
        inf_by_session[s] = n_inf
        for p in POSITIONS:
            d = diner_id(s, p)
            all_events.append(load_eaf(found.eaf[d], d))
    events = check_events(pd.concat(all_events, ignore_index=True), "events") if all_events else None
    labels = _labels(label_table, events, found.op_root, available, selected, n_by_session)

    params = {
        "openpose_root": str(found.op_root),
        "rtgene_root": str(found.rt_root),
        "speaking_root": None if speaking_root is None else str(speaking_root),
        "eaf_root": ({d: str(p) for d, p in found.eaf.items()} if isinstance(eaf_root, Mapping) else str(eaf_root)),
        "label_table": None if label_table is None else str(label_table),
        "sessions": selected,
        "alignment": "longest stream, NaN-padded",
        "max_pad_seconds": max_pad_seconds,
    }
    return write_sessions_dir(
        out_dir,
        out_sessions,
        events,
        labels,
        source="hhcd",
        params=params,
        overwrite=overwrite,
        protect=protect,
        extra_meta={"inf_read_as_missing": inf_by_session},
    )


# --------------------------------------------------------------------------------------------- the steps


@dataclass(frozen=True)
class _Inputs:
    """The roots as given and the files found under them, by diner id (per-session speaking by session)."""

    op_root: Path
    rt_root: Path
    speaking_root: str | os.PathLike | None
    eaf_root: str | os.PathLike | Mapping[str, os.PathLike]
    openpose: dict[str, Path]
    rtgene: dict[str, Path]
    speaking: dict[str, Path]
    speaking_sessions: dict[str, Path]
    eaf: dict[str, Path]


def _check_out_dir(out_dir: Path, protect: tuple[Path, ...], overwrite: bool) -> None:
    """The output policy (sonnet_jax.io.outdir), checked before any input file is read."""
    if check_output(out_dir, "sessions", protect=protect, what="the sessions directory") == "same" and not overwrite:
        raise OutputError(
            f"{out_dir}: holds a sessions directory already; pass --overwrite to replace it, or choose another --out"
        )


def _find_inputs(openpose_root, rtgene_root, speaking_root, eaf_root) -> _Inputs:
    """Each root's entries named by diner id (OpenPose directories, RT-GENE .csv, speaking, .eaf)."""
    op_root, rt_root = Path(openpose_root), Path(rtgene_root)
    op = find_by_diner(op_root, (), "OpenPose", dirs=True)
    rt = find_by_diner(rt_root, (".csv",), "RT-GENE")
    sp, sp_sess = find_speaking(Path(speaking_root)) if speaking_root is not None else ({}, {})
    if isinstance(eaf_root, Mapping):
        eafs = {}
        for d, p in eaf_root.items():
            check_diner(d, f"eaf mapping key {d!r}")
            eafs[d] = Path(p)
    else:
        eafs = find_eaf_files(eaf_root)
    return _Inputs(op_root, rt_root, speaking_root, eaf_root, op, rt, sp, sp_sess, eafs)


def _available_sessions(found: _Inputs) -> list[str]:
    """The sessions with OpenPose directories; a file of any other session is an error."""
    available = sorted({d[:2] for d in found.openpose})
    if not available:
        raise DataError(f"{found.op_root}: no OpenPose directories named like '07_2'")
    for what, table in (("RT-GENE", found.rtgene), ("speaking", found.speaking), ("ELAN", found.eaf)):
        for d, p in table.items():
            if d[:2] not in available:
                raise DataError(
                    f"{p}: {what} file for diner {d}, but session {d[:2]} has no OpenPose "
                    f"directories in {found.op_root} (unknown session id)"
                )
    for s, p in found.speaking_sessions.items():
        if s not in available:
            raise DataError(
                f"{p}: speaking status for session {s}, which has no OpenPose directories in {found.op_root} "
                "(unknown session id)"
            )
    return available


def _select_sessions(sessions: list[str] | None, available: list[str], op_root: Path) -> list[str]:
    """`sessions` (None: all available) checked and sorted."""
    if sessions is None:
        return available
    selected = []
    for s in sessions:
        if not (isinstance(s, str) and len(s) == 2 and s.isdigit()):
            raise DataError(f"sessions: ids must be 2-digit strings like '09', got {s!r}")
        if s not in available:
            raise DataError(f"sessions: session {s} has no OpenPose directories in {op_root}")
        selected.append(s)
    return sorted(set(selected))


def _read_session(s: str, found: _Inputs, max_pad_seconds: float | None) -> tuple[Session, int]:
    """One session's streams, aligned to the longest -> (Session, number of infinite values read as missing)."""
    diners = [diner_id(s, p) for p in POSITIONS]
    has_speaking = _check_session_files(s, diners, found)
    streams, n_inf = _load_streams(s, diners, has_speaking, found)
    n = _aligned_length(s, streams, max_pad_seconds)
    feats = _assemble(diners, streams, n, has_speaking)
    return Session(session=s, fps=SOURCE_FPS, features=feats, has_speaking=has_speaking), n_inf


def _check_session_files(s: str, diners: list[str], found: _Inputs) -> bool:
    """All 3 diners' OpenPose, RT-GENE and ELAN files exist; speaking for all or none -> has_speaking."""
    for d in diners:
        for what, table, root in (
            ("OpenPose directory", found.openpose, found.op_root),
            ("RT-GENE .csv", found.rtgene, found.rt_root),
            ("ELAN .eaf", found.eaf, found.eaf_root),
        ):
            if d not in table:
                raise DataError(
                    f"{root if not isinstance(root, Mapping) else 'eaf mapping'}: "
                    f"no {what} for diner {d} (session {s} needs all 3 diners)"
                )
    have_sp = [d in found.speaking for d in diners]
    if any(have_sp) and not all(have_sp):
        raise DataError(
            f"{found.speaking_root}: session {s} has speaking files for "
            f"{[d for d, h in zip(diners, have_sp) if h]} but not for the others"
        )
    has_speaking = all(have_sp) or s in found.speaking_sessions
    if not has_speaking and s not in NO_SPEAKING_SESSIONS and found.speaking_root is not None:
        # stacklevel 4: import_real's caller (import_real -> _read_session -> here)
        warnings.warn(f"{found.speaking_root}: no speaking files for session {s}; has_speaking=False", stacklevel=4)
    return has_speaking


def _load_streams(
    s: str, diners: list[str], has_speaking: bool, found: _Inputs
) -> tuple[dict[tuple[str, str], tuple[Path, np.ndarray]], int]:
    """{(diner, "openpose" | "rtgene" | "speaking"): (file, array)} and the count of infinite values read."""
    streams, stats = {}, {"inf": 0}
    if s in found.speaking_sessions:
        status = load_speaking_status(found.speaking_sessions[s])
    for k, d in enumerate(diners):
        streams[(d, "openpose")] = (found.openpose[d], load_openpose_dir(found.openpose[d], stats=stats))
        streams[(d, "rtgene")] = (found.rtgene[d], load_rtgene_csv(found.rtgene[d], diner=d, stats=stats))
        if s in found.speaking_sessions:
            streams[(d, "speaking")] = (found.speaking_sessions[s], speaking_of(status, k + 1))
        elif has_speaking:
            streams[(d, "speaking")] = (found.speaking[d], load_speaking(found.speaking[d]))
    return streams, int(stats["inf"])


def _aligned_length(s: str, streams: dict, max_pad_seconds: float | None) -> int:
    """The longest stream's length; shorter OpenPose/speaking streams are padded (warning), up to max_pad_seconds."""
    n = max(len(a) for _, a in streams.values())
    short = sorted({(str(p), len(a)) for (d, kind), (p, a) in streams.items() if kind != "rtgene" and len(a) < n})
    if short:
        worst = n - min(k for _, k in short)
        if max_pad_seconds is not None and worst > max_pad_seconds * SOURCE_FPS:
            raise DataError(
                f"session {s}: stream(s) {short} are up to {worst / SOURCE_FPS:.1f} s shorter than "
                f"the longest ({n} frames); over max_pad_seconds={max_pad_seconds} (truncated file?)"
            )
        # stacklevel 4: import_real's caller (import_real -> _read_session -> here)
        warnings.warn(f"session {s}: NaN-padding shorter stream(s) to {n} frames: {short}", stacklevel=4)
    return n


def _assemble(diners: list[str], streams: dict, n: int, has_speaking: bool) -> np.ndarray:
    """The streams -> float32 (3, n, FRAME_WIDTH), NaN past a stream's end (and in speaking without status)."""
    sl = group_slices()
    # body and face are adjacent, and so are gaze and headpose (spec.FEATURE_GROUPS order)
    assert sl["body"].stop == sl["face"].start and sl["gaze"].stop == sl["headpose"].start
    feats = np.full((3, n, FRAME_WIDTH), np.nan, dtype=np.float32)
    for k, d in enumerate(diners):
        a = streams[(d, "openpose")][1]
        feats[k, : len(a), sl["body"].start : sl["face"].stop] = a
        g = streams[(d, "rtgene")][1]
        feats[k, : len(g), sl["gaze"].start : sl["headpose"].stop] = g
        if has_speaking:
            v = streams[(d, "speaking")][1]
            feats[k, : len(v), sl["speaking"].start] = v
    return feats


def _labels(
    label_table, events: pd.DataFrame | None, op_root: Path, available: list, selected: list, n_by_session: dict
) -> pd.DataFrame:
    """The label table: read from ``label_table`` (its windows checked against the sessions) or derived."""
    if label_table is None:
        return derive_labels(events, fps=SOURCE_FPS, n_frames=n_by_session)
    lt_path = Path(label_table)
    labels = read_label_table(lt_path)
    unknown = sorted(set(labels["Session Number"]) - set(available))
    if unknown:
        raise DataError(f"{lt_path}: names session(s) {unknown} that have no feature files in {op_root}")
    labels = labels[labels["Session Number"].isin(selected)].reset_index(drop=True)
    win = int(round(WINDOW_SECONDS * SOURCE_FPS))
    past = labels["Start Frame"] + win > labels["Session Number"].map(n_by_session)
    if past.any():
        r = labels[past].iloc[0]
        raise DataError(
            f"{lt_path}: window of {r['Name']} at frame {r['Start Frame']} runs past the end of "
            f"session {r['Session Number']} ({n_by_session[r['Session Number']]} frames)"
        )
    return labels
