"""Training and evaluation commands: LOSO runs, sweeps, reports, the demo."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from sonnet_jax.cli.common import PRESETS, add_run_options, csv_list, positive_int, resolve_args


def cmd_loso(a) -> int:
    if a.model == "always-feed" and a.events:
        from sonnet_jax.data.labels import read_label_table
        from sonnet_jax.eval.report import summary_table
        from sonnet_jax.models.baselines import always_feed_loso

        run, _ = resolve_args(a, a.model)
        labels = read_label_table(a.events)
        if not len(labels):
            raise ValueError(f"{a.events}: the label table holds no rows (a header only?): no window to predict")
        unknown = sorted(set(run.data.exclude_sessions) - set(labels["Session Number"]))
        if unknown:
            raise ValueError(
                f"{a.events}: data.exclude_sessions names session(s) {unknown} the label table does not have; "
                f"it has {sorted(set(labels['Session Number']))}"
            )
        summary = always_feed_loso(labels, exclude_sessions=run.data.exclude_sessions)
        if a.json:
            Path(a.json).parent.mkdir(parents=True, exist_ok=True)
            Path(a.json).write_text(json.dumps(summary, indent=2))
        print(summary_table({"Always Feed": summary}))
        return 0
    if not a.cache or not (a.out or a.dry_run):
        raise ValueError("loso needs --cache DIR and --out RUN_DIR (or --model always-feed --events LABELS.csv)")
    from sonnet_jax.eval.report import summary_table
    from sonnet_jax.io.outdir import check_output, check_run_mode
    from sonnet_jax.ops import native
    from sonnet_jax.ops.record import calibrate_run
    from sonnet_jax.train.runners import run_loso

    check_output(a.out, "run", protect=(a.cache,), what="the run directory")  # before any data is read
    check_run_mode(a.out, "loso")
    native.ensure_built()
    run, exe = resolve_args(a, a.model, a.cache)
    calibrate_run(run, exe)  # before anything is traced: paper-size conv shapes without a calibration
    if a.dry_run:
        return _print_plan(a, run, exe)
    if a.backend == "ray":
        from sonnet_jax.sweep.ray_loso import run_loso_ray

        summary = run_loso_ray(
            a.cache,
            run,
            a.out,
            exe,
            address=a.address,
            num_cpus=a.num_cpus,
            quiet=a.quiet,
            overwrite=a.overwrite,
            timeout=a.connect_timeout,
        )
    else:
        summary = run_loso(a.cache, run, a.out, exe, quiet=a.quiet, overwrite=a.overwrite)
    if a.json:
        Path(a.json).write_text(json.dumps(summary, indent=2))
    print(summary_table({a.model: summary}))
    return 0


def _print_plan(a, run, exe) -> int:
    from sonnet_jax.plan import format_plan, plan_run

    nodes = {"node_cpus": getattr(a, "node_cpus", None), "node_memory_gib": getattr(a, "node_memory_gib", None)}
    print(format_plan(plan_run(a.cache, run, exe, nodes=a.nodes, points=a.points, steps=a.steps, **nodes)))
    return 0


def cmd_plan(a) -> int:
    from sonnet_jax.ops import native
    from sonnet_jax.ops.record import calibrate_run

    native.ensure_built()
    run, exe = resolve_args(a, a.model, a.cache)
    calibrate_run(run, exe)  # before anything is traced: paper-size conv shapes without a calibration
    return _print_plan(a, run, exe)


def _add_plan_options(s, dry_run: bool) -> None:
    if dry_run:
        s.add_argument(
            "--dry-run",
            action="store_true",
            help="train nothing: print the fold-epochs to expect, the step time measured here and the projected "
            "wall time (as `sonnet-jax plan`)",
        )
    s.add_argument(
        "--nodes", type=positive_int, default=1, help="project the wall time on this many Ray nodes too (plan)"
    )
    s.add_argument(
        "--steps", type=positive_int, default=3, help="steps of the compiled epoch the plan times (default 3)"
    )
    if not dry_run:
        s.add_argument(
            "--node-cpus",
            type=positive_int,
            help="CPUs of each Ray node: prints the tasks per node (with --node-memory-gib)",
        )
        s.add_argument("--node-memory-gib", type=float, help="memory Ray offers on each node, GiB (with --node-cpus)")


def cmd_sweep(a) -> int:
    from sonnet_jax.ops import native
    from sonnet_jax.sweep import run_sweep

    native.ensure_built()
    from sonnet_jax.sweep.report import report_sweep

    r = run_sweep(
        a.config,
        a.out,
        preset=a.preset,
        data=a.data,
        backend=a.backend,
        address=a.address,
        num_cpus=a.num_cpus,
        models=csv_list(a.models),
        quiet=a.quiet,
        batch_grid=not a.no_batch_grid,
        dry_run=a.dry_run,
        nodes=a.nodes,
        plan_steps=a.steps,
        connect_timeout=a.connect_timeout,
    )
    if a.dry_run:
        from sonnet_jax.plan import format_plan, human

        for p in r["plan"]:
            print(format_plan(p))
        neural = [p for p in r["plan"] if p.get("neural")]
        if neural:
            print(
                f"sweep {r['out'].name}: {len(r['points'])} points ({r['skipped']} already done); typical "
                f"{human(sum(p['seconds_typical'] for p in neural))} on this machine, "
                f"{human(sum(p['ray_seconds_typical'] for p in neural))} on {a.nodes} Ray node(s) "
                "(groups one after another)"
            )
        return 0
    print(report_sweep(r["out"], plots=not a.no_plots))
    print(
        f"sweep {r['out']}: {len(r['ran'])} points run, {r['skipped']} already done, "
        f"{len(r['failed'])} failed; table {r['out'] / 'results.csv'}"
    )
    for f in r["failed"]:
        print(f"failed: {f['point']}: {f['error']}", file=sys.stderr)
    return 1 if r["failed"] else 0


def cmd_report(a) -> int:
    from sonnet_jax.sweep import is_sweep_dir

    if len(a.runs) == 1 and is_sweep_dir(a.runs[0]):
        from sonnet_jax.sweep.report import report_sweep

        print(report_sweep(a.runs[0], plots=True))
        return 0
    from sonnet_jax.eval.audit import read_audit
    from sonnet_jax.eval.report import build_report
    from sonnet_jax.io.atomic import write_text

    audit = read_audit(a.audit) if a.audit else None
    paths = [Path(p) for p in a.runs]
    if a.md:
        md = Path(a.md)
    else:  # one run: its own report.md; several: beside them
        md = (
            paths[0] if len(paths) == 1 else Path(os.path.commonpath([p.absolute().parent for p in paths]))
        ) / "report.md"
    short, full = build_report(paths, plot=a.plot, title=a.title, audit=audit, details=str(md))
    write_text(md, full + "\n")
    print(short)
    return 0


def cmd_config(a) -> int:
    from sonnet_jax.config import run_key
    from sonnet_jax.overrides import describe_keys

    if a.list:
        print(describe_keys())
        return 0
    run, exe = resolve_args(a, a.model)
    print(
        json.dumps(
            {"preset": a.preset, "run_key": run_key(run), "run": run.to_dict(), "exec": exe.__dict__},
            indent=2,
            default=list,
        )
    )
    return 0


def cmd_models(a) -> int:
    from sonnet_jax.models.registry import describe_models

    print(describe_models(preset=a.preset))
    return 0


def cmd_demo(a) -> int:
    from sonnet_jax.demo import run_demo

    run_demo(Path(a.out), preset=a.preset, models=csv_list(a.models), quiet=a.quiet, seed=a.seed)
    return 0


def register(sub) -> None:
    from sonnet_jax.config import ALL_MODELS

    s = sub.add_parser("loso", help="train and evaluate one model on every leave-one-session-out fold")
    s.add_argument("--model", required=True, choices=ALL_MODELS)
    s.add_argument("--cache", help="window cache directory")
    s.add_argument("--events", help="label table CSV (always-feed only: no cache needed)")
    s.add_argument("--out", help="run directory")
    add_run_options(s)
    s.add_argument("--json", help="also write the summary JSON here")
    s.add_argument("--overwrite", action="store_true", help="replace a run directory holding another configuration")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="ray: the folds in chunks of exec.fold_chunk, one Ray task each, merged into --out",
    )
    s.add_argument("--address", help="Ray cluster address (auto or host:port); default: start a local instance")
    s.add_argument("--num-cpus", type=int, help="CPUs of a local Ray instance (default: all)")
    s.add_argument(
        "--connect-timeout",
        type=float,
        help="seconds connecting to --address may take before the command fails (default: $SONNET_JAX_RAY_TIMEOUT "
        "or 30)",
    )
    _add_plan_options(s, dry_run=True)
    s.set_defaults(fn=cmd_loso, points=1)

    s = sub.add_parser(
        "plan", help="time to result before training: fold-epochs, the step time measured here, projected wall time"
    )
    s.add_argument("--model", required=True, choices=ALL_MODELS)
    s.add_argument("--cache", required=True, help="window cache directory")
    add_run_options(s)
    s.add_argument(
        "--points", type=positive_int, default=1, help="grid points of these shapes (e.g. 12 for gamma x lr)"
    )
    _add_plan_options(s, dry_run=False)
    s.set_defaults(fn=cmd_plan)

    s = sub.add_parser("config", help="the settings a command would run with (resolved preset + --set), or every key")
    s.add_argument("--model", default="triplet-sonnet", choices=ALL_MODELS)
    add_run_options(s)
    s.add_argument("--list", action="store_true", help="every setting key with its default and meaning")
    s.set_defaults(fn=cmd_config)

    s = sub.add_parser("sweep", help="a grid of LOSO runs from a TOML file (resumable; local or Ray)")
    s.add_argument("config", help="sweep file, e.g. sweeps/gamma_lr.toml")
    s.add_argument("--out", help="sweep directory (default: runs/sweeps/<name>-<preset>)")
    s.add_argument("--preset", choices=PRESETS, help="override the file's preset (tiny for tests)")
    s.add_argument("--data", help="override the file's data: sessions directory, window cache or all_samples.npy")
    s.add_argument("--models", default="", help="only these models of the grid (comma-separated)")
    s.add_argument("--backend", choices=("local", "ray"), default="local")
    s.add_argument("--address", help="Ray cluster address (auto or host:port); default: start a local instance")
    s.add_argument("--num-cpus", type=int, help="CPUs of a local Ray instance (default: all)")
    s.add_argument(
        "--connect-timeout",
        type=float,
        help="seconds connecting to --address may take before the command fails (default: $SONNET_JAX_RAY_TIMEOUT "
        "or 30)",
    )
    s.add_argument("--no-plots", action="store_true", help="no heatmap / box plot PNGs")
    s.add_argument(
        "--no-batch-grid",
        action="store_true",
        help="train every grid point on its own (default: the gamma x lr points of a model as one batched job)",
    )
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_plan_options(s, dry_run=True)
    s.set_defaults(fn=cmd_sweep)

    s = sub.add_parser("report", help="paper-style tables (Markdown) and plots from run directories")
    s.add_argument("runs", nargs="+", help="run directories, or one sweep directory")
    s.add_argument("--plot", help="write a per-fold metrics plot (PNG) here")
    s.add_argument("--title", default="LOSO results")
    s.add_argument("--audit", help="shortcut audit JSON (sonnet-jax audit --json) to print beside Table 2")
    s.add_argument(
        "--md",
        help="write the full report (every paired test, AUC, parameter counts) here (default: RUN/report.md for one "
        "run, report.md beside several); the terminal gets Table 2 and the findings table",
    )
    s.set_defaults(fn=cmd_report)

    s = sub.add_parser("models", help="print parameter counts of every model at a preset")
    s.add_argument("--preset", default="paper", choices=PRESETS)
    s.set_defaults(fn=cmd_models)

    s = sub.add_parser("demo", help="the main job: synthetic data -> window cache -> LOSO of every model -> Table 2")
    s.add_argument("--out", default="runs/demo", help="output directory")
    s.add_argument("--preset", default="quick", choices=PRESETS)
    s.add_argument(
        "--models", default="", help="comma-separated models (default: Table 2's, sonnet_jax.demo.DEMO_MODELS)"
    )
    s.add_argument("--seed", type=int, help="training and synthetic-data seed (default: the preset's)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_demo)
