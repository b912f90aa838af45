"""A run directory on disk: config, finished folds (Orbax checkpoints), crash-safe resume state.

RUN_DIR/
  config.json          {"format": "sonnet-jax-run/1", "run_key", "run": RunConfig, "exec": ExecConfig,
                        "cache", "cache_key", "feature_spec", "mode", "versions", "conv_resolved": the
                        formulation each conv shape resolved to (sonnet_jax/ops/record.py)}
  per_fold.csv         test metrics per fold (plus best epoch, validation scores, sizes)
  curves.csv           per fold and epoch: train loss, validation loss and F1, learning rate, stopping
                       counter, whether the kept parameters improved
  tb/fold-SS/          the same per epoch, and the fold's test metrics, as TensorBoard event files
                       (sonnet_jax/io/tensorboard.py; with the [tensorboard] extra)
  predictions.csv      per test window: session, diner, start_frame, label, probability
  splits.csv.gz        every fold's training and validation windows (write_splits): test_session,
                       role ("train" | "val"), position (the order the plan holds them in), session,
                       diner, start_frame; a linear baseline fits its train and val rows together
  timings.json         compile, train, evaluate seconds
  summary.json         {"folds", "mean", "std", "per_fold"} (sonnet_jax.eval.metrics.aggregate); written
                       last: its presence marks a finished run
  checkpoints/fold-SS/ best parameters of the fold (Orbax), fold-SS.json its metadata
  state/               the last epoch's resume state (removed when the run completes)

A run resumes when config.json holds the same run key (sonnet_jax.config.run_key) and cache key,
whatever the ExecConfig; another configuration is refused unless ``overwrite``, and a folder that
is not a run directory is never touched (sonnet_jax.io.outdir).

Resume state: each save writes ``state/.tmp-s-N-PID`` completely, renames it to ``state/s-N``, then
points ``state/LATEST.json`` at it (an atomic replace) and only then removes older states. A kill at
any point leaves LATEST naming a complete state (or no state, before the first save); leftovers of
an interrupted save are ignored and removed by the next save or load. A state that cannot be read
back (a truncated or edited file, rows that do not fit the model) is reported in one line on stderr
and set aside whole as ``state.damaged-<UTC time>/`` (never deleted); the run then continues from
its finished folds. Row r of every saved array is the state of task r of ``slots + parked``
(sonnet_jax/train/scheduler.py), so a state resumes under any strategy and fold chunk.

Why the resume state is not an ``orbax.checkpoint.CheckpointManager`` (the finished folds are Orbax
checkpoints): the state is saved every ``exec.checkpoint_every`` scheduler epochs, and at the small
presets an epoch takes seconds. Measured side by side (``python -m benchmarks.bench_resume``, 2-core
AMD EPYC, AVX2): a Triplet-SoNNET state of 29 quick-preset slots (364 arrays, 1.6 MB) saves in
0.028 s here and 0.32 s through CheckpointManager (11x), restores in 0.045 s against 0.63 s (14x);
8 paper-preset slots (93 MB): 0.09 s against 0.58 s save (6x), 0.10 s against 1.5 s restore (14x).
The write order above also gives the kill tests (tests/test_trainer.py, a kill at every write
point) a hook at each step, which Orbax's asynchronous finalisation does not expose.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import os
import shutil
import sys
import time
import zipfile
from pathlib import Path
from typing import Callable

import jax
import numpy as np
import orbax.checkpoint as ocp
import pandas as pd

from sonnet_jax.config import ExecConfig, RunConfig, run_key
from sonnet_jax.io.atomic import jsonable, write_json
from sonnet_jax.io.outdir import KINDS, OutputError, check_output, check_run_mode
from sonnet_jax.ops.record import note_run
from sonnet_jax.train.folds import FoldPlan
from sonnet_jax.train.scheduler import FoldResult

RUN_FORMAT = "sonnet-jax-run/1"
BOOK_KEYS = ("slots", "parked", "layout", "book", "pending", "curves")  # book.json of a resume state
assert RUN_FORMAT.startswith(KINDS["run"][1])

# Test hook: called with the name of each write point of save_state ("tmp", "arrays", "book",
# "rename", "pointer", "cleanup"); a test makes it raise to simulate a kill there.
FAULT_HOOK = None


def _fault(point: str) -> None:
    if FAULT_HOOK is not None:
        FAULT_HOOK(point)


class RunDir:
    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.ckpt = self.path / "checkpoints"
        self.state = self.path / "state"

    def prepare(self, run: RunConfig, exe: ExecConfig, meta: dict, overwrite: bool) -> bool:
        """Create or reopen the run directory for `run`. Returns True when resuming an earlier run of
        the same RunConfig and cache; raises OutputError for another configuration (unless
        `overwrite`) or a folder that is not a run directory."""
        status = check_output(self.path, "run", what="the run directory")
        cfg_path = self.path / "config.json"
        key = run_key(run)
        if status == "same":
            if meta.get("mode"):  # loso never trains into a train-deploy run, nor the reverse
                check_run_mode(self.path, meta["mode"])
            old = json.loads(cfg_path.read_text())
            same = old.get("run_key") == key and old.get("cache_key") == meta.get("cache_key")
            if same and not overwrite:
                write_json(cfg_path, {**old, "exec": exe, "versions": _versions()})  # how it runs now
                note_run(self.path, run, exe, resuming=True)  # each conv shape's formulation; warns on a change
                return True
            if not overwrite:
                what = "configuration" if old.get("run_key") != key else "window cache"
                raise OutputError(
                    f"{self.path}: holds a run of a different {what}; pass --overwrite to replace it "
                    "or choose another --out"
                )
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        write_json(
            cfg_path,
            {"format": RUN_FORMAT, "run_key": key, "run": run.to_dict(), "exec": exe, **meta, "versions": _versions()},
        )
        note_run(self.path, run, exe, resuming=False)
        return False

    def write_splits(self, windows, plans: list[FoldPlan]) -> None:
        """splits.csv.gz (gzip-compressed CSV, written whole then renamed): one row per (fold, role,
        window) for each plan's training and validation windows, in the plan's order, named by
        (session, diner, start_frame) so that any split can be audited against the data."""
        parts = []
        for p in plans:
            for role, idx in (("train", p.train_idx), ("val", p.val_idx)):
                idx = np.asarray(idx, np.int64)
                parts.append(
                    pd.DataFrame(
                        {
                            "test_session": p.test_session,
                            "role": role,
                            "position": np.arange(len(idx)),
                            "session": np.asarray(windows.session)[idx],
                            "diner": np.asarray(windows.diner)[idx],
                            "start_frame": np.asarray(windows.start_frame)[idx],
                        }
                    )
                )
        path = self.path / "splits.csv.gz"
        tmp = self.path / f".tmp-splits-{os.getpid()}.csv.gz"
        pd.concat(parts, ignore_index=True).to_csv(tmp, index=False, compression="gzip", lineterminator="\n")
        os.replace(tmp, path)

    def config(self) -> dict:
        return json.loads((self.path / "config.json").read_text())

    # finished folds --------------------------------------------------------------------
    def save_fold(self, res) -> None:
        self.ckpt.mkdir(exist_ok=True)
        name = f"fold-{res.plan.test_session}"
        target = self.ckpt / name
        tmp = self.ckpt / f".tmp-{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        (self.ckpt / f"{name}.json").unlink(missing_ok=True)  # the fold counts as done only with both
        ck = ocp.StandardCheckpointer()
        ck.save(tmp.absolute(), {"variables": res.variables, "scaler": res.scaler})
        ck.wait_until_finished()
        shutil.rmtree(target, ignore_errors=True)
        os.replace(tmp, target)
        write_json(
            self.ckpt / f"{name}.json",
            {
                "fold_id": res.plan.fold_id,
                "best_epoch": res.best_epoch,
                "epochs_run": res.epochs_run,
                "best_val_loss": res.best_val_loss,
                "best_val_f1": res.best_val_f1,
                "curves": res.curves,
            },
        )

    def load_done(self, plans: list[FoldPlan], point: int = 0) -> dict:
        """Finished folds: {(point, fold_id): FoldResult}."""
        done = {}
        for p in plans:
            meta = self.ckpt / f"fold-{p.test_session}.json"
            if meta.exists() and (self.ckpt / f"fold-{p.test_session}").exists():
                m = json.loads(meta.read_text())
                tree = load_fold_checkpoint(self.ckpt / f"fold-{p.test_session}")
                done[(point, p.fold_id)] = FoldResult(
                    p,
                    m["best_epoch"],
                    m["epochs_run"],
                    m["best_val_loss"],
                    m["best_val_f1"],
                    tree["variables"],
                    tree["scaler"],
                    [_as_point(c, point) for c in m["curves"]],
                    point,
                )
        return done

    # resume state ----------------------------------------------------------------------
    def save_state(self, state: dict) -> None:
        """Write the resume state crash-safely (module docstring)."""
        self.state.mkdir(exist_ok=True)
        latest = self._latest_name()
        seq = (int(latest[2:]) + 1) if latest else 0
        name = f"s-{seq:06d}"
        tmp = self.state / f".tmp-{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        _fault("tmp")
        arrays = {}
        for part in ("state", "best", "scaler"):
            for i, leaf in enumerate(jax.tree_util.tree_leaves(state[part])):
                arrays[f"{part}_{i:05d}"] = np.asarray(leaf)
        np.savez(tmp / "arrays.npz", **arrays)
        _fault("arrays")
        (tmp / "book.json").write_text(json.dumps(jsonable({k: state[k] for k in BOOK_KEYS if k in state})))
        _fault("book")
        target = self.state / name
        if target.exists():  # an earlier save renamed it but died before the pointer: garbage
            shutil.rmtree(target)
        os.replace(tmp, target)
        _fault("rename")
        write_json(self.state / "LATEST.json", {"name": name})
        _fault("pointer")
        self._clean(keep=name)
        _fault("cleanup")

    def _latest_name(self) -> str | None:
        p = self.state / "LATEST.json"
        try:
            name = json.loads(p.read_text())["name"]
        except (OSError, ValueError, KeyError, TypeError):
            return None
        t = self.state / name
        return name if (t / "book.json").is_file() and (t / "arrays.npz").is_file() else None

    def _clean(self, keep: str | None) -> None:
        if not self.state.is_dir():
            return
        for e in self.state.iterdir():
            if e.name not in (keep, "LATEST.json"):
                if e.is_dir():
                    shutil.rmtree(e, ignore_errors=True)
                else:
                    e.unlink(missing_ok=True)

    def load_state(self, check: Callable[[dict], None] | None = None) -> dict | None:
        """The last complete saved state as flat leaves (train_folds rebuilds the trees), or None.
        ``check`` may raise ValueError for a state that does not fit the run; such a state, or one
        that cannot be read, is set aside (module docstring) and None returned."""
        if not self.state.is_dir():
            return None
        pointer = self.state / "LATEST.json"
        name = self._latest_name()
        if name is None:
            if pointer.exists():  # a save never leaves a pointer to an incomplete state
                self._set_aside(f"{pointer} names no complete state")
            else:
                self._clean(keep=None)
            return None
        self._clean(keep=name)
        t = self.state / name
        where = t / "arrays.npz"
        try:
            with np.load(where) as z:
                leaves = {
                    part: [z[k] for k in sorted(z.files) if k.startswith(part + "_")]
                    for part in ("state", "best", "scaler")
                }
            where = t / "book.json"
            book = json.loads(where.read_text())
            if not isinstance(book, dict):
                raise ValueError("book.json is not an object")
            out = {**leaves, **book, "flat": True}
            rows = len(out["slots"]) + len(out.get("parked", []))
            if any(len(a) != rows for part in ("state", "best", "scaler") for a in leaves[part]):
                raise ValueError(f"arrays.npz does not hold {rows} rows in every array")
            where = t
            if check is not None:
                check(out)
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            why = " ".join(f"{type(e).__name__}: {e}".split())
            self._set_aside(f"{where}: {why}")
            return None
        return out

    def _set_aside(self, why: str) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        dest = self.path / f"state.damaged-{stamp}"
        n = 1
        while dest.exists():
            dest, n = self.path / f"state.damaged-{stamp}-{n}", n + 1
        os.replace(self.state, dest)
        print(
            f"warning: damaged resume state ({why}); set aside as {dest}; training goes on from the finished folds",
            file=sys.stderr,
        )

    def clear_state(self) -> None:
        shutil.rmtree(self.state, ignore_errors=True)


def _as_point(row: dict, point: int) -> dict:
    """A saved curves row under the grid point index of this job (a fold saved by a grid job of other
    points, or by a single run, keeps its curves under the index it is loaded as)."""
    row = {k: v for k, v in row.items() if k != "point"}
    return {**row, "point": point} if point else row


def load_fold_checkpoint(path: str | os.PathLike) -> dict:
    """{"variables": {"params", "batch_stats"}, "scaler": {"lo", "hi"}} of one fold (numpy)."""
    tree = ocp.StandardCheckpointer().restore(Path(path).absolute())
    tree["variables"].setdefault("batch_stats", {})
    return tree


def _versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for p in ("jax", "jaxlib", "flax", "optax", "numpy"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out
