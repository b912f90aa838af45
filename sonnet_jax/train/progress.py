"""A run's progress on stderr: a tqdm bar over finished tasks with the trainer's epoch state, and the
time left estimated from the live tasks' stop records."""

from __future__ import annotations

import math
import sys
import time

from tqdm import tqdm


def eta_seconds(
    book: dict, pending: int, n_slots: int, patience: int, epoch_cap: int, epoch_call_s: float
) -> tuple[float, float]:
    """(least, most) seconds left in a training run, from the stop records of the live tasks
    (``book``: {task: {"epoch", "bad"}}, as the scheduler's on_epoch reports them), ``pending`` tasks
    not started, ``n_slots`` slots and the measured seconds of one epoch call. Least: no task
    improves again; most: every task runs to the epoch cap."""
    lo = sum(max(0, min(patience - b["bad"], epoch_cap - b["epoch"])) for b in book.values())
    hi = sum(max(0, epoch_cap - b["epoch"]) for b in book.values())
    lo += pending * min(epoch_cap, patience + 1)
    hi += pending * epoch_cap
    k = max(1, n_slots)
    return lo / k * epoch_call_s, hi / k * epoch_call_s


def human(seconds: float) -> str:
    """Seconds as a short human duration: 42 s, 3.5 min, 2.1 h, 4.0 d."""
    if not math.isfinite(seconds):
        return "-"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.1f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} d"


class FoldBar:
    """tqdm bar over finished folds (tasks) with the trainer's epoch state; silent when quiet."""

    def __init__(self, total: int, initial: int, desc: str, quiet: bool, tcfg=None):
        self.bar = tqdm(
            total=total, desc=desc, unit="fold", initial=initial, dynamic_ncols=True, file=sys.stderr, disable=quiet
        )
        self.tcfg, self.t_last, self.epoch_s, self.slots = tcfg, time.perf_counter(), None, 1

    def eta(self, info) -> str:
        """'eta LO-HI' from the epoch calls timed so far (:func:`eta_seconds`): LO if no fold
        improves again, HI if every fold runs to the epoch cap; '' before the second epoch call."""
        now = time.perf_counter()
        dt, self.t_last = now - self.t_last, now
        self.slots = max(self.slots, info["active"])
        if self.tcfg is None:
            return ""
        if self.epoch_s is None:  # the first call includes the compile
            self.epoch_s = float("nan")
            return ""
        self.epoch_s = dt if self.epoch_s != self.epoch_s else 0.7 * self.epoch_s + 0.3 * dt
        lo, hi = eta_seconds(
            info["book"], info["pending"], self.slots, self.tcfg.patience, self.tcfg.max_epochs, self.epoch_s
        )
        return f" eta {human(lo)}-{human(hi)}"

    def on_epoch(self, info):
        if not self.bar.disable:
            ep = [b["epoch"] for b in info["book"].values()]
            vl = min(info["val_loss"]) if info["val_loss"] else float("nan")
            self.bar.set_postfix_str(
                f"active {info['active']} pending {info['pending']} "
                f"epoch {min(ep) if ep else '-'}-{max(ep) if ep else '-'} best-val-loss {vl:.4f}{self.eta(info)}"
            )

    def fold_done(self):
        self.bar.update(1)

    def close(self):
        self.bar.close()
