"""The resume-state save: sonnet-jax's RunDir.save_state against orbax.checkpoint.CheckpointManager,
side by side in one process, on a real scheduler state.

    python -m benchmarks.bench_resume --model triplet-sonnet --preset quick --slots 29 --rounds 5

The state is what ``train_folds`` hands ``progress.save_state`` every ``exec.checkpoint_every``
epochs: the slots' FoldState rows, their kept parameters and scalers (numpy, leading slot axis),
plus the JSON book (stop records, pending tasks, learning curves). Each round saves the state once
with each writer into a fresh step, then restores it; both writers make a save durable before they
return (``CheckpointManager.wait_until_finished``). Reported per writer: the median save and restore
seconds and the bytes on disk. sonnet_jax/train/rundir.py says which it uses and why.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def scheduler_state(model: str, preset: str, slots: int) -> dict:
    """A resume state of `slots` fresh folds of `model` at `preset`'s shapes (T, F of the paper window
    at the preset's frame rate), as ``_Run.state()`` builds it."""
    import jax

    from sonnet_jax.models.registry import get_model
    from sonnet_jax.presets import resolve
    from sonnet_jax.spec import FeatureSpec
    from sonnet_jax.train.engine import Engine
    from sonnet_jax.train.step import stack_trees

    run, exe = resolve(preset, model)
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    T = int(round(6.0 * run.data.fps))  # 6 s windows
    n = 64
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, 3, T, spec.width)).astype(np.float32)
    bite = rng.normal(size=(n, 2)).astype(np.float32)
    y = rng.integers(0, 2, n)
    eng = Engine(get_model(model), run, spec, x, bite, y, exe=exe, scale=True)
    rows = [jax.tree_util.tree_map(np.asarray, eng.init_fold(f)) for f in range(slots)]
    st = stack_trees(rows)
    sc = np.zeros((slots, 3, spec.width), np.float32)
    curves = [
        {"fold_id": f, "session": f"{f:02d}", "epoch": e, "train_loss": 0.5, "val_loss": 0.6, "val_f1": 0.7}
        for f in range(slots)
        for e in range(20)
    ]
    return {
        "slots": [[0, f] for f in range(slots)],
        "parked": [],
        "layout": ["vmap", slots],
        "state": st,
        "best": st.variables,
        "scaler": (sc, sc + 1),
        "book": {f"0-{f}": {"epoch": 20, "bad": 3} for f in range(slots)},
        "pending": [],
        "curves": curves,
    }


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def run(model: str, preset: str, slots: int, rounds: int) -> dict:
    import jax
    import orbax.checkpoint as ocp

    from sonnet_jax.train.rundir import BOOK_KEYS, RunDir

    state = scheduler_state(model, preset, slots)
    leaves = sum(len(jax.tree_util.tree_leaves(state[p])) for p in ("state", "best", "scaler"))
    root = Path(tempfile.mkdtemp(prefix="bench-resume-"))
    times = {"rundir": {"save": [], "restore": []}, "orbax": {"save": [], "restore": []}}
    sizes = {}
    try:
        rd = RunDir(root / "run")
        rd.path.mkdir()
        mgr = ocp.CheckpointManager(
            (root / "orbax").absolute(),
            options=ocp.CheckpointManagerOptions(max_to_keep=1, save_interval_steps=1),
        )
        arrays = {p: state[p] for p in ("state", "best", "scaler")}
        book = {k: state[k] for k in BOOK_KEYS if k in state}
        for r in range(rounds):  # interleaved: the two writers see the same machine load
            t = time.perf_counter()
            rd.save_state(state)
            times["rundir"]["save"].append(time.perf_counter() - t)
            t = time.perf_counter()
            rd.load_state()
            times["rundir"]["restore"].append(time.perf_counter() - t)

            t = time.perf_counter()
            mgr.save(
                r,
                args=ocp.args.Composite(
                    arrays=ocp.args.StandardSave(arrays), book=ocp.args.JsonSave(json.loads(json.dumps(book)))
                ),
            )
            mgr.wait_until_finished()
            times["orbax"]["save"].append(time.perf_counter() - t)
            t = time.perf_counter()
            mgr.restore(
                r, args=ocp.args.Composite(arrays=ocp.args.StandardRestore(arrays), book=ocp.args.JsonRestore())
            )
            times["orbax"]["restore"].append(time.perf_counter() - t)
        mgr.close()
        sizes = {"rundir": _size(rd.state), "orbax": _size(root / "orbax")}
    finally:
        shutil.rmtree(root, ignore_errors=True)
    med = {w: {k: float(np.median(v)) for k, v in d.items()} for w, d in times.items()}
    return {
        "model": model,
        "preset": preset,
        "slots": slots,
        "rounds": rounds,
        "leaves": leaves,
        "median_seconds": med,
        "bytes": sizes,
        "orbax_over_rundir_save": med["orbax"]["save"] / med["rundir"]["save"],
        "orbax_over_rundir_restore": med["orbax"]["restore"] / med["rundir"]["restore"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="triplet-sonnet")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--slots", type=int, default=29)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the result as JSON here")
    a = ap.parse_args(argv)
    from benchmarks.machine import machine_info

    res = {"machine": machine_info(), **run(a.model, a.preset, a.slots, a.rounds)}
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
