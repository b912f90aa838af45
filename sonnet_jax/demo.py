"""The main job: synthetic HHCD -> window cache -> LOSO of each model at the quick preset -> the
paper's Table 2.

The terminal gets Table 2 and the findings as a short table (finding, paper, here, paired p,
verdict); the report (OUT/report.md) puts each measured row beside the paper's (eval/report.py), the
shortcut audit of the same cache below them (bite-features-only models under the same folds,
eval/audit.py; also OUT/audit.json), and one line per finding of the paper: reproduced, not
distinguishable or reversed by a two-sided Wilcoxon signed-rank test over the per-session pairs,
with its p, and, where not reproduced, the measured facts behind that (model width at the preset,
epochs run against the cap, the share of windows predicted positive, AUC). The data are
synthetic and the quick preset's models are far smaller than the paper's: the demo shows the
pipeline end to end, not the paper's numbers.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path

from sonnet_jax.data.session import read_meta
from sonnet_jax.data.synth import write_synth
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.data.windows import build_windows
from sonnet_jax.eval.audit import audit_cache, write_audit
from sonnet_jax.eval.report import build_report
from sonnet_jax.ops import native
from sonnet_jax.presets import resolve
from sonnet_jax.sweep.data import same_params
from sonnet_jax.train.runners import run_loso

DEMO_MODELS = ("always-feed", "svm", "logistic-sgd", "triplet-tcn", "couplet-tcn", "triplet-sonnet", "couplet-sonnet")


def run_demo(
    out: Path, *, preset: str = "quick", models=DEMO_MODELS, quiet: bool = False, seed: int | None = None
) -> str:
    """Every model of `models` at `preset` (sonnet_jax.presets.PRESETS: the demo is the quick preset,
    nothing added) on the preset's synthetic sessions; writes OUT/MODEL run dirs and OUT/report.md."""
    native.ensure_built()
    t0 = time.perf_counter()
    models = tuple(models) or DEMO_MODELS
    seed_set = [f"train.seed={seed}", f"data.synth_seed={seed}"] if seed is not None else []
    data_cfg = resolve(preset, models[0], seed_set)[0].data
    data = Path("data_cache") / f"synth-{data_cfg.synth}-seed{data_cfg.synth_seed}"
    cfg = SynthConfig.preset(data_cfg.synth, seed=data_cfg.synth_seed)
    try:
        ok = same_params(read_meta(data)["params"], asdict(cfg))
    except (ValueError, KeyError, OSError):
        ok = False
    if not ok:
        print(f"[demo] generating synthetic sessions ({data_cfg.synth}) -> {data}", flush=True)
        write_synth(data, cfg)
    cache = build_windows(data, fps=data_cfg.fps, progress=not quiet)
    print(f"[demo] window cache {cache}", flush=True)
    runs = []
    for m in models:
        t = time.perf_counter()
        run, exe = resolve(preset, m, seed_set)
        run_loso(cache, run, out / m, exe, quiet=quiet)
        print(f"[demo] {m}: {time.perf_counter() - t:.1f} s", flush=True)
        runs.append(out / m)
    t = time.perf_counter()
    audit = audit_cache(cache, seed=data_cfg.synth_seed)
    write_audit(audit, out / "audit.json")
    print(f"[demo] audit: {time.perf_counter() - t:.1f} s", flush=True)
    short, text = build_report(
        runs,
        plot=str(out / "per_fold.png"),
        audit=audit,
        title=f"sonnet-jax demo ({preset} preset, synthetic HHCD)",
        details=str(out / "report.md"),
    )
    (out / "report.md").write_text(text + "\n")
    print(short)
    print(f"[demo] total {time.perf_counter() - t0:.1f} s; report in {out / 'report.md'}")
    return text
