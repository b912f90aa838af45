"""The benchmark suite: how fast a LOSO sweep trains, against the sequential strategy, Keras and the roofline.

    python -m benchmarks run --size ci      # a few minutes on 2 cores (CI)
    python -m benchmarks run --size full    # the complete set (a bigger box, or patience)

Writes ``benchmarks/report.md`` and ``benchmarks/report.json`` (the same figures). Every figure
is measured in this process, in this run; none is pasted from elsewhere. Each timing is the
median of repeated calls after a warm-up call.

Sections
- ``roofline``: fp32 2048 x 2048 matmul GFLOP/s of this machine (benchmarks/bench_models.py).
- ``loso``: one LOSO epoch call (``Engine.run_epoch``: S steps for K fold slots, with the trainer's
  epoch driver, ``exec.epoch_driver``; some cases force the other driver side by side) on
  synthetic random windows of the right shape, per neural model, for the vmapped strategy at
  several K and for the sequential strategy (one fold's epoch; K folds take K such calls, so its
  fold-windows/s does not depend on K). Records compile seconds, XLA's planned temp bytes of the
  program, the process peak RSS during the case, and GFLOP/s from XLA's cost analysis
  (benchmarks/loso_case.py).
- ``keras``: the same architecture in Keras 3 on TensorFlow (benchmarks/keras_ref.py), one
  fold's epoch with ``model.fit`` as the reference trained (folds one after another). Optional:
  skipped, and said so in the report, when Keras/TensorFlow/keras-tcn are not installed
  (benchmarks/keras_case.py).
- ``demo``: end-to-end wall time of the demo (``sonnet_jax.demo.run_demo``): the tiny preset at
  ``--size ci`` (labelled as such), the quick preset at ``--size full`` (benchmarks/demo_case.py).
- ``latency``: the robot-side decision latency, one window on one thread, each model at paper size,
  numpy and ONNX Runtime side by side (benchmarks/bench_latency.py; not at ``--size smoke``).

A time budget (``--budget-s``) guards CI: once it is spent the remaining cases are skipped and
listed as skipped (slowness never fails the run; only a crash does).

Files by job: benchmarks/cases.py (shapes, case types, the plan of each size), machine.py (CPU,
memory, RSS), loso_case.py, keras_case.py, demo_case.py (one runner per case type), derived.py
(ratios and the headline), report.py (report.json and report.md). This module runs a plan: it
walks the cases in order under the time budget and hands each to the runner of its type
(:data:`RUNNERS`); a new kind of benchmark adds a case type, a runner, a handler here and a
report section (report.SECTIONS). The names below are looked up here at run time, so a test can
replace ``suite.size_plan``, ``suite.run_epoch_case``, ``suite.run_keras_case`` or
``suite.keras_status``.
"""

from __future__ import annotations

import math
import os
import time
import traceback

import numpy as np

from benchmarks.bench_winograd import WinogradCase, run_winograd_case, with_winograd
from benchmarks.cases import (  # noqa: F401 (re-exported: the suite's public names)
    DEMO_MODELS,
    NEURAL,
    SHAPES,
    SIZES,
    Case,
    DemoCase,
    KerasCase,
    LatencyCase,
    auto_driver,
    other_driver,
    shape_spec,
    shapes_text,
    size_plan,
)
from benchmarks.demo_case import run_demo_case
from benchmarks.derived import add_derived
from benchmarks.keras_case import keras_status, needs, run_keras_case
from benchmarks.loso_case import RandomWindows, run_epoch_case
from benchmarks.machine import load, loadavg, machine_info
from benchmarks.report import jsonable, render_report, write_report  # noqa: F401

# sizes with the "paper scale on this machine" table, and the seconds it may add (starts no case after that)
PAPER_SCALE_SIZES = {"ci": 150.0, "full": 3600.0}


def _error(label: str, e: Exception) -> dict:
    return {"label": label, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]}


class _Run:
    """One suite run's state: results, the budget clock, the data per shapes and what earlier cases
    measured (memory per fold, step time, compile time: to skip a case that would overrun)."""

    def __init__(self, res: dict, budget: float, *, keras: bool, demo: bool, log):
        self.res, self.budget, self.keras, self.demo, self.log = res, budget, keras, demo, log
        self.t_start = time.perf_counter()
        self.datas: dict[str, RandomWindows] = {}
        self.per_fold_bytes: dict[tuple, float] = {}
        self.seq_calls: dict[tuple, object] = {}  # (model, shapes, driver) -> one more call of the sequential case
        self.per_step: dict[tuple, float] = {}  # (model, shapes, driver) -> seconds per fold-step measured so far
        self.compile_max: dict[tuple, float] = {}  # (model, shapes) -> longest compile measured so far

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start

    @property
    def deadline(self) -> float:
        return self.t_start + self.budget

    def data(self, shapes: str) -> RandomWindows:
        if shapes not in self.datas:
            self.datas[shapes] = RandomWindows(shapes)
        return self.datas[shapes]

    def skip(self, label: str, why: str) -> None:
        self.res["skipped"].append({"label": label, "why": why})

    def estimate(self, c: Case) -> float | None:
        """Seconds `c` should take (compile + warm-up + one timed call), from cases already measured."""
        t = self.per_step.get((c.model, c.shapes, c.driver))
        if t is None:
            return None
        K = c.folds if c.strategy == "vmap" else 1
        return self.compile_max.get((c.model, c.shapes), 0.0) + (0 if c.compile_only else 2 * t * K * c.steps)

    # ---- one handler per case type ------------------------------------------------------
    def loso(self, c: Case) -> None:
        res, left = self.res, self.budget - self.elapsed()
        if left < 0:
            return self.skip(c.label, "time budget spent")
        est = self.estimate(c)
        if est is not None and est > left:
            self.skip(
                c.label,
                f"would overrun the time budget (estimated {est:.0f} s from the cases measured, {left:.0f} s left)",
            )
            self.log(f"[bench] {c.label}: skipped (estimated {est:.0f} s, {left:.0f} s left)")
            return
        data = self.data(c.shapes)
        try:
            load0 = load()
            twin = (c.model, c.shapes, c.driver)
            r, call = run_epoch_case(
                c,
                data,
                per_fold_bytes=self.per_fold_bytes.get((c.model, c.shapes)),
                deadline=self.deadline,
                partner=self.seq_calls.get(twin) if c.strategy == "vmap" else None,
            )
            if c.strategy == "sequential" and call is not None:
                self.seq_calls[twin] = call  # timed again next to each vmap case of the same model
            r["loadavg"] = load0
        except Exception as e:  # noqa: BLE001 - one failing case is reported, the rest still run
            res["errors"].append(_error(c.label, e))
            self.log(f"[bench] {c.label}: ERROR {e}")
            return
        if (
            c.strategy == "vmap"
            and c.folds == 1
            and "fold_windows_per_s" in r
            and math.isfinite(r.get("xla_epoch_bytes", float("nan")))
        ):
            self.per_fold_bytes[(c.model, c.shapes)] = r["xla_epoch_bytes"]
        res["loso"].append(r)
        if "compile_s" in r:
            key = (c.model, c.shapes)
            self.compile_max[key] = max(self.compile_max.get(key, 0.0), r["compile_s"])
        if "fold_windows_per_s" in r:
            K = c.folds if c.strategy == "vmap" else 1
            key = (c.model, c.shapes, c.driver)
            self.per_step[key] = max(self.per_step.get(key, 0.0), r["epoch_s"] / (K * c.steps))
            msg = (
                f"{r['fold_windows_per_s']:.1f} fold-windows/s, compile {r['compile_s']:.1f} s, "
                f"call {r['call_median_s']:.2f} s (chunk {r['chunk']})"
            )
        else:
            msg = r.get("error") or (
                f"compile {r['compile_s']:.1f} s, XLA {r['xla_epoch_bytes'] / 2**30:.2f} GiB, "
                f"{r['xla_gflop_per_step']:.1f} GFLOP/step"
            )
        self.log(f"[bench] {c.label}: {msg} [{self.elapsed():.0f} s]")

    def keras_case(self, k: KerasCase) -> None:
        res = self.res
        if not self.keras:
            return self.skip(k.label, "--no-keras")
        if res["keras_status"] is None:
            res["keras_status"] = keras_status()
        missing = [m for m in needs(k) if not res["keras_status"].get(m)]
        if missing:
            return self.skip(k.label, f"not installed: {', '.join(missing)} (pip install -e .[keras])")
        if self.elapsed() > self.budget:
            return self.skip(k.label, "time budget spent")
        data = self.data(k.shapes)
        try:
            load0 = load()
            r = run_keras_case(k, data, deadline=self.deadline)
            r["loadavg"] = load0
        except Exception as e:  # noqa: BLE001
            res["errors"].append(_error(k.label, e))
            self.log(f"[bench] keras {k.model} {k.shapes}: ERROR {e}")
            return
        res["keras"].append(r)
        self.log(f"[bench] keras {k.model} {k.shapes}: {r['windows_per_s']:.1f} windows/s [{self.elapsed():.0f} s]")

    def demo_case(self, d: DemoCase) -> None:
        if not self.demo:
            return self.skip(d.label, "--no-demo")
        if self.elapsed() > self.budget:
            return self.skip(d.label, "time budget spent")
        try:
            self.res["demo"] = run_demo_case(d)
            self.log(f"[bench] demo ({d.preset}): {self.res['demo']['wall_s']:.1f} s [{self.elapsed():.0f} s]")
        except Exception as e:  # noqa: BLE001
            self.res["errors"].append(_error("demo", e))

    def latency_case(self, c: LatencyCase) -> None:
        if self.elapsed() > self.budget:
            return self.skip(c.label, "time budget spent")
        try:
            from benchmarks.bench_latency import run_latency

            self.res["latency"] = run_latency(ticks=c.ticks, log=self.log)
            self.log(f"[bench] {c.label} [{self.elapsed():.0f} s]")
        except Exception as e:  # noqa: BLE001
            self.res["errors"].append(_error("latency", e))

    def winograd_case(self, c: WinogradCase) -> None:
        if self.elapsed() > self.budget:
            return self.skip(c.label, "time budget spent")
        try:
            self.res["winograd"] = run_winograd_case(
                c,
                self.res["roofline_gflops"],
                self.res["machine"]["fma_peak"],
                deadline=self.deadline,
                keras=self.keras,
                log=self.log,
            )
            self.log(f"[bench] {c.label} [{self.elapsed():.0f} s]")
        except Exception as e:  # noqa: BLE001
            self.res["errors"].append(_error("winograd", e))


# case type -> the _Run handler that runs it
RUNNERS = {
    Case: _Run.loso,
    KerasCase: _Run.keras_case,
    DemoCase: _Run.demo_case,
    LatencyCase: _Run.latency_case,
    WinogradCase: _Run.winograd_case,
}


def run_suite(
    size: str = "ci",
    out_dir: str | os.PathLike = "benchmarks",
    *,
    budget_s: float | None = None,
    keras: bool = True,
    demo: bool = True,
    log=print,
) -> dict:
    """Run the plan of `size`, write OUT/report.json and OUT/report.md, and return the results."""
    from benchmarks.bench_models import matmul_roofline
    from sonnet_jax.ops import native

    plan = size_plan(size)
    budget = plan["budget_s"] if budget_s is None else float(budget_s)
    native.ensure_built()  # as the sonnet-jax command on first use: exec.conv_impl="auto" may pick it
    res = {
        "size": size,
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": machine_info(),
        "budget_s": budget,
        "roofline_gflops": None,
        "loso": [],
        "keras": [],
        "demo": None,
        "latency": None,
        "winograd": None,
        "skipped": [],
        "errors": [],
        "keras_status": None,
    }
    run = _Run(res, budget, keras=keras, demo=demo, log=log)
    log(
        f"[bench] size {size}, budget {budget:.0f} s, {res['machine']['cpus']} CPUs, "
        f"backend {res['machine']['backend']}"
    )
    res["roofline_gflops"] = float(np.median([matmul_roofline() for _ in range(3)]))
    log(f"[bench] matmul roofline {res['roofline_gflops']:.1f} GFLOP/s")
    for item in with_winograd(plan["order"], size):
        handler = RUNNERS.get(type(item))
        if handler is None:
            raise TypeError(f"size {size!r}: no runner for plan item {item!r}")
        handler(run, item)
    if size in PAPER_SCALE_SIZES:  # its own budget, after the plan (benchmarks/paper_scale.py)
        from benchmarks.paper_scale import run_paper_scale

        try:
            res["paper_scale"] = run_paper_scale(
                keras=keras, log=log, deadline=time.perf_counter() + PAPER_SCALE_SIZES[size]
            )
        except Exception as e:  # noqa: BLE001
            res["errors"].append(_error("paper scale", e))
    res["wall_s"] = run.elapsed()
    res["machine"]["loadavg_end"] = loadavg()
    add_derived(res)
    out = write_report(res, out_dir)
    log(f"[bench] wrote {out / 'report.md'} and {out / 'report.json'} ({res['wall_s']:.0f} s)")
    return res
