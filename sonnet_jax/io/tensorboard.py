"""TensorBoard event files of runs and sweeps, written without TensorFlow (the `[tensorboard]` extra:
tensorboardX's protocol buffers; TensorBoard itself reads them).

A run directory holds one TensorBoard run per fold, ``RUN/tb/fold-SS/`` (``fold-all`` for
train-deploy), so ``tensorboard --logdir runs/`` lists every fold (of every grid point in a sweep,
``SWEEP/points/NAME/tb/fold-SS``). Per epoch (step = epoch) the fold's row of curves.csv:

    curves.csv column   tag
    train_loss          loss/train
    val_loss            loss/validation
    val_f1              validation/f1
    lr                  optimizer/learning_rate
    stop_counter        early_stopping/epochs_without_improvement

and after evaluation the fold's test metrics (``test/accuracy`` ... ``test/nmcc``) at the step of the
kept parameters (best_epoch; 0 for a baseline). A sweep's report writes one hparams session per
grid point under ``SWEEP/tb/NAME/`` (write_hparams), so TensorBoard's HPARAMS view compares the grid.

Events are appended as the run goes: each epoch's rows are written and the file closed (flushed)
before training goes on, so TensorBoard shows a fold's curve while it trains; no file stays open and
no writer thread runs per fold (a batched sweep trains hundreds of folds at once). When a run
starts, and when it resumes, its event files are rewritten from the run's own record (the curves a
resume state and the finished folds hold; sonnet_jax/train/scheduler.py ``Progress.on_curves``):
epochs trained after the last saved state, which the resumed run trains again, are dropped, so no
step appears twice.

Without tensorboardX the run says once how to get the event files and goes on (curves.csv holds the
same numbers).
"""

from __future__ import annotations

import math
import os
import shutil
import socket
import struct
import sys
import time
from pathlib import Path

CURVE_TAGS = {
    "train_loss": "loss/train",
    "val_loss": "loss/validation",
    "val_f1": "validation/f1",
    "lr": "optimizer/learning_rate",
    "stop_counter": "early_stopping/epochs_without_improvement",
}
TEST_PREFIX = "test/"
TB_DIR = "tb"  # inside a run directory (per fold) and a sweep directory (hparams sessions)
INSTALL_HINT = "[tensorboard] no event files: pip install 'sonnet-jax[tensorboard]' for curves in TensorBoard"
_hinted = False


def available() -> bool:
    """True when the writer (tensorboardX) can be imported."""
    try:
        import tensorboardX.proto.event_pb2  # noqa: F401
    except ImportError:
        return False
    return True


def hint_once(quiet: bool = False) -> None:
    """Say once per process, on stderr, how to get event files (not under ``quiet``)."""
    global _hinted
    if not _hinted and not quiet:
        print(INSTALL_HINT, file=sys.stderr, flush=True)
    _hinted = True


def fold_run(session) -> str:
    """A fold's TensorBoard run name (the name of its checkpoint folder)."""
    return f"fold-{session}"


def _record(data: bytes) -> bytes:
    """One TFRecord: length, masked CRC-32C of the length, data, masked CRC-32C of the data."""
    from tensorboardX.record_writer import masked_crc32c

    head = struct.pack("<Q", len(data))
    return head + struct.pack("<I", masked_crc32c(head)) + data + struct.pack("<I", masked_crc32c(data))


def _event(step: int | None = None, summary=None, wall_time: float | None = None, version: bool = False) -> bytes:
    from tensorboardX.proto.event_pb2 import Event

    ev = Event(wall_time=time.time() if wall_time is None else wall_time)
    if version:
        ev.file_version = "brain.Event:2"
    if step is not None:
        ev.step = int(step)
    if summary is not None:
        ev.summary.CopyFrom(summary)
    return _record(ev.SerializeToString())


def _scalars(values: dict[str, float]):
    from tensorboardX.proto.summary_pb2 import Summary

    return Summary(value=[Summary.Value(tag=t, simple_value=float(v)) for t, v in values.items()])


class EventLog:
    """The event files of one TensorBoard run (a folder): one file, appended to and closed per call."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.file = self.folder / f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"

    def write(self, steps: list[tuple[int, dict[str, float]]]) -> None:
        """Append one event per (step, {tag: value}) and close the file (flushed to disk)."""
        new = not self.file.exists()
        if new:
            self.folder.mkdir(parents=True, exist_ok=True)
        data = [_event(version=True)] if new else []
        data += [_event(s, _scalars(v)) for s, v in steps if v]
        with open(self.file, "ab") as f:
            f.write(b"".join(data))


def curve_scalars(row: dict) -> dict[str, float]:
    """The tags and values of one curves.csv row (missing and non-finite values left out)."""
    out = {}
    for col, tag in CURVE_TAGS.items():
        v = row.get(col)
        if v is not None and not (isinstance(v, float) and math.isnan(v)):
            out[tag] = float(v)
    return out


class RunEvents:
    """The TensorBoard runs of one training job: ``dirs`` maps a grid point index (0 outside a grid) to
    its run directory. A no-op (after a one-time hint) without tensorboardX."""

    def __init__(self, dirs: dict[int, Path], quiet: bool = False):
        self.dirs = {int(h): Path(d) for h, d in dirs.items()}
        self.on = available()
        self.logs: dict[tuple[int, str], EventLog] = {}
        if not self.on:
            hint_once(quiet)

    def _log(self, point: int, session) -> EventLog:
        key = (point, str(session))
        if key not in self.logs:
            self.logs[key] = EventLog(self.dirs[point] / TB_DIR / fold_run(session))
        return self.logs[key]

    def restart(self, rows: list[dict]) -> None:
        """Replace every event file of the job by the record ``rows`` (curves rows of every task)."""
        if not self.on:
            return
        for d in self.dirs.values():
            shutil.rmtree(d / TB_DIR, ignore_errors=True)
        self.logs.clear()
        self.append(rows)

    def append(self, rows: list[dict]) -> None:
        """Append curves rows (one epoch of the live tasks, or a record), one file write per fold."""
        if not self.on:
            return
        by_task: dict[tuple[int, str], list] = {}
        for r in rows:
            by_task.setdefault((int(r.get("point", 0)), str(r["session"])), []).append(
                (int(r["epoch"]), curve_scalars(r))
            )
        for (h, s), steps in by_task.items():
            if h in self.dirs:
                self._log(h, s).write(sorted(steps, key=lambda e: e[0]))

    def on_curves(self, rows: list[dict], restart: bool) -> None:
        """The scheduler's hook (Progress.on_curves): the record at the start, then each epoch's rows."""
        (self.restart if restart else self.append)(rows)

    def test_metrics(self, per_fold: list[dict], metrics, point: int = 0) -> None:
        """Each fold's test metrics (per_fold.csv rows), tagged test/NAME, at the fold's best epoch."""
        if not self.on:
            return
        for r in per_fold:
            step = r.get("best_epoch", 0)
            step = 0 if step is None or (isinstance(step, float) and math.isnan(step)) else int(step)
            vals = {TEST_PREFIX + m: r[m] for m in metrics if m in r and not math.isnan(float(r[m]))}
            self._log(point, r["session"]).write([(step, vals)])


def write_hparams(logdir: Path, sessions: list[dict], quiet: bool = False) -> Path | None:
    """One TensorBoard hparams session per entry of ``sessions`` ({"name", "hparams": {name: value},
    "metrics": {tag: value}}), each in ``logdir/NAME``; the folder is rewritten whole. None (after the
    hint) without tensorboardX."""
    if not available():
        hint_once(quiet)
        return None
    from tensorboardX.summary import hparams

    logdir = Path(logdir)
    shutil.rmtree(logdir, ignore_errors=True)
    for s in sessions:
        hp = {k: v for k, v in s["hparams"].items() if v is not None and not (isinstance(v, float) and math.isnan(v))}
        mt = {k: float(v) for k, v in s["metrics"].items() if v is not None and not math.isnan(float(v))}
        exp, ssi, sei = hparams(hp, mt)
        log = EventLog(logdir / s["name"])
        log.folder.mkdir(parents=True, exist_ok=True)
        with open(log.file, "ab") as f:
            f.write(b"".join([_event(version=True), _event(0, exp), _event(0, ssi), _event(0, sei)]))
        log.write([(0, mt)])
    return logdir
