"""The slot scheduler: every task of a run (a fold, or a (grid point, fold) pair) through one
compiled program.

The engine's epoch runs K slots at once. The scheduler fills the slots with pending tasks, runs an
epoch, validates every slot, updates each task's :class:`StopRecord` (early stopping on
``train.criterion``, the kept parameters on ``train.checkpoint_criterion``), hands finished tasks to
``progress.on_fold_done`` and refills their slots (same shapes: nothing recompiles). When no task is
pending and a third of the slots are idle (COMPACT_AT), the slots are compacted so finished tasks
stop costing compute. Every ``exec.checkpoint_every`` epochs (and after the last) ``progress.save_state``
receives everything needed to resume, per task, so a resume may use another strategy or chunk.

A task whose training or validation loss is not finite stops the run with :class:`TrainingError`
naming the fold, the grid point and the epoch (the finished folds are already saved).

The slot table is host bookkeeping: this module imports no JAX. The arrays it holds for the slots
(stacked fold states, kept parameters, scalers) are changed only through the engine's ``ops``
(a :class:`sonnet_jax.train.slots.SlotOps` of pure functions) and its compiled programs
(``engine.run_epoch``, ``engine.validation_scores``), so the table can be driven, and tested, with
numpy arrays.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from sonnet_jax.train.folds import FoldPlan, GridPoint, epoch_batches, padded, steps_per_epoch

TaskId = tuple  # (grid point index, fold id); point 0 without a grid
# Compact the slots once the live tasks fill at most this share of them: an idle slot still costs its
# share of every epoch. On the demo's Triplet-SoNNET (29 folds, 5 to 20 epochs each) 2/3 runs 490
# slot-epochs where 1/2 would run 564, with the same one recompile (docs/demo.md).
COMPACT_AT = 2 / 3


class TrainingError(ValueError):
    """Training cannot go on (a non-finite loss): the message names the fold, point and epoch."""


@dataclass
class FoldResult:
    plan: FoldPlan
    best_epoch: int
    epochs_run: int
    best_val_loss: float
    best_val_f1: float
    variables: dict  # host numpy {"params", "batch_stats"}, literal gamma layout
    scaler: dict  # {"lo", "hi"}: the engine's scaler_shape, (3, F) or (3, T, F); identity unscaled
    curves: list = field(default_factory=list)
    point: int = 0  # grid batching: index of the point in `points`
    hyper: GridPoint | None = None  # grid batching: (gamma, lr) of the point; None: the engine's own

    @property
    def task(self) -> TaskId:
        return (self.point, self.plan.fold_id)


@dataclass
class StopRecord:
    """Early stopping and checkpoint selection of one task. Criterion values are signed so that
    lower is better (validation F1 enters negated)."""

    epoch: int = 0  # epochs run so far
    best_stop: float = math.inf  # best value of the stopping criterion
    bad: int = 0  # epochs since the stopping criterion last improved
    best_keep: float = math.inf  # best value of the checkpoint criterion
    best_epoch: int = -1  # epoch of the kept parameters
    best_val_loss: float = math.nan
    best_val_f1: float = math.nan  # validation loss and F1 at best_epoch

    def observe(self, val_loss: float, val_f1: float, stop_on: str, keep_on: str) -> bool:
        """Record one epoch's validation; True when its parameters become the kept ones."""
        signed = {"val_loss": val_loss, "val_f1": -val_f1}
        if signed[stop_on] < self.best_stop:
            self.best_stop, self.bad = signed[stop_on], 0
        else:
            self.bad += 1
        keep = signed[keep_on] < self.best_keep
        if keep:
            self.best_keep, self.best_epoch = signed[keep_on], self.epoch
            self.best_val_loss, self.best_val_f1 = float(val_loss), float(val_f1)
        self.epoch += 1
        return keep

    def finished(self, patience: int, max_epochs: int) -> bool:
        return self.bad >= patience or self.epoch >= max_epochs


@dataclass
class Progress:
    """Callbacks a caller may hook (progress bar, checkpoints)."""

    on_epoch: Callable[[dict], None] | None = None
    on_fold_done: Callable[[FoldResult], None] | None = None
    save_state: Callable[[dict], None] | None = None
    # (rows, restart): the run's record of curves rows at the start (restart=True; a resumed run's
    # record ends at its saved state), then each epoch's new rows (sonnet_jax/io/tensorboard.py)
    on_curves: Callable[[list[dict], bool], None] | None = None


def _key(t: TaskId) -> str:
    return f"{t[0]}-{t[1]}"


class SlotRun:
    """The mutable state of one train_folds call: slots (device state with a leading slot axis),
    pending tasks, stop records, curves.

    The resume state is kept per task: row r of every saved array belongs to task ``rows[r]`` (a
    slot's task, ``None`` for an idle slot, then the parked tasks), so a resume may lay the tasks
    into another number of slots (another ``exec.fold_chunk`` or ``exec.strategy``). Parked tasks
    are started but hold no slot (more started tasks than the new chunk has slots); they take the
    next free slot before any pending task, with their saved state."""

    def __init__(self, engine, plans: list[FoldPlan], points: list[GridPoint] | None):
        self.engine, self.ops = engine, engine.ops
        self.by_fold = {p.fold_id: p for p in plans}
        self.points = points
        self.grid = points is not None
        points = range(len(points)) if self.grid else (0,)
        self.tasks: list[TaskId] = [(h, p.fold_id) for h in points for p in plans]
        self.steps = {p.fold_id: steps_per_epoch(len(p.train_idx), engine.tcfg.batch_size) for p in plans}
        self.slots: list[TaskId | None] = []
        self.pending: list[TaskId] = []
        self.book: dict[str, StopRecord] = {}
        self.curves: list[dict] = []
        self.parked: dict[TaskId, tuple] = {}  # started tasks without a slot: (state, best, scaler) rows
        self.st = self.best = self.scaler = None
        self.n_slots = 1  # the chunk: slots of this run before compaction
        self.max_slots = 0  # the most slots an epoch ran with

    def plan(self, t: TaskId) -> FoldPlan:
        return self.by_fold[t[1]]

    # ---- slots --------------------------------------------------------------------------
    def start(self, todo: list[TaskId], n_slots: int) -> None:
        K = max(1, min(n_slots, len(todo)))
        self.n_slots = n_slots
        self.slots, self.pending = list(todo[:K]), list(todo[K:])
        self.st = self.ops.stack([_init(self, t) for t in self.slots])
        self.best = self.ops.copy(self.st.variables)  # its own buffers: the epoch donates st's
        scs = [_scaler(self, t) for t in self.slots]
        self.scaler = self.ops.device((np.stack([s[0] for s in scs]), np.stack([s[1] for s in scs])))
        self.book = {_key(t): StopRecord() for t in self.slots}

    def restore(self, resume: dict, done: set, n_slots: int) -> None:
        """Continue from a saved state. The saved slot layout is kept when the state was saved under
        the same strategy and chunk (the same float order as an uninterrupted run); otherwise every
        started task is laid into this run's ``n_slots`` slots by its own saved row."""
        ops = self.ops
        rows, state, best, scaler = ops.unpack(self.engine, resume)
        n_saved = len(resume["slots"])
        alive = {t for t in rows if t is not None and t not in done}
        self.book = {k: StopRecord(**v) for k, v in resume["book"].items() if _task(k) in alive}
        pending = [tuple(t) for t in resume["pending"] if tuple(t) not in done and tuple(t) not in alive]
        self.curves = [c for c in resume["curves"] if (c.get("point", 0), c["fold_id"]) in alive]
        self.n_slots = n_slots
        layout = resume.get("layout")
        if layout is not None:
            exact = layout == [self.engine.exe.strategy, n_slots]
        else:  # a state saved before the layout was recorded: a vmap one resumes as it was laid
            exact = self.engine.exe.strategy == "vmap" and n_saved <= n_slots
        if exact:
            sel = list(range(n_saved))
            self.slots = [t if t in alive else None for t in rows[:n_saved]]
            parked = [r for r in range(n_saved, len(rows)) if rows[r] in alive]
        else:
            started = [r for r, t in enumerate(rows) if t in alive]
            K = max(1, min(n_slots, len(started) + len(pending)))
            sel = started[:K]
            self.slots = [rows[r] for r in sel]
            parked = started[K:]
            if len(sel) < K:  # idle slots (filled from the pending tasks next): any valid row will do
                sel = sel + [sel[0] if sel else -1] * (K - len(sel))
                self.slots += [None] * (K - len(self.slots))
        if min(sel) < 0:  # nothing started: idle rows from a fresh init
            fresh = ops.host(self.engine.init_fold(0))
            st_k, best_k = ops.repeat(fresh, len(sel)), ops.repeat(fresh.variables, len(sel))
            shape = (len(sel),) + self.engine.scaler_shape  # identity rows, replaced as tasks are laid in
            sc_k = (np.zeros(shape, np.float32), np.ones(shape, np.float32))
        else:
            st_k, best_k, sc_k = ops.take(state, sel), ops.take(best, sel), ops.take(scaler, sel)
        self.st, self.best, self.scaler = ops.device(st_k), ops.device(best_k), ops.device(tuple(sc_k))
        self.parked = {rows[r]: (ops.row(state, r), ops.row(best, r), ops.row(scaler, r)) for r in parked}
        self.pending = [rows[r] for r in parked] + pending

    def refill(self) -> None:
        """Pending tasks into free slots: shapes stay, nothing recompiles."""
        for k in range(len(self.slots)):
            if self.slots[k] is None and self.pending:
                t = self.pending.pop(0)
                if t in self.parked:  # a started task: its saved state and stop record
                    st_t, best_t, (lo, hi) = self.parked.pop(t)
                else:
                    st_t = _init(self, t)
                    best_t = st_t.variables
                    lo, hi = _scaler(self, t)
                    self.book[_key(t)] = StopRecord()
                self.st = self.ops.put(self.st, k, st_t)
                self.best = self.ops.put(self.best, k, best_t)
                self.scaler = self.ops.put(self.scaler, k, (lo, hi))
                self.slots[k] = t

    def live(self) -> list[int]:
        return [k for k, t in enumerate(self.slots) if t is not None]

    def compact(self) -> None:
        """Finished tasks leave the batch once a third of the slots are idle (one recompile per size)."""
        live = self.live()
        if live and len(live) < len(self.slots) and len(live) <= int(len(self.slots) * COMPACT_AT):
            self.st, self.best, self.scaler = (self.ops.take(t, live) for t in (self.st, self.best, self.scaler))
            self.slots = [self.slots[k] for k in live]

    # ---- one epoch ----------------------------------------------------------------------
    def epoch_inputs(self):
        eng, B = self.engine, self.engine.tcfg.batch_size
        K = len(self.slots)
        S = max(self.steps[t[1]] for t in self.slots if t is not None)
        if eng.exe.strategy != "vmap":  # the un-vmapped step runs slot 0 only
            if K != 1:
                raise RuntimeError(f"exec.strategy=sequential runs one slot, this run has {K}")
            S = self.steps[self.slots[0][1]]
        idx = np.zeros((S, K, B), np.int32)
        active = np.zeros((S, K), bool)
        epochs = np.zeros(K, np.int32)
        for k, t in enumerate(self.slots):
            if t is None:
                continue
            e = self.book[_key(t)].epoch
            b = epoch_batches(self.plan(t), seed=eng.tcfg.seed, epoch=e, batch_size=B)
            idx[: len(b), k] = b
            active[: len(b), k] = True
            epochs[k] = e
        fold_ids = np.array([t[1] if t is not None else 0 for t in self.slots], np.int32)
        return idx, active, fold_ids, epochs

    def validate(self) -> tuple[np.ndarray, np.ndarray]:
        """Validation loss and F1 of every slot (eval-mode BN, no dropout)."""
        vidx, vmask = padded([self.plan(t).val_idx if t is not None else np.zeros(0, np.int64) for t in self.slots])
        return self.engine.validation_scores(self.st, self.scaler, vidx, vmask)

    def record(self, train_loss: np.ndarray, vloss: np.ndarray, vf1: np.ndarray) -> list[int]:
        """Update every live task's StopRecord and the kept parameters; the slots that finished."""
        tcfg = self.engine.tcfg
        keep = np.zeros(len(self.slots), bool)
        finished = []
        for k in self.live():
            t = self.slots[k]
            rec = self.book[_key(t)]
            if not (math.isfinite(float(train_loss[k])) and math.isfinite(float(vloss[k]))):
                where = f"point {t[0]} ({_hyper(self, t)}), " if self.grid else ""
                raise TrainingError(
                    f"{where}fold {self.plan(t).test_session}, epoch {rec.epoch}: the loss is not finite (training "
                    f"{float(train_loss[k])}, validation {float(vloss[k])}); check the learning rate and the inputs"
                )
            keep[k] = rec.observe(float(vloss[k]), float(vf1[k]), tcfg.criterion, tcfg.checkpoint_criterion)
            self.curves.append(
                {
                    "fold_id": t[1],
                    "session": self.plan(t).test_session,
                    "epoch": rec.epoch - 1,
                    "train_loss": float(train_loss[k]),
                    "val_loss": float(vloss[k]),
                    "val_f1": float(vf1[k]),
                    "lr": _lr_at(self, t, rec.epoch - 1),
                    "stop_counter": rec.bad,  # epochs since the stopping criterion last improved
                    "improved": bool(keep[k]),
                    **({"point": t[0]} if self.grid else {}),
                }
            )
            if rec.finished(tcfg.patience, tcfg.max_epochs):
                finished.append(k)
        self.best = self.ops.where(keep, self.st.variables, self.best)
        return finished

    def finish(self, k: int) -> FoldResult:
        eng, t = self.engine, self.slots[k]
        rec = self.book.pop(_key(t))
        pl = self.plan(t)
        gamma = (_hyper(self, t) or eng.default_point).gamma
        variables = eng.to_literal(self.ops.row(self.best, k), pl.fold_id, pl.train_idx, gamma)
        lo, hi = self.ops.row(self.scaler, k)
        res = FoldResult(
            pl,
            rec.best_epoch,
            rec.epoch,
            rec.best_val_loss,
            rec.best_val_f1,
            self.ops.host(variables),
            {"lo": lo, "hi": hi},
            [c for c in self.curves if (c.get("point", 0), c["fold_id"]) == t],
            t[0],
            _hyper(self, t),
        )
        self.slots[k] = None
        return res

    def state(self) -> dict:
        """The resume state: one row per slot (``slots``), then one per parked task (``parked``)."""
        rows = [self.ops.host(t) for t in (self.st, self.best, self.scaler)]
        parked = list(self.parked)
        if parked:
            rows = [self.ops.append(tree, [self.parked[t][part] for t in parked]) for part, tree in enumerate(rows)]
        rows_st, rows_best, rows_sc = rows
        return {
            "slots": [list(t) if t is not None else None for t in self.slots],
            "parked": [list(t) for t in parked],
            "layout": [self.engine.exe.strategy, self.n_slots],
            "state": rows_st,
            "best": rows_best,
            "scaler": rows_sc,
            "book": {k: asdict(v) for k, v in self.book.items()},
            "pending": [list(t) for t in self.pending],
            "curves": self.curves,
        }


def _task(key: str) -> TaskId:
    return tuple(int(x) for x in key.split("-"))


def _hyper(run: SlotRun, t: TaskId) -> GridPoint | None:
    return run.points[t[0]] if run.grid else None


def _init(run: SlotRun, t: TaskId):
    """Task t's fresh fold state (the engine's init: its fold, point and test windows)."""
    p = run.plan(t)
    return run.engine.init_fold(p.fold_id, p.train_idx, _hyper(run, t), test_idx=p.test_idx)


def _scaler(run: SlotRun, t: TaskId):
    """Task t's fold scaler: FoldData's, fitted on the fold's training windows."""
    return run.engine.data.scaler(t[1], run.plan(t).train_idx)


def _lr_at(run: SlotRun, t: TaskId, epoch: int) -> float:
    """The learning rate of the first step of ``epoch`` of task t: the slot's rate times the schedule
    at the optimizer's step count (every step of an epoch updates: epoch x steps)."""
    point = _hyper(run, t) or run.engine.default_point
    return point.lr * float(run.engine.lr_multiplier(epoch * run.steps[t[1]]))


def train_folds(
    engine,
    plans: list[FoldPlan],
    *,
    n_slots: int,
    progress: Progress | None = None,
    resume: dict | None = None,
    done: dict[TaskId, FoldResult] | None = None,
    points: list[GridPoint] | None = None,
    stats: dict | None = None,
) -> tuple[list[FoldResult], list[dict]]:
    """Train every fold in `plans` with early stopping; returns fold results and learning curves.

    ``points`` (grid batching): a list of (gamma, lr) GridPoints; every point trains every fold, the
    slots hold (point, fold) tasks (``done`` and the results are keyed by ``(point, fold_id)``; each
    result's ``hyper`` names its point). Batches, inits and dropout keys of a task derive from its
    fold id, so each point trains exactly as it would alone. ``resume``: a ``progress.save_state``
    snapshot (as RunDir.load_state returns it), continued under this engine's ExecConfig and
    ``n_slots`` whatever they were when it was saved. ``progress.save_state`` is called every
    ``exec.checkpoint_every`` epochs of the scheduler and after the last one (never for 0).
    ``stats`` (a dict) receives ``"slots"``: the most slots an epoch of this call ran with."""
    progress = progress or Progress()
    if points is not None:
        points = [GridPoint(int(g), float(lr)) for g, lr in points]
    if points is not None and not engine.folded and engine.spec.use_bite and len({h.gamma for h in points}) > 1:
        raise ValueError("a grid over gamma needs Engine(folded_bite=True)")
    run = SlotRun(engine, plans, points)
    done = dict(done or {})
    if engine.exe.strategy == "sequential":
        n_slots = 1
    n_slots = max(1, n_slots)
    every = engine.exe.checkpoint_every
    if resume is not None:
        run.restore(resume, set(done), n_slots)
    else:
        todo = [t for t in run.tasks if t not in done]
        if not todo:
            record = [c for r in done.values() for c in r.curves]
            if progress.on_curves:
                progress.on_curves(record, True)
            return sorted(done.values(), key=lambda r: r.task), record
        run.start(todo, n_slots)
    results = list(done.values())
    run.curves = [c for r in results for c in r.curves] + run.curves
    if progress.on_curves:
        progress.on_curves(list(run.curves), True)

    n_epochs = 0
    while True:
        run.refill()
        if not run.live():
            break
        run.compact()
        run.max_slots = max(run.max_slots, len(run.slots))
        idx, active, fold_ids, epochs = run.epoch_inputs()
        run.st, train_loss = engine.run_epoch(run.st, run.scaler, idx, active, fold_ids, epochs)
        vloss, vf1 = run.validate()
        n_rows = len(run.curves)
        finished = run.record(np.asarray(train_loss), vloss, vf1)
        if progress.on_curves:
            progress.on_curves(run.curves[n_rows:], False)
        for k in finished:
            res = run.finish(k)
            results.append(res)
            if progress.on_fold_done:
                progress.on_fold_done(res)
        if progress.on_epoch:
            live = run.live()
            progress.on_epoch(
                {
                    "active": len(live),
                    "pending": len(run.pending),
                    "done": len(results),
                    "total": len(run.tasks),
                    "val_loss": [float(vloss[k]) for k in live],
                    "book": {k: asdict(v) for k, v in run.book.items()},
                }
            )
        n_epochs += 1
        last = not run.live() and not run.pending
        if progress.save_state and every and (n_epochs % every == 0 or last):
            progress.save_state(run.state())
    results.sort(key=lambda r: r.task)
    run.curves.sort(key=lambda c: (c.get("point", 0), c["fold_id"], c["epoch"]))
    if stats is not None:
        stats["slots"] = run.max_slots
    return results, run.curves
