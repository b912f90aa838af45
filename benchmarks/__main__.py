"""python -m benchmarks run --size smoke|ci|full [--out-dir benchmarks] [--budget-s S] [--no-keras] [--no-demo]
python -m benchmarks gpu [--precision ...]      (the GPU epoch; see benchmarks/gpu.sh)"""

from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # run as `python -m benchmarks`: the same process settings as the sonnet-jax command
        from sonnet_jax.hostenv import reexec_with_hugepages

        reexec_with_hugepages("benchmarks", sys.argv[1:])
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "gpu":
        from benchmarks import bench_gpu

        return bench_gpu.main(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description="sonnet-jax benchmark suite")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the suite, write report.md and report.json")
    r.add_argument(
        "--size",
        default="ci",
        choices=("smoke", "ci", "full"),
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
    sub.add_parser("gpu", help="paper-size 30-fold epoch on one GPU (python -m benchmarks gpu --help)")
    a = ap.parse_args(argv)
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
