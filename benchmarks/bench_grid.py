"""Grid batching vs one run per grid point, side by side in one process.

    python -m benchmarks grid [--model triplet-tcn] [--gammas 1,10] [--lrs 3e-4,1e-3]
                                    [--max-epochs 4] [--preset quick] [--cache DIR]

Trains the same gamma x lr grid over every LOSO fold twice: every point its own `run_loso`
(its own compiled programs), then all points as one `run_loso_grid` job (one program whose slots
are (point, fold) pairs). Each point is the preset's RunConfig of the model with ``model.gamma``
and ``train.lr`` overridden; both runs use the preset's ExecConfig. Prints wall time of each, the
ratio, and the largest per-point difference in mean test nMCC between the two (they should agree:
tests/test_grid_batch.py).
Early stopping is switched off (patience = max epochs) so both do the same number of fold-epochs.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def default_cache(data_cfg) -> Path:
    """The demo's window cache for a DataConfig (generated like the demo does when missing)."""
    from sonnet_jax.data.synth import write_synth
    from sonnet_jax.data.synth_config import SynthConfig
    from sonnet_jax.data.windows import build_windows

    data = Path("data_cache") / f"synth-{data_cfg.synth}-seed{data_cfg.synth_seed}"
    if not (data / "meta.json").exists():
        write_synth(data, SynthConfig.preset(data_cfg.synth, seed=data_cfg.synth_seed))
    return Path(build_windows(data, fps=data_cfg.fps, progress=False))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks grid", description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="triplet-tcn")
    ap.add_argument("--gammas", default="1,10")
    ap.add_argument("--lrs", default="3e-4,1e-3")
    ap.add_argument("--max-epochs", type=int, default=4)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--cache")
    ap.add_argument("--json", help="also write the figures here")
    a = ap.parse_args(argv)
    from sonnet_jax.ops import native
    from sonnet_jax.overrides import override
    from sonnet_jax.presets import resolve
    from sonnet_jax.train.runners import run_loso, run_loso_grid

    native.ensure_built()  # as the sonnet-jax command on first use
    base, exe = resolve(a.preset, a.model, {"train.max_epochs": a.max_epochs, "train.patience": a.max_epochs})
    cache = Path(a.cache) if a.cache else default_cache(base.data)
    grid = [{"gamma": int(g), "lr": float(lr)} for g in a.gammas.split(",") for lr in a.lrs.split(",")]
    runs = [override(base, f"model.gamma={g['gamma']}", f"train.lr={g['lr']!r}") for g in grid]
    out = {"model": a.model, "preset": a.preset, "grid": grid, "max_epochs": a.max_epochs, "cache": str(cache)}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        single = [run_loso(cache, run, Path(tmp) / f"p{i}", exe, quiet=True) for i, run in enumerate(runs)]
        out["per_point_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        batched = run_loso_grid(
            cache, runs, [Path(tmp) / f"b{i}" for i in range(len(grid))], exe, state_dir=Path(tmp) / "group", quiet=True
        )
        out["batched_s"] = time.perf_counter() - t0
        timings = json.loads((Path(tmp) / "b0" / "timings.json").read_text())
        out["fold_epochs_batched"] = timings["fold_epochs"] * len(grid)
    out["speedup"] = out["per_point_s"] / out["batched_s"]
    out["nmcc_per_point"] = [s["mean"]["nmcc"] for s in single]
    out["nmcc_batched"] = [s["mean"]["nmcc"] for s in batched]
    out["max_abs_nmcc_diff"] = max(abs(x - y) for x, y in zip(out["nmcc_per_point"], out["nmcc_batched"]))
    print(f"{a.model} {len(grid)} points x {single[0]['folds']} folds, {a.max_epochs} epochs, preset {a.preset}:")
    print(f"  one run per point: {out['per_point_s']:.1f} s")
    print(f"  batched grid:      {out['batched_s']:.1f} s   ({out['speedup']:.2f}x)")
    print(
        "  mean test nMCC per point, per-point vs batched: "
        + ", ".join(f"{x:.3f}/{y:.3f}" for x, y in zip(out["nmcc_per_point"], out["nmcc_batched"]))
    )
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0
