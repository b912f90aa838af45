"""`sonnet-jax` command line. Heavy imports happen inside each command."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PRESETS = ("tiny", "quick", "paper")


def _csv_list(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip()) if s else ()


def cmd_synth(a) -> int:
    from sonnet_jax.data.synth import SynthConfig, write_synth
    overrides = {k: v for k, v in {"sessions": a.sessions, "seed": a.seed, "social_strength": a.social_strength,
                                   "fps": a.fps, "duration_scale": a.duration_scale}.items() if v is not None}
    cfg = SynthConfig.preset(a.preset, **overrides)
    out = write_synth(a.out, cfg)
    print(f"wrote synthetic sessions ({cfg.sessions} sessions, preset {a.preset}) to {out}")
    return 0


def cmd_import(a) -> int:
    from sonnet_jax.data.formats import import_real
    out = import_real(a.out, openpose_root=a.openpose, rtgene_root=a.rtgene, speaking_root=a.speaking,
                      eaf_root=a.eaf, sessions=list(_csv_list(a.sessions)) or None)
    print(f"wrote sessions directory {out}")
    return 0


def cmd_windows(a) -> int:
    from sonnet_jax.data.windows import build_windows
    out = build_windows(a.source, a.out, fps=a.fps, drop=_csv_list(a.drop), force=a.force, progress=not a.quiet)
    m = json.loads((Path(out) / "manifest.json").read_text())
    print(f"window cache {out}: {m['n_windows']} windows ({m['n_positive']} positive), "
          f"{len(m['counts_per_session'])} sessions, {m['frames']} frames at {m['fps']:g} fps")
    return 0


def cmd_loso(a) -> int:
    if a.model == "always-feed" and a.events:
        from sonnet_jax.data.labels import read_label_table
        from sonnet_jax.models.baselines import always_feed_loso
        from sonnet_jax.report import summary_table
        summary = always_feed_loso(read_label_table(a.events), exclude_sessions=_csv_list(a.exclude_sessions))
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(summary, indent=2))
        print(summary_table({"Always Feed": summary}))
        return 0
    if not a.cache or not a.out:
        raise SystemExit("error: loso needs --cache DIR and --out RUN_DIR (or --model always-feed --events LABELS.csv)")
    from sonnet_jax.report import summary_table
    from sonnet_jax.train.run import run_loso
    summary = run_loso(a.cache, a.model, a.out, preset=a.preset, gamma=a.gamma, lr=a.lr, drop=_csv_list(a.drop),
                       seed=a.seed, strategy=a.strategy, fold_chunk=a.fold_chunk, criterion=a.criterion,
                       val_split=a.val_split, max_epochs=a.max_epochs, patience=a.patience,
                       batch_size=a.batch_size, test_sessions=list(_csv_list(a.test_sessions)) or None,
                       exclude_sessions=_csv_list(a.exclude_sessions), quiet=a.quiet, overwrite=a.overwrite,
                       model_overrides={"conv_precision": a.conv_precision} if a.conv_precision else None)
    if a.json:
        Path(a.json).write_text(json.dumps(summary, indent=2))
    print(summary_table({a.model: summary}))
    return 0


def cmd_train_deploy(a) -> int:
    from sonnet_jax.train.run import run_deploy
    info = run_deploy(a.cache, a.out, model=a.model, preset=a.preset, gamma=a.gamma, lr=a.lr,
                      drop=_csv_list(a.drop), seed=a.seed, max_epochs=a.max_epochs, patience=a.patience,
                      quiet=a.quiet, overwrite=a.overwrite)
    print(json.dumps(info, indent=2))
    return 0


def cmd_export(a) -> int:
    from sonnet_jax.export import export_bundle
    out = export_bundle(a.run, a.out, fold=a.fold)
    m = json.loads((Path(out) / "manifest.json").read_text())
    print(f"wrote bundle {out}: {m['model']['name']} ({m['training']['checkpoint']}), "
          f"{m['inputs']['window_frames']} frames at {m['inputs']['fps']:g} fps x {m['inputs']['width']} features "
          f"per diner, threshold {m['decision']['threshold']:g}, "
          f"time-since-last-bite factor {m['robot']['time_since_last_bite_factor']:g}")
    return 0


def cmd_replay(a) -> int:
    from sonnet_jax.replay import format_summary, replay, summary_json
    s = replay(a.bundle, a.sessions, list(_csv_list(a.session)), target=a.target, tolerance_s=a.tolerance,
               bite_source=a.bite_source, tslb_factor=a.tslb_factor, interval_s=a.interval, plot=a.plot,
               plot_diner=a.plot_diner)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(summary_json(s))
    print(format_summary(s))
    return 0


def cmd_sweep(a) -> int:
    from sonnet_jax.sweep import run_sweep
    from sonnet_jax.sweep_report import report_sweep
    r = run_sweep(a.config, a.out, preset=a.preset, data=a.data, backend=a.backend, address=a.address,
                  num_cpus=a.num_cpus, models=_csv_list(a.models), quiet=a.quiet, batch_grid=not a.no_batch_grid)
    print(report_sweep(r["out"], plots=not a.no_plots))
    print(f"sweep {r['out']}: {len(r['ran'])} points run, {r['skipped']} already done, "
          f"{len(r['failed'])} failed; table {r['out'] / 'results.csv'}")
    for f in r["failed"]:
        print(f"failed: {f['point']}: {f['error']}", file=sys.stderr)
    return 1 if r["failed"] else 0


def cmd_report(a) -> int:
    from sonnet_jax.sweep import is_sweep_dir
    if len(a.runs) == 1 and is_sweep_dir(a.runs[0]):
        from sonnet_jax.sweep_report import report_sweep
        print(report_sweep(a.runs[0], plots=True))
        return 0
    from sonnet_jax.report import report_runs
    print(report_runs([Path(p) for p in a.runs], plot=a.plot, title=a.title))
    return 0


def cmd_models(a) -> int:
    from sonnet_jax.models.registry import describe_models
    print(describe_models(preset=a.preset))
    return 0


def cmd_env(a) -> int:
    from sonnet_jax.hostenv import describe
    print(describe())
    return 0


def cmd_demo(a) -> int:
    from sonnet_jax.demo import run_demo
    run_demo(Path(a.out), preset=a.preset, models=_csv_list(a.models), quiet=a.quiet, seed=a.seed)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sonnet-jax", description="Fast LOSO sweeps of SoNNET bite-timing models (HHCD).")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("synth", help="generate synthetic HHCD-like sessions (the embedded default data)")
    s.add_argument("--out", required=True, help="sessions directory to write")
    s.add_argument("--preset", default="hhcd", choices=("tiny", "quick", "hhcd"), help="size preset (default: hhcd, HHCD's size)")
    s.add_argument("--sessions", type=int, help="number of sessions (default 30)")
    s.add_argument("--seed", type=int, help="random seed (same seed, same bytes)")
    s.add_argument("--social-strength", type=float, help="0..1: how much co-diner signals tell about a diner's bites")
    s.add_argument("--fps", type=float, help="frame rate of the generated features")
    s.add_argument("--duration-scale", type=float, help="multiply session lengths (small presets)")
    s.set_defaults(fn=cmd_synth)

    s = sub.add_parser("import", help="turn real HHCD files (OpenPose, RT-GENE, speaking, ELAN) into a sessions directory")
    s.add_argument("--openpose", required=True, help="root with one OpenPose JSON folder per diner (DINER_ID/)")
    s.add_argument("--rtgene", required=True, help="root with one RT-GENE CSV per diner (DINER_ID.csv)")
    s.add_argument("--speaking", required=True, help="root with per-frame speaking status per diner (DINER_ID.csv|.npy)")
    s.add_argument("--eaf", required=True, help="root with one ELAN file per diner (DINER_ID.eaf)")
    s.add_argument("--sessions", default="", help="comma-separated session ids to import (default: all found)")
    s.add_argument("--out", required=True)
    s.set_defaults(fn=cmd_import)

    s = sub.add_parser("windows", help="build (or reuse) the memory-mapped window cache")
    s.add_argument("source", help="sessions directory (synth/import) or the reference all_samples.npy")
    s.add_argument("--out", help="cache directory (default: data_cache/windows-<source>-<fps>-<key>)")
    s.add_argument("--fps", type=float, default=15.0, help="window frame rate (default 15: 90 frames)")
    s.add_argument("--drop", default="", help="feature groups to leave out: speaking,gaze,body_face")
    s.add_argument("--force", action="store_true", help="rebuild even when the manifest matches")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_windows)

    from sonnet_jax.train.run import ALL_MODELS
    s = sub.add_parser("loso", help="train and evaluate one model on every leave-one-session-out fold")
    s.add_argument("--model", required=True, choices=ALL_MODELS)
    s.add_argument("--cache", help="window cache directory")
    s.add_argument("--events", help="label table CSV (always-feed only: no cache needed)")
    s.add_argument("--out", help="run directory")
    s.add_argument("--preset", default="quick", choices=PRESETS)
    s.add_argument("--gamma", type=int, help="bite-feature repeat (default: the preset's, paper 100)")
    s.add_argument("--lr", type=float, help="learning rate")
    s.add_argument("--drop", default="", help="ablation: speaking,gaze,body_face,bite")
    s.add_argument("--strategy", choices=("vmap", "sequential"), help="folds batched (default) or one after another")
    s.add_argument("--fold-chunk", type=int, help="folds trained at once (default: as many as fit in memory)")
    s.add_argument("--criterion", choices=("val_loss", "val_f1"), help="early stopping / checkpoint criterion")
    s.add_argument("--val-split", choices=("random", "sessions"), help="validation: random 20%% of windows or whole sessions")
    s.add_argument("--max-epochs", type=int)
    s.add_argument("--batch-size", type=int, help="windows per fold and step (default: the preset's)")
    s.add_argument("--conv-precision", choices=("float32", "bfloat16"),
                   help="neural models: bfloat16 = mixed-precision convolutions (oneDNN on CPU; docs/models.md)")
    s.add_argument("--patience", type=int)
    s.add_argument("--seed", type=int)
    s.add_argument("--test-sessions", default="", help="only these test folds (comma-separated)")
    s.add_argument("--exclude-sessions", default="", help="sessions left out entirely (e.g. 09)")
    s.add_argument("--json", help="also write the summary JSON here")
    s.add_argument("--overwrite", action="store_true", help="replace a run directory holding another configuration")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=cmd_loso)

    s = sub.add_parser("train-deploy", help="train the deployable model on 80 %% of all windows (20 %% early stopping)")
    s.add_argument("--cache", required=True, help="window cache directory")
    s.add_argument("--out", required=True, help="run directory")
    s.add_argument("--model", default="couplet-sonnet", choices=("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn"))
    s.add_argument("--preset", default="quick", choices=PRESETS)
    s.add_argument("--gamma", type=int)
    s.add_argument("--lr", type=float)
    s.add_argument("--drop", default="")
    s.add_argument("--seed", type=int)
    s.add_argument("--max-epochs", type=int)
    s.add_argument("--patience", type=int)
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_train_deploy)

    s = sub.add_parser("export", help="write a deployment bundle (safetensors weights + checksummed manifest) from a run")
    s.add_argument("run", help="run directory (train-deploy; or loso with --fold)")
    s.add_argument("--out", required=True, help="bundle directory to write")
    s.add_argument("--fold", help="LOSO fold (test session id, e.g. 07) to export (default: train-deploy's 'all')")
    s.set_defaults(fn=cmd_export)

    s = sub.add_parser("replay", help="replay held-out sessions through the learned, fixed-interval and always-feed policies")
    s.add_argument("bundle", help="bundle directory (sonnet-jax export)")
    s.add_argument("--sessions", required=True, help="sessions directory (synth/import)")
    s.add_argument("--session", required=True, help="session id(s) to replay, comma-separated (e.g. 07 or 01,02)")
    s.add_argument("--target", help="one target diner: position 1-3 or an id like 07_2 (default: all three)")
    s.add_argument("--tolerance", type=float, default=3.0, help="seconds a feed may be off a real bite (default 3)")
    s.add_argument("--bite-source", choices=("policy", "real"), default="policy",
                   help="bite features from the policy's own feeds (the robot; default) or the diner's real bites")
    s.add_argument("--tslb-factor", type=float,
                   help="time-since-last-bite factor (default: the bundle's 1/5 with policy bites, 1 with real bites)")
    s.add_argument("--interval", type=float, default=44.5, help="fixed-interval policy period in s (default 44.5)")
    s.add_argument("--plot", help="write the timeline plot (PNG) of one diner here")
    s.add_argument("--plot-diner", help="diner of the plot (default: the first replayed)")
    s.add_argument("--json", help="also write the summary JSON here")
    s.set_defaults(fn=cmd_replay)

    s = sub.add_parser("sweep", help="a grid of LOSO runs from a TOML file (resumable; local or Ray)")
    s.add_argument("config", help="sweep file, e.g. sweeps/gamma_lr.toml")
    s.add_argument("--out", help="sweep directory (default: runs/sweeps/<name>-<preset>)")
    s.add_argument("--preset", choices=PRESETS, help="override the file's preset (tiny for tests)")
    s.add_argument("--data", help="override the file's data: sessions directory, window cache or all_samples.npy")
    s.add_argument("--models", default="", help="only these models of the grid (comma-separated)")
    s.add_argument("--backend", choices=("local", "ray"), default="local")
    s.add_argument("--address", help="Ray cluster address (auto or host:port); default: start a local instance")
    s.add_argument("--num-cpus", type=int, help="CPUs of a local Ray instance (default: all)")
    s.add_argument("--no-plots", action="store_true", help="no heatmap / box plot PNGs")
    s.add_argument("--no-batch-grid", action="store_true",
                   help="train every grid point on its own (default: the gamma x lr points of a model as one "
                        "batched job)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(fn=cmd_sweep)

    s = sub.add_parser("report", help="paper-style tables (Markdown) and plots from run directories")
    s.add_argument("runs", nargs="+", help="run directories, or one sweep directory")
    s.add_argument("--plot", help="write a per-fold metrics plot (PNG) here")
    s.add_argument("--title", default="LOSO results")
    s.set_defaults(fn=cmd_report)

    s = sub.add_parser("models", help="print parameter counts of every model at a preset")
    s.add_argument("--preset", default="paper", choices=PRESETS)
    s.set_defaults(fn=cmd_models)

    s = sub.add_parser("env", help="what this process runs with: jax backend, conv impl, oneDNN, huge pages")
    s.set_defaults(fn=cmd_env)

    s = sub.add_parser("demo", help="the main job: synthetic data -> window cache -> LOSO of every model -> Table 2")
    s.add_argument("--out", default="runs/demo", help="output directory")
    s.add_argument("--preset", default="quick", choices=PRESETS)
    s.add_argument("--models", default="always-feed,svm,triplet-tcn,couplet-tcn,triplet-sonnet,couplet-sonnet")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as e:  # DataError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2


def entry() -> int:
    """The ``sonnet-jax`` console script: once, re-executes itself with malloc on transparent huge
    pages (sonnet_jax/hostenv.py; ``SONNET_JAX_HUGEPAGES=0`` turns it off), then runs main()."""
    from sonnet_jax.hostenv import reexec_with_hugepages
    reexec_with_hugepages("sonnet_jax.cli", sys.argv[1:])
    return main()


if __name__ == "__main__":
    sys.exit(main())
