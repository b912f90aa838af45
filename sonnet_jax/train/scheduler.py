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
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import expit

from sonnet_jax.eval import metrics as M
from sonnet_jax.train.engine import Engine
from sonnet_jax.train.folds import FoldPlan, epoch_batches, steps_per_epoch
from sonnet_jax.train.step import GridPoint, lr_multiplier, stack_trees, tmap, tree_row, tree_where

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


def _padded(idx_list: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    V = max(1, max(len(i) for i in idx_list))
    out = np.zeros((len(idx_list), V), np.int32)
    mask = np.zeros((len(idx_list), V), bool)
    for k, i in enumerate(idx_list):
        out[k, : len(i)] = i
        mask[k, : len(i)] = True
    return out, mask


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

    def __init__(self, engine: Engine, plans: list[FoldPlan], points: list[GridPoint] | None):
        self.engine = engine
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
        self.lr_mult = lr_multiplier(engine.tcfg)

    def plan(self, t: TaskId) -> FoldPlan:
        return self.by_fold[t[1]]

    def hyper(self, t: TaskId) -> GridPoint | None:
        return self.points[t[0]] if self.grid else None

    def init_task(self, t: TaskId):
        p = self.plan(t)
        return self.engine.init_fold(p.fold_id, p.train_idx, self.hyper(t), test_idx=p.test_idx)

    def lr_at(self, t: TaskId, epoch: int) -> float:
        """The learning rate of the first step of ``epoch`` of task t: the slot's rate times the
        schedule at the optimizer's step count (every step of an epoch updates: epoch x steps)."""
        return (self.hyper(t) or self.engine.default_point).lr * float(self.lr_mult(epoch * self.steps[t[1]]))

    def scaler_for(self, t: TaskId):
        return self.engine.data.scaler(t[1], self.plan(t).train_idx)

    # ---- slots --------------------------------------------------------------------------
    def start(self, todo: list[TaskId], n_slots: int) -> None:
        K = max(1, min(n_slots, len(todo)))
        self.n_slots = n_slots
        self.slots, self.pending = list(todo[:K]), list(todo[K:])
        self.st = tmap(jnp.asarray, stack_trees([tmap(np.asarray, self.init_task(t)) for t in self.slots]))
        self.best = tmap(jnp.copy, self.st.variables)  # its own buffers: the epoch donates st's
        scs = [self.scaler_for(t) for t in self.slots]
        self.scaler = (jnp.asarray(np.stack([s[0] for s in scs])), jnp.asarray(np.stack([s[1] for s in scs])))
        self.book = {_key(t): StopRecord() for t in self.slots}

    def restore(self, resume: dict, done: set, n_slots: int) -> None:
        """Continue from a saved state. The saved slot layout is kept when the state was saved under
        the same strategy and chunk (the same float order as an uninterrupted run); otherwise every
        started task is laid into this run's ``n_slots`` slots by its own saved row."""
        rows, state, best, scaler = _rows(self.engine, resume)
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
        pick = lambda tree, idx: tmap(lambda a: a[np.asarray(idx)], tree)  # noqa: E731
        if min(sel) < 0:  # nothing started: idle rows from a fresh init
            fresh = tmap(np.asarray, self.engine.init_fold(0))
            one = lambda tree: tmap(lambda a: np.repeat(np.asarray(a)[None], len(sel), 0), tree)  # noqa: E731
            st_k, best_k = one(fresh), one(fresh.variables)
            shape = (len(sel),) + self.engine.scaler_shape  # identity rows, replaced as tasks are laid in
            sc_k = (np.zeros(shape, np.float32), np.ones(shape, np.float32))
        else:
            st_k, best_k, sc_k = pick(state, sel), pick(best, sel), pick(scaler, sel)
        self.st, self.best = tmap(jnp.asarray, st_k), tmap(jnp.asarray, best_k)
        self.scaler = tuple(jnp.asarray(a) for a in sc_k)
        self.parked = {rows[r]: (_one(state, r), _one(best, r), _one(scaler, r)) for r in parked}
        self.pending = [rows[r] for r in parked] + pending

    def refill(self) -> None:
        """Pending tasks into free slots: shapes stay, nothing recompiles."""
        for k in range(len(self.slots)):
            if self.slots[k] is None and self.pending:
                t = self.pending.pop(0)
                if t in self.parked:  # a started task: its saved state and stop record
                    st_t, best_t, (lo, hi) = self.parked.pop(t)
                else:
                    st_t = tmap(jnp.asarray, self.init_task(t))
                    best_t = st_t.variables
                    lo, hi = self.scaler_for(t)
                    self.book[_key(t)] = StopRecord()
                self.st = tmap(lambda a, b: a.at[k].set(b), self.st, st_t)
                self.best = tmap(lambda a, b: a.at[k].set(b), self.best, best_t)
                self.scaler = (self.scaler[0].at[k].set(lo), self.scaler[1].at[k].set(hi))
                self.slots[k] = t

    def live(self) -> list[int]:
        return [k for k, t in enumerate(self.slots) if t is not None]

    def compact(self) -> None:
        """Finished tasks leave the batch once a third of the slots are idle (one recompile per size)."""
        live = self.live()
        if live and len(live) < len(self.slots) and len(live) <= int(len(self.slots) * COMPACT_AT):
            sel = jnp.asarray(live)
            self.st, self.best = (tmap(lambda a: a[sel], t) for t in (self.st, self.best))
            self.scaler = tuple(a[sel] for a in self.scaler)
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
        vidx, vmask = _padded([self.plan(t).val_idx if t is not None else np.zeros(0, np.int64) for t in self.slots])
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
                where = f"point {t[0]} ({self.hyper(t)}), " if self.grid else ""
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
                    "lr": self.lr_at(t, rec.epoch - 1),
                    "stop_counter": rec.bad,  # epochs since the stopping criterion last improved
                    "improved": bool(keep[k]),
                    **({"point": t[0]} if self.grid else {}),
                }
            )
            if rec.finished(tcfg.patience, tcfg.max_epochs):
                finished.append(k)
        self.best = tree_where(jnp.asarray(keep), self.st.variables, self.best)
        return finished

    def finish(self, k: int) -> FoldResult:
        eng, t = self.engine, self.slots[k]
        rec = self.book.pop(_key(t))
        pl = self.plan(t)
        gamma = (self.hyper(t) or eng.default_point).gamma
        variables = eng.to_literal(tmap(np.asarray, tree_row(self.best, k)), pl.fold_id, pl.train_idx, gamma)
        res = FoldResult(
            pl,
            rec.best_epoch,
            rec.epoch,
            rec.best_val_loss,
            rec.best_val_f1,
            tmap(np.asarray, variables),
            {"lo": np.asarray(self.scaler[0][k]), "hi": np.asarray(self.scaler[1][k])},
            [c for c in self.curves if (c.get("point", 0), c["fold_id"]) == t],
            t[0],
            self.hyper(t),
        )
        self.slots[k] = None
        return res

    def state(self) -> dict:
        """The resume state: one row per slot (``slots``), then one per parked task (``parked``)."""
        rows_st, rows_best = tmap(np.asarray, self.st), tmap(np.asarray, self.best)
        rows_sc = tmap(np.asarray, self.scaler)
        parked = list(self.parked)
        if parked:
            cat = lambda tree, part: tmap(  # noqa: E731
                lambda a, *b: np.concatenate([a, np.stack(b)]), tree, *[self.parked[t][part] for t in parked]
            )
            rows_st, rows_best, rows_sc = cat(rows_st, 0), cat(rows_best, 1), cat(rows_sc, 2)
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


def _one(tree, r: int):
    return tmap(lambda a: np.asarray(a[r]), tree)


def _rows(engine: Engine, resume: dict) -> tuple[list, dict, dict, tuple]:
    """The saved rows' tasks and (state, best, scaler) trees of numpy leaves with a leading row axis."""
    template = engine.init_fold(0)
    rows = [tuple(t) if t is not None else None for t in list(resume["slots"]) + list(resume.get("parked", []))]

    def unflat(tree, leaves):
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(tree), [np.asarray(a) for a in leaves])

    state = unflat(template, resume["state"])
    best = unflat(template.variables, resume["best"])
    return rows, state, best, tuple(np.asarray(a) for a in resume["scaler"])


def check_resume(engine: Engine, plans: list[FoldPlan], resume: dict, n_points: int = 1) -> None:
    """Raise ValueError (naming what is wrong) unless `resume` is a state this engine can continue:
    one row per saved task in every array, each leaf of the model's shape, known tasks only."""
    template = engine.init_fold(0)
    want = {
        "state": jax.tree_util.tree_leaves(template),
        "best": jax.tree_util.tree_leaves(template.variables),
        "scaler": [np.zeros(engine.scaler_shape)] * 2,  # (3, F), or (3, T, F) per (frame, column)
    }
    try:
        rows = list(resume["slots"]) + list(resume.get("parked", []))
        for k in ("book", "pending", "curves"):
            resume[k]
    except (KeyError, TypeError) as e:
        raise ValueError(f"the book misses {e}") from None
    if not rows:
        raise ValueError("no slot rows")
    for part, leaves in want.items():
        got = resume.get(part)
        if got is None or len(got) != len(leaves):
            raise ValueError(f"{part}: {0 if got is None else len(got)} arrays, the model has {len(leaves)}")
        for i, (a, b) in enumerate(zip(got, leaves)):
            if tuple(np.shape(a)) != (len(rows),) + tuple(np.shape(b)):
                raise ValueError(f"{part} array {i}: shape {np.shape(a)}, expected {(len(rows),) + np.shape(b)}")
    folds = {p.fold_id for p in plans}
    for t in rows + list(resume["pending"]):
        if t is not None and not (len(t) == 2 and 0 <= t[0] < n_points and t[1] in folds):
            raise ValueError(f"unknown task {t}")


def train_folds(
    engine: Engine,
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


def evaluate_folds(engine: Engine, results: list[FoldResult], *, n_slots: int) -> tuple[list[dict], list[np.ndarray]]:
    """Test metrics of each fold's best parameters on its test session (batched over folds)."""
    per_fold, probs = [], []
    n_slots = 1 if engine.exe.strategy == "sequential" else max(1, n_slots)
    for i in range(0, len(results), n_slots):
        chunk = results[i : i + n_slots]
        gammas = [(r.hyper or engine.default_point).gamma for r in chunk]
        variables = tmap(
            jnp.asarray,
            stack_trees([tmap(np.asarray, engine.to_engine_layout(r.variables, g)) for r, g in zip(chunk, gammas)]),
        )
        scaler = (
            jnp.asarray(np.stack([r.scaler["lo"] for r in chunk])),
            jnp.asarray(np.stack([r.scaler["hi"] for r in chunk])),
        )
        tidx, tmask = _padded([r.plan.test_idx for r in chunk])
        logits = engine.logits(variables, scaler, tidx)
        y = engine.y_host[tidx]
        m = M.binary_metrics(jnp.asarray(y), jnp.asarray(logits >= 0), jnp.asarray(tmask))
        for k, r in enumerate(chunk):
            row = {
                "session": r.plan.test_session,
                **{n: float(np.asarray(m[n])[k]) for n in M.METRIC_NAMES},
                "best_epoch": r.best_epoch,
                "epochs": r.epochs_run,
                "val_loss": r.best_val_loss,
                "val_f1": r.best_val_f1,
                "n_train": len(r.plan.train_idx),
                "n_val": len(r.plan.val_idx),
                "n_test": len(r.plan.test_idx),
            }
            per_fold.append(row)
            probs.append(expit(logits[k, : len(r.plan.test_idx)]))  # no overflow warning for large |logit|
    return per_fold, probs
