"""The end-to-end demo case: wall time of ``sonnet_jax.demo.run_demo`` (synthetic sessions, window
cache, LOSO of each model, report) in a temporary folder, with each model's timings.json.

Result (report.json's ``demo``): ``preset``, ``models``, ``wall_s``, ``per_model`` (model ->
its run directory's timings.json) and ``note`` (what the run stands for).
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
import time
from pathlib import Path

from benchmarks.cases import DemoCase
from sonnet_jax.demo import DEMO_MODELS


def run_demo_case(dc: DemoCase) -> dict:
    from sonnet_jax.demo import run_demo

    preset, models = dc.preset, tuple(dc.models)
    with tempfile.TemporaryDirectory(prefix="sonnet-bench-demo-") as tmp:
        buf = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(buf):
            run_demo(Path(tmp), preset=preset, models=models, quiet=True)
        wall = time.perf_counter() - t0
        per_model = {}
        for m in models:
            p = Path(tmp) / m / "timings.json"
            if p.exists():
                per_model[m] = json.loads(p.read_text())
    reduced = preset == "tiny" or models != DEMO_MODELS
    return {
        "preset": preset,
        "models": list(models),
        "wall_s": wall,
        "per_model": per_model,
        "note": (
            f"tiny preset (4 sessions, at most 3 epochs), {len(models)} of the demo's {len(DEMO_MODELS)} "
            "models: a reduced stand-in for the quick demo sweep (`--size full` runs that)"
            if reduced
            else "the quick demo sweep (`sonnet-jax demo`)"
        ),
    }
