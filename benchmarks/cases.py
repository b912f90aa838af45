"""What the suite measures: the shapes, the case types and the plan of each suite size.

A plan (:func:`size_plan`) is ``{"order": [case, ...], "budget_s": seconds}``; the cases run in
that order (most important first: the time budget skips from the end). Case types:

- :class:`Case`: one LOSO epoch call of the trainer (benchmarks/loso_case.py);
- :class:`KerasCase`: one fold's epoch of the Keras 3 reference (benchmarks/keras_case.py);
- :class:`DemoCase`: the end-to-end demo (benchmarks/demo_case.py).

Shapes (:data:`SHAPES`) name a project preset (sonnet_jax.presets.PRESETS: its window frame rate,
dropped feature groups, batch size and model widths) plus how many synthetic windows to hold.
"""

from __future__ import annotations

from dataclasses import dataclass

from sonnet_jax.config import NEURAL_MODELS as NEURAL
from sonnet_jax.demo import DEMO_MODELS

# shapes = a project preset plus how many synthetic windows to hold (and optionally another batch)
SHAPES = {
    "tiny": {"preset": "tiny", "windows": 96},
    "quick": {"preset": "quick", "windows": 1024},
    "paper": {"preset": "paper", "windows": 768},
    # the paper-size SoNNET step inside the trainer's epoch, at a batch this box runs in seconds
    "paper-b8": {"preset": "paper", "windows": 256, "batch": 8},
}


def shape_spec(shapes: str):
    """(FeatureSpec, batch size) of a shapes key, from the preset's own RunConfig (every model of a
    preset shares the window shape; the batch is the preset's, not a per-model override)."""
    from sonnet_jax.presets import get_preset
    from sonnet_jax.spec import FeatureSpec

    run = get_preset(SHAPES[shapes]["preset"]).run
    return (FeatureSpec.from_drop(run.data.drop, fps=run.data.fps), SHAPES[shapes].get("batch", run.train.batch_size))


def shapes_text() -> str:
    from sonnet_jax.models.registry import model_config

    parts = []
    for k, v in SHAPES.items():
        spec, B = shape_spec(k)
        sm, tm = model_config("triplet-sonnet", v["preset"]), model_config("triplet-tcn", v["preset"])
        parts.append(
            f"{k} = T={spec.frames} frames ({spec.fps:g} fps), F={spec.width} features per diner, B={B}, "
            f"SoNNET w={sm.w:g}, TCN {tm.tcn_filters} filters"
        )
    return "; ".join(parts)


@dataclass(frozen=True)
class Case:
    model: str
    shapes: str  # key of SHAPES
    strategy: str  # "vmap" | "sequential" (exec.strategy)
    folds: int  # K fold slots in one call (sequential: 1)
    steps: int  # S optimizer steps per epoch call
    reps: int  # timed calls after the warm-up call
    compile_only: bool = False  # compile, memory and flops only (too slow to run at this size)
    driver: str = "auto"  # the trainer's exec.epoch_driver: "auto" (its default) | "scan" | "loop"
    remat: str = "off"  # exec.remat: "off" | "conv" | "full" (the SoNNET blocks recomputed in the backward)

    @property
    def label(self) -> str:
        k = f"K={self.folds}" if self.strategy == "vmap" else "1 fold"
        d = f", {self.driver} driver" if self.driver != "auto" else ""
        r = f", remat {self.remat}" if self.remat != "off" else ""
        return f"{self.model} {self.shapes} {self.strategy} {k}{d}{r}" + (
            " (compile only)" if self.compile_only else ""
        )


@dataclass(frozen=True)
class KerasCase:
    model: str
    shapes: str
    steps: int
    reps: int

    @property
    def label(self) -> str:
        return f"{self.model} {self.shapes} keras"


@dataclass(frozen=True)
class DemoCase:
    preset: str  # sonnet_jax.config preset the demo runs at
    models: tuple[str, ...] = DEMO_MODELS

    @property
    def label(self) -> str:
        return f"demo ({self.preset} preset)"


@dataclass(frozen=True)
class LatencyCase:
    """The robot-side decision latency (benchmarks/bench_latency.py): one window, one thread, every
    model at paper size, numpy and ONNX Runtime side by side, median of `ticks` decisions."""

    ticks: int = 7

    @property
    def label(self) -> str:
        return f"latency ({self.ticks} ticks)"


def _loso_cases(models, shapes, ks, steps, reps):
    out = []
    for m in models:
        out.append(Case(m, shapes, "sequential", 1, steps, reps))
        out += [Case(m, shapes, "vmap", k, steps, reps) for k in ks]
    return out


def auto_driver() -> str:
    """The epoch driver the trainer picks by default on this backend (Engine.epoch_driver for "auto")."""
    from types import SimpleNamespace

    from sonnet_jax.config import ExecConfig
    from sonnet_jax.train.engine import Engine

    return Engine.epoch_driver.fget(SimpleNamespace(exe=ExecConfig()))


def other_driver() -> str:
    return "scan" if auto_driver() == "loop" else "loop"


SIZES = ("smoke", "ci", "full")


def size_plan(size: str) -> dict:
    """The cases of a suite size, in the order they run (most important first)."""
    if size == "ci":
        # 2-core box: compile dominates and paper-size steps take seconds to minutes, so: few
        # steps, the K curve for the cheap model only, each expensive case after the cheap ones (the
        # time budget skips from the end), paper shapes for the TCN (one step), and a compile-only look
        # (memory, flops) at the paper-size SoNNET, one step of which takes minutes here
        # steps: a whole quick epoch (~29 steps per fold) for the cheap TCNs, 4 for the SoNNETs
        alt = other_driver()

        def q(m, st, k, d="auto", reps=3):
            return Case(m, "quick", st, k, 29 if "tcn" in m else 4, reps, driver=d)

        order = [
            q("triplet-tcn", "sequential", 1),
            q("triplet-tcn", "sequential", 1, alt),
            q("triplet-tcn", "vmap", 1),
            q("triplet-tcn", "vmap", 4),
            q("triplet-tcn", "vmap", 8),
            q("triplet-tcn", "vmap", 8, alt),
            KerasCase("triplet-tcn", "quick", 29, 3),
            q("triplet-sonnet", "sequential", 1),
            q("triplet-sonnet", "sequential", 1, alt),
            KerasCase("triplet-sonnet", "quick", 4, 3),
            DemoCase("tiny", ("always-feed", "svm", "triplet-tcn", "triplet-sonnet")),
            LatencyCase(7),
            Case("triplet-tcn", "paper", "sequential", 1, 1, 2),
            Case("triplet-tcn", "paper", "sequential", 1, 1, 2, driver=alt),
            KerasCase("triplet-tcn", "paper", 2, 2),
            q("couplet-tcn", "sequential", 1),
            q("couplet-tcn", "vmap", 8),
            q("triplet-sonnet", "vmap", 8, reps=2),
            q("triplet-sonnet", "vmap", 4, reps=2),
            q("couplet-sonnet", "sequential", 1),
            Case("triplet-tcn", "paper", "vmap", 4, 1, 1),
            Case("triplet-sonnet", "paper", "sequential", 1, 1, 0, compile_only=True),
            Case("triplet-sonnet", "paper-b8", "sequential", 1, 2, 1),
            Case("triplet-sonnet", "paper-b8", "vmap", 2, 2, 1),
            # what one paper fold's memory costs in step time (exec.remat): XLA's plan at B = 128 and the
            # step at B = 8, per mode, side by side (the "off" rows are the two cases above)
            *(
                Case("triplet-sonnet", "paper", "sequential", 1, 1, 0, compile_only=True, remat=m)
                for m in ("conv", "full")
            ),
            *(Case("triplet-sonnet", "paper-b8", "sequential", 1, 2, 1, remat=m) for m in ("conv", "full")),
        ]
        return {"order": order, "budget_s": 420.0}
    if size == "smoke":
        # seconds, for the test suite: every code path of the suite at the tiny preset
        order = [
            Case("triplet-tcn", "tiny", "sequential", 1, 2, 1),
            Case("triplet-tcn", "tiny", "vmap", 2, 2, 1),
            Case("couplet-sonnet", "tiny", "sequential", 1, 1, 1),
            Case("couplet-sonnet", "tiny", "vmap", 2, 1, 1),
            Case("couplet-sonnet", "tiny", "sequential", 1, 1, 0, compile_only=True),
        ]
        return {"order": order, "budget_s": 300.0}
    if size == "full":
        alt = other_driver()
        order = []
        for m in NEURAL:
            order += _loso_cases((m,), "quick", (1, 4, 8, 30), 8, 3)
            order += [Case(m, "quick", st, k, 8, 3, driver=alt) for st, k in (("sequential", 1), ("vmap", 8))]
            order.append(KerasCase(m, "quick", 16, 3))
        order += [DemoCase("quick", DEMO_MODELS), LatencyCase(20)]
        for m in ("triplet-tcn", "couplet-tcn"):
            order += _loso_cases((m,), "paper", (1, 4, 8, 30), 2, 2)
            order += [Case(m, "paper", "sequential", 1, 2, 2, driver=alt), KerasCase(m, "paper", 4, 2)]
        for m in ("triplet-sonnet", "couplet-sonnet"):
            order += _loso_cases((m,), "paper", (1, 4, 8, 30), 1, 1)
            order += [Case(m, "paper", "sequential", 1, 1, 1, driver=alt), KerasCase(m, "paper", 1, 1)]
        return {"order": order, "budget_s": 6 * 3600.0}
    raise ValueError(f"unknown size {size!r}; choose from {SIZES}")
