"""Data commands: synthetic sessions, real-format import, the window cache."""

from __future__ import annotations

import sys
from pathlib import Path

from sonnet_jax.cli.common import csv_list


def cmd_synth(a) -> int:
    from sonnet_jax.data.synth import write_synth
    from sonnet_jax.data.synth_config import SynthConfig
    from sonnet_jax.io.outdir import LockedOutput, OutputError, check_output, replace_dir, temp_sibling

    overrides = {
        k: v
        for k, v in {
            "sessions": a.sessions,
            "seed": a.seed,
            "social_strength": a.social_strength,
            "fps": a.fps,
            "duration_scale": a.duration_scale,
            "negatives": a.negatives,
        }.items()
        if v is not None
    }
    cfg = SynthConfig.preset(a.preset, **overrides)
    out = Path(a.out)
    check_output(out, "sessions")  # refused before the lock is taken beside it
    with LockedOutput(out, "sessions"):
        if check_output(out, "sessions") == "same" and not a.overwrite:
            raise OutputError(f"{out}: already a sessions directory; pass --overwrite to replace it")
        tmp = temp_sibling(out)
        write_synth(tmp, cfg)
        replace_dir(tmp, out, "sessions")
    print(f"wrote synthetic sessions ({cfg.sessions} sessions, preset {a.preset}, {cfg.negatives} negatives) to {out}")
    return 0


def cmd_labels(a) -> int:
    from sonnet_jax.data.labels import derive_labels, label_counts, read_events_table, write_label_file

    events = read_events_table(a.events)
    if not (events["tier"] == "food_lifted").any():
        raise ValueError(f"{a.events}: no food_lifted annotations, so no windows to label")
    labels = derive_labels(events, negatives=a.negatives, seed=a.seed)
    out = write_label_file(labels, a.out, overwrite=a.overwrite, protect=(a.events,))
    c = label_counts(labels, events)
    n = c["positives"] + c["negatives"]
    share = f"{100.0 * c['positives'] / n:.1f} % positive" if n else "no windows"
    print(
        f"wrote {out}: {n} windows, {c['positives']} positives, {c['negatives']} negatives ({share}; "
        f"{a.negatives} negatives) from {c['lifts']} food_lifted"
    )
    if c["dropped_positives"]:
        print(f"  {c['dropped_positives']} positive(s) dropped: the window would start before the recording")
    if c["merged_lifts"]:
        print(f"  {c['merged_lifts']} food_lifted share a frame with another of the same diner: one positive each")
    for s, r in c["per_session"].items():
        print(f"  session {s}: {r['positives']} positives, {r['negatives']} negatives")
    return 0


def cmd_import(a) -> int:
    from sonnet_jax.data.formats import import_real

    out = import_real(
        a.out,
        openpose_root=a.openpose,
        rtgene_root=a.rtgene,
        speaking_root=a.speaking,
        eaf_root=a.eaf,
        sessions=list(csv_list(a.sessions)) or None,
        label_table=a.labels,
        overwrite=a.overwrite,
    )
    print(f"wrote sessions directory {out}")
    return 0


def cmd_windows(a) -> int:
    from sonnet_jax.data.cache import load_windows
    from sonnet_jax.data.windows import build_windows

    src = Path(a.source)
    # a folder with a manifest.json and no meta.json is a window cache (perhaps a damaged one): check it
    if src.is_dir() and (src / "manifest.json").is_file() and not (src / "meta.json").exists():
        if not a.verify:
            print(
                f"error: {a.source} is a window cache already; `sonnet-jax windows CACHE --verify` checks it",
                file=sys.stderr,
            )
            return 2
        out = Path(a.source)
    else:
        out = build_windows(
            a.source,
            a.out,
            fps=a.fps,
            drop=csv_list(a.drop),
            force=a.force,
            overwrite=a.overwrite or a.force,
            progress=not a.quiet,
        )
    w, _ = load_windows(out, verify=a.verify)
    m = w.manifest
    print(
        f"window cache {out}: {m['n_windows']} windows ({m['n_positive']} positive), "
        f"{len(m['counts_per_session'])} sessions, {m['frames']} frames at {m['fps']:g} fps"
        + ("; every array's sha256 verified" if a.verify else "")
    )
    return 0


def register(sub) -> None:
    s = sub.add_parser("synth", help="generate synthetic HHCD-like sessions (the embedded default data)")
    s.add_argument("--out", required=True, help="sessions directory to write")
    s.add_argument(
        "--preset",
        default="paper",
        choices=("tiny", "quick", "paper"),
        help="size preset (default: paper, HHCD's size)",
    )
    s.add_argument("--sessions", type=int, help="number of sessions (default 30)")
    s.add_argument("--seed", type=int, help="random seed (same seed, same bytes)")
    s.add_argument("--social-strength", type=float, help="0..1: how much co-diner signals tell about a diner's bites")
    s.add_argument("--fps", type=float, help="frame rate of the generated features")
    s.add_argument("--duration-scale", type=float, help="multiply session lengths (small presets)")
    s.add_argument(
        "--negatives",
        choices=("reference", "random"),
        help="negative windows: the reference rule (default) or the seeded random placement",
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing sessions directory at --out")
    s.set_defaults(fn=cmd_synth)

    s = sub.add_parser("labels", help="derive the label table (positive/negative windows) from an events table")
    s.add_argument("--events", required=True, help="events CSV: session, diner, tier, start_ms, end_ms, value")
    s.add_argument("--out", required=True, help="label table CSV to write (refused if it exists, unless --overwrite)")
    s.add_argument(
        "--negatives",
        choices=("reference", "random"),
        default="reference",
        help="reference: the reference pipeline's rule (default); random: same counts, seeded random "
        "places (the bite features then do not give the label away)",
    )
    s.add_argument("--seed", type=int, default=0, help="seed of --negatives random (default 0)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing label table at --out")
    s.set_defaults(fn=cmd_labels)

    s = sub.add_parser(
        "import", help="turn real HHCD files (OpenPose, RT-GENE, speaking, ELAN) into a sessions directory"
    )
    s.add_argument("--openpose", required=True, help="root with one OpenPose JSON folder per diner (DINER_ID/)")
    s.add_argument("--rtgene", required=True, help="root with one RT-GENE CSV per diner (DINER_ID.csv)")
    s.add_argument(
        "--speaking",
        help="root with speaking status: one SESSION.npy per session (the reference's seat "
        "numbers) or DINER_ID.csv|.npy per diner (default: none)",
    )
    s.add_argument("--eaf", required=True, help="root with one ELAN file per diner (DINER_ID.eaf)")
    s.add_argument("--sessions", default="", help="comma-separated session ids to import (default: all found)")
    s.add_argument("--labels", help="a reference label table (CSV) to use instead of deriving labels from the events")
    s.add_argument(
        "--out",
        required=True,
        help="sessions directory to write (new, empty, or a sessions directory "
        "with --overwrite; never inside or above an input)",
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing sessions directory at --out")
    s.set_defaults(fn=cmd_import)

    s = sub.add_parser("windows", help="build (or reuse) the memory-mapped window cache")
    s.add_argument(
        "source",
        help="sessions directory (synth/import), the reference all_samples.npy, or a window cache (with --verify)",
    )
    s.add_argument(
        "--out",
        help="cache directory (default: data_cache/windows-<source>-<fps>-<key>); new, empty or "
        "a window cache, never inside or above the source",
    )
    s.add_argument("--fps", type=float, default=15.0, help="window frame rate (default 15: 90 frames)")
    s.add_argument("--drop", default="", help="feature groups to leave out: speaking,gaze,body_face")
    s.add_argument(
        "--overwrite", action="store_true", help="replace a window cache of other inputs or settings at --out"
    )
    s.add_argument("--force", action="store_true", help="rebuild even when the cache matches (implies --overwrite)")
    s.add_argument("--verify", action="store_true", help="check every array's sha256 against the manifest")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_windows)
