"""The benchmarks' one entry point:

    python -m benchmarks run --size smoke|ci|full [--out-dir benchmarks] [--budget-s S] [--no-keras] [--no-demo]
    python -m benchmarks list [--size ci]        the cases a size runs, in order
    python -m benchmarks CASE --help             one case on its own (CASES below), with its own arguments

`run` is the suite (benchmarks/suite.py: report.md and report.json); each CASE is one benchmark module's
``main`` (gpu is what benchmarks/gpu.sh runs)."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# case -> (its module under benchmarks/, what it measures); `python -m benchmarks CASE ARGS` runs its main(ARGS)
CASES = {
    "models": ("bench_models", "the paper-shape step per conv formulation against Keras; vmapped vs sequential folds"),
    "winograd": ("bench_winograd", "Winograd against direct convolution; the paper step against Keras"),
    "latency": ("bench_latency", "the robot-side decision latency, numpy and ONNX Runtime"),
    "grid": ("bench_grid", "a batched gamma x lr grid against one run per point"),
    "cache-check": ("cache_check", "the window cache's integrity check at the paper's size"),
    "bnrelu": ("bench_bnrelu", "the fused batch norm + ReLU against XLA's at the SoNNET's block shapes"),
    "alloc": ("bench_alloc", "page faults and time per training step, per glibc malloc setting"),
    "build": ("bench_build", "the native library's build time per number of units compiled at once"),
    "gpu": ("bench_gpu", "the paper-size 30-fold epoch on one GPU (benchmarks/gpu.sh)"),
}
SIZES = ("smoke", "ci", "full")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks",
        description="sonnet-jax benchmarks: the suite (run) and its cases (each on its own: CASE --help)",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the suite, write report.md and report.json")
    r.add_argument(
        "--size",
        default="ci",
        choices=SIZES,
        help="smoke: seconds, tiny shapes (tests); ci: a few minutes; full: hours",
    )
    r.add_argument(
        "--out-dir",
        default=os.path.dirname(os.path.abspath(__file__)),
        help="where report.md and report.json go (default: benchmarks/)",
    )
    r.add_argument(
        "--budget-s",
        type=float,
        default=None,
        help="skip the remaining cases once this many seconds are spent "
        "(default: the size's own budget: smoke 300, ci 420, full 6 h)",
    )
    r.add_argument("--no-keras", action="store_true", help="skip the Keras/TensorFlow reference")
    r.add_argument("--no-demo", action="store_true", help="skip the end-to-end demo")
    ls = sub.add_parser("list", help="the cases a suite size runs, in order, and the cases that run alone")
    ls.add_argument("--size", default="ci", choices=SIZES)
    for name, (_, what) in CASES.items():
        sub.add_parser(name, help=what, add_help=False)  # its own parser reads the rest (CASE --help)
    return ap


def list_cases(size: str) -> list[str]:
    """The labels of the cases `run --size SIZE` runs, in order (the time budget skips from the end)."""
    from benchmarks.bench_winograd import with_winograd
    from benchmarks.cases import size_plan

    return [c.label for c in with_winograd(size_plan(size)["order"], size)]


def run_case(name: str, argv: list[str]) -> int:
    """`python -m benchmarks NAME ARGV`: the main of the case's module, its exit status."""
    mod = importlib.import_module(f"benchmarks.{CASES[name][0]}")
    rc = mod.main(argv)
    return rc if isinstance(rc, int) else 0


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # run as `python -m benchmarks`: the same process settings as the sonnet-jax command
        from sonnet_jax.hostenv import reexec_with_hugepages

        reexec_with_hugepages("benchmarks", sys.argv[1:])
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in CASES:
        return run_case(argv[0], argv[1:])
    a = _parser().parse_args(argv)
    if a.cmd == "list":
        print(f"python -m benchmarks run --size {a.size}:")
        print("\n".join(f"  {i + 1:2d}. {label}" for i, label in enumerate(list_cases(a.size))))
        print("on their own (python -m benchmarks CASE --help):")
        print("\n".join(f"  {k:12s} {v[1]}" for k, v in CASES.items()))
        return 0
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    from benchmarks.suite import run_suite

    res = run_suite(a.size, a.out_dir, budget_s=a.budget_s, keras=not a.no_keras, demo=not a.no_demo)
    # A crashed sonnet-jax case fails the run (CI); slow or skipped cases do not, and neither does a
    # crash inside the optional Keras/TensorFlow reference (reported, but it is not this project's code).
    ours = [e for e in res["errors"] if not e["label"].endswith(" keras")]
    if res["errors"]:
        print(
            f"[bench] {len(res['errors'])} case(s) crashed: " + "; ".join(e["label"] for e in res["errors"]),
            file=sys.stderr,
        )
    return 1 if ours else 0


if __name__ == "__main__":
    sys.exit(main())
