"""The main job: synthetic HHCD -> window cache -> LOSO of each model -> paper's Table 2.

The report (OUT/report.md) puts each measured row beside the paper's (eval/report.py), the
shortcut audit of the same cache below them (bite-features-only models under the same folds,
eval/audit.py; also OUT/audit.json), and one line per finding of the paper saying whether this
run reproduces it and, where not, the measured facts behind that (model width at the preset,
epochs run against the cap, the share of windows predicted positive, AUC). The data are
synthetic and the quick preset's models are far smaller than the paper's: the demo shows the
pipeline end to end, not the paper's numbers.
"""
from __future__ import annotations

import time
from pathlib import Path

from sonnet_jax.train.config import DATA_PRESETS

# Per-model settings of the demo on top of the preset. At the quick preset a SoNNET epoch over
# 29 folds costs ~30 s on a 2-core box (XLA CPU runs its small 2-D convs far below the matmul
# roofline: benchmarks/report.md, docs/models.md). Its step costs the same per window at batch 16
# as at 32 (measured), so the demo gives the SoNNETs batch 16 (twice the updates per epoch) and
# 5 epochs: Triplet-SoNNET nMCC 0.615 in 188 s vs 0.607 in 286 s at batch 32, 8 epochs (docs/models.md).
DEMO_RUN_OVERRIDES = {
    "quick": {"triplet-sonnet": {"max_epochs": 5, "batch_size": 16},
              "couplet-sonnet": {"max_epochs": 5, "batch_size": 16}},
}

def run_demo(out: Path, *, preset: str = "quick", models=(), quiet: bool = False, seed: int = 0) -> str:
    from sonnet_jax.data.session import read_meta
    from sonnet_jax.data.synth import SynthConfig, write_synth
    from sonnet_jax.data.windows import build_windows
    from sonnet_jax.eval.audit import audit_cache, write_audit
    from sonnet_jax.eval.report import report_runs
    from sonnet_jax.train.runners import run_loso

    t0 = time.perf_counter()
    dp = DATA_PRESETS[preset]
    data = Path("data_cache") / f"synth-{dp['synth']}-seed{seed}"
    cfg = SynthConfig.preset(dp["synth"], seed=seed)
    try:
        ok = SynthConfig.from_params(read_meta(data)["params"]) == cfg
    except ValueError:
        ok = False
    if not ok:
        print(f"[demo] generating synthetic sessions ({dp['synth']}) -> {data}", flush=True)
        write_synth(data, cfg)
    cache = build_windows(data, fps=dp["fps"], progress=not quiet)
    print(f"[demo] window cache {cache}", flush=True)
    runs = []
    for m in models:
        t = time.perf_counter()
        run_loso(cache, m, out / m, preset=preset, seed=seed, quiet=quiet,
                 **DEMO_RUN_OVERRIDES.get(preset, {}).get(m, {}))
        print(f"[demo] {m}: {time.perf_counter() - t:.1f} s", flush=True)
        runs.append(out / m)
    audit = audit_cache(cache, seed=seed)
    write_audit(audit, out / "audit.json")
    text = report_runs(runs, plot=str(out / "per_fold.png"), audit=audit,
                       title=f"sonnet-jax demo ({preset} preset, synthetic HHCD)")
    (out / "report.md").write_text(text + "\n")
    print(text)
    print(f"[demo] total {time.perf_counter() - t0:.1f} s; report in {out / 'report.md'}")
    return text
