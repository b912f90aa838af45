"""Robot-side commands: the deployable model, its bundle, policy replay."""

from __future__ import annotations

import json
from pathlib import Path

from sonnet_jax.arch import MODEL_NAMES
from sonnet_jax.cli.common import add_run_options, csv_list, resolve_args


def cmd_train_deploy(a) -> int:
    from sonnet_jax.io.outdir import check_output, check_run_mode
    from sonnet_jax.ops import native
    from sonnet_jax.train.runners import run_deploy

    check_output(a.out, "run", protect=(a.cache,), what="the run directory")  # before any data is read
    check_run_mode(a.out, "deploy")
    native.ensure_built()
    run, exe = resolve_args(a, a.model, a.cache)
    info = run_deploy(a.cache, run, a.out, exe, quiet=a.quiet, overwrite=a.overwrite)
    print(json.dumps(info, indent=2))
    return 0


def cmd_export(a) -> int:
    from sonnet_jax.deploy.export import export_bundle

    out = export_bundle(a.run, a.out, fold=a.fold, onnx=a.onnx, overwrite=a.overwrite)
    m = json.loads((Path(out) / "manifest.json").read_text())
    print(
        f"wrote bundle {out}: {m['model']['name']} ({m['training']['checkpoint']}), "
        f"{m['inputs']['window_frames']} frames at {m['inputs']['fps']:g} fps x {m['inputs']['width']} features "
        f"per diner, threshold {m['decision']['threshold']:g}, "
        f"time-since-last-bite factor {m['robot']['time_since_last_bite_factor']:g}"
        + (f"; ONNX graph {m['onnx']['file']} (opset {m['onnx']['opset']})" if "onnx" in m else "")
    )
    return 0


def cmd_replay(a) -> int:
    from sonnet_jax.deploy.replay import format_summary, replay, summary_json

    s = replay(
        a.bundle,
        a.sessions,
        list(csv_list(a.session)),
        target=a.target,
        tolerance_s=a.tolerance,
        bite_source=a.bite_source,
        tslb_factor=a.tslb_factor,
        interval_s=a.interval,
        plot=a.plot,
        plot_diner=a.plot_diner,
        backend=a.backend,
        **{
            k: v
            for k, v in (
                ("feed_duration_s", a.feed_duration),
                ("mouth_open", a.mouth_open),
                ("mouth_close", a.mouth_close),
                ("prompt_to_feed_s", a.prompt_to_feed),
            )
            if v is not None
        },
    )
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(summary_json(s))
    print(format_summary(s))
    return 0


def register(sub) -> None:
    s = sub.add_parser("train-deploy", help="train the deployable model on 80 %% of all windows (20 %% early stopping)")
    s.add_argument("--cache", required=True, help="window cache directory")
    s.add_argument("--out", required=True, help="run directory")
    s.add_argument("--model", default="couplet-sonnet", choices=MODEL_NAMES)
    add_run_options(s)
    s.add_argument("--overwrite", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(fn=cmd_train_deploy)

    s = sub.add_parser(
        "export", help="write a deployment bundle (safetensors weights + checksummed manifest) from a run"
    )
    s.add_argument("run", help="run directory (train-deploy; or loso with --fold)")
    s.add_argument("--out", required=True, help="bundle directory to write")
    s.add_argument("--fold", help="LOSO fold (test session id, e.g. 07) to export (default: train-deploy's 'all')")
    s.add_argument(
        "--onnx", action="store_true", help="also write the model as an ONNX graph (model.onnx; needs the [onnx] extra)"
    )
    s.add_argument("--overwrite", action="store_true", help="replace an existing bundle at --out (nothing else)")
    s.set_defaults(fn=cmd_export)

    s = sub.add_parser(
        "replay",
        help="replay held-out sessions through the learned, fixed-interval, mouth-open and always-feed policies",
    )
    s.add_argument("bundle", help="bundle directory (sonnet-jax export)")
    s.add_argument("--sessions", required=True, help="sessions directory (synth/import)")
    s.add_argument("--session", required=True, help="session id(s) to replay, comma-separated (e.g. 07 or 01,02)")
    s.add_argument("--target", help="one target diner: position 1-3 or an id like 07_2 (default: all three)")
    s.add_argument("--tolerance", type=float, default=3.0, help="seconds a feed may be off a real bite (default 3)")
    s.add_argument(
        "--bite-source",
        choices=("policy", "real"),
        default="policy",
        help="bite features from the policy's own feeds (the robot; default) or the diner's real bites",
    )
    s.add_argument(
        "--tslb-factor",
        type=float,
        help="time-since-last-bite factor (default: the bundle's 1/5 with policy bites, 1 with real bites)",
    )
    s.add_argument(
        "--interval",
        type=float,
        default=44.5,
        help="fixed-interval wait in s after the robot is back at its waiting position (default 44.5)",
    )
    s.add_argument(
        "--feed-duration",
        type=float,
        help="seconds a feed takes, during which no new feed can start (default 14: the paper's ~5 s to "
        "the waiting position after picking food + ~9 s approach)",
    )
    s.add_argument(
        "--mouth-open",
        type=float,
        help="Mouth-Open policy: opening (|p66 - p62| / |p45 - p36|) that counts as open (default 0.22)",
    )
    s.add_argument(
        "--mouth-close",
        type=float,
        help="Mouth-Open policy: opening below which the mouth counts as closed (default 0.16)",
    )
    s.add_argument(
        "--prompt-to-feed",
        type=float,
        help="Mouth-Open policy: seconds the mouth must stay open before the robot feeds (default 0.2)",
    )
    s.add_argument(
        "--backend",
        choices=("auto", "numpy", "onnx"),
        default="auto",
        help="learned policy's runtime backend (default auto: ONNX Runtime when the bundle has a graph)",
    )
    s.add_argument("--plot", help="write the timeline plot (PNG) of one diner here")
    s.add_argument("--plot-diner", help="diner of the plot (default: the first replayed)")
    s.add_argument("--json", help="also write the summary JSON here")
    s.set_defaults(fn=cmd_replay)
