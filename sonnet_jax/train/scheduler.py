"""The slot scheduler: every fold (or (grid point, fold) task) of a run through one compiled program."""
from __future__ import annotations
from dataclasses import dataclass, field
from typing import Callable
import jax
import jax.numpy as jnp
import numpy as np
from sonnet_jax.eval import metrics as M
from sonnet_jax.train.folds import FoldPlan, epoch_batches, steps_per_epoch
from sonnet_jax.train.engine import Engine, _slot, _stack, _tree_where, fit_minmax, tmap


@dataclass
class FoldResult:
    plan: FoldPlan
    best_epoch: int
    epochs_run: int
    best_val_loss: float
    best_val_f1: float
    variables: dict          # host numpy {"params", "batch_stats"}, literal gamma layout
    scaler: dict             # {"lo", "hi"} (3, F) or identity
    curves: list = field(default_factory=list)
    hyper: dict | None = None  # grid batching: {"gamma", "lr"} of the point; None: the engine's own
    task_id: int | None = None


TASK_STRIDE = 10_000  # grid batching: task id = point index * TASK_STRIDE + fold id


def _padded(idx_list: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    V = max(1, max(len(i) for i in idx_list))
    out = np.zeros((len(idx_list), V), np.int32)
    mask = np.zeros((len(idx_list), V), bool)
    for k, i in enumerate(idx_list):
        out[k, :len(i)] = i
        mask[k, :len(i)] = True
    return out, mask


def _bce(logits, y, mask, class_w=None):
    """Mean (optionally class-weighted) BCE per slot; class_w (K, 2) = (negative, positive) weights."""
    l = np.maximum(logits, 0) - logits * y + np.log1p(np.exp(-np.abs(logits)))
    if class_w is not None:
        cw = np.asarray(class_w)
        l = l * (cw[:, :1] + (cw[:, 1:] - cw[:, :1]) * y)
    return (l * mask).sum(1) / np.maximum(mask.sum(1), 1)


@dataclass
class Progress:
    """Callbacks a caller may hook (progress bar, checkpoints)."""
    on_epoch: Callable[[dict], None] | None = None
    on_fold_done: Callable[[FoldResult], None] | None = None
    save_state: Callable[[dict], None] | None = None


def task_ids(plans: list[FoldPlan], hypers: list[dict] | None) -> dict[int, tuple[FoldPlan, dict | None]]:
    """Task id -> (fold plan, grid point hyperparameters). Without a grid the task id is the fold id."""
    if hypers is None:
        return {p.fold_id: (p, None) for p in plans}
    if any(p.fold_id >= TASK_STRIDE for p in plans):
        raise ValueError(f"grid batching supports fold ids below {TASK_STRIDE}")
    return {h * TASK_STRIDE + p.fold_id: (p, dict(hp)) for h, hp in enumerate(hypers) for p in plans}


def train_folds(engine: Engine, plans: list[FoldPlan], *, n_slots: int, progress: Progress | None = None,
                resume: dict | None = None, done: dict[int, FoldResult] | None = None,
                hypers: list[dict] | None = None) -> tuple[list[FoldResult], list[dict]]:
    """Train every fold in `plans` with early stopping; returns fold results and learning curves.

    ``hypers`` (grid batching): a list of {"gamma", "lr"} points; every point trains every fold, the
    slots hold (point, fold) tasks with ids ``point * TASK_STRIDE + fold_id`` (``done`` and the
    results use these ids; each result's ``hyper`` names its point). Batches, inits and dropout keys
    of a task derive from its fold id, so each point trains exactly as it would alone."""
    tcfg = engine.tcfg
    progress = progress or Progress()
    B = tcfg.batch_size
    tasks = task_ids(plans, hypers)
    if hypers is not None and not engine.folded and engine.spec.use_bite and \
            len({int(h.get("gamma", engine.hyper_default()["gamma"])) for h in hypers}) > 1:
        raise ValueError("a grid over gamma needs Engine(folded_bite=True)")
    by_id = {t: pl for t, (pl, _) in tasks.items()}
    hyper_of = {t: hp for t, (_, hp) in tasks.items()}
    grid = hypers is not None
    done = dict(done or {})
    x_host = engine.x_host
    if tcfg.strategy == "sequential":
        n_slots = 1
    S = {t: steps_per_epoch(len(p.train_idx), B) for t, p in by_id.items()}
    S_max = max(S.values())

    def init_task(t):
        return engine.init_fold(by_id[t].fold_id, by_id[t].train_idx, hyper_of[t])
    sign = 1.0 if tcfg.criterion == "val_loss" else -1.0

    def scaler_for(p):
        if engine.scale:
            return fit_minmax(x_host, p.train_idx)
        F = engine.spec.width
        return np.zeros((3, F), np.float32), np.ones((3, F), np.float32)

    def new_book():
        return {"epoch": 0, "best": float("inf"), "bad": 0, "best_epoch": -1, "best_val_loss": float("nan"),
                "best_val_f1": float("nan")}

    if resume is not None:
        slots = [f if f not in done else -1 for f in resume["slots"]]
        template = engine.init_fold(0)
        unflat = lambda tree, leaves: jax.tree_util.tree_unflatten(  # noqa: E731
            jax.tree_util.tree_structure(tree), [jnp.asarray(a) for a in leaves])
        st = unflat(template, resume["state"])
        best = unflat({"params": template["params"], "batch_stats": template["batch_stats"]}, resume["best"])
        scaler = tuple(jnp.asarray(a) for a in resume["scaler"])
        book = {k: v for k, v in resume["book"].items() if int(k) not in done}
        pending = [f for f in resume["pending"] if f not in done]
        curves = [c for c in resume["curves"] if c.get("task", c["fold_id"]) not in done]
    else:
        pending = [t for t in by_id if t not in done]
        if not pending:
            return sorted(done.values(), key=lambda r: r.task_id if r.task_id is not None else r.plan.fold_id), [c for r in done.values() for c in r.curves]
        K = max(1, min(n_slots, len(pending)))
        slots = pending[:K]
        pending = pending[K:]
        init = [init_task(f) for f in slots]
        st = tmap(jnp.asarray, _stack([tmap(np.asarray, s) for s in init]))
        best = {"params": st["params"], "batch_stats": st["batch_stats"]}
        scs = [scaler_for(by_id[f]) for f in slots]
        scaler = (jnp.asarray(np.stack([s[0] for s in scs])), jnp.asarray(np.stack([s[1] for s in scs])))
        book = {str(f): new_book() for f in slots}
        curves = []
    results = list(done.values())
    curves = [c for r in results for c in r.curves] + curves

    while True:
        # refill free slots with pending folds: shapes stay, nothing recompiles
        for k in range(len(slots)):
            if slots[k] < 0 and pending:
                nf = pending.pop(0)
                fresh = tmap(jnp.asarray, init_task(nf))
                st = tmap(lambda a, b: a.at[k].set(b), st, fresh)
                best = tmap(lambda a, b: a.at[k].set(b), best, {"params": fresh["params"],
                                                              "batch_stats": fresh["batch_stats"]})
                lo, hi = scaler_for(by_id[nf])
                scaler = (scaler[0].at[k].set(lo), scaler[1].at[k].set(hi))
                slots[k] = nf
                book[str(nf)] = new_book()
        live = [k for k, f in enumerate(slots) if f >= 0]
        if not live:
            break
        if len(live) <= len(slots) // 2:  # compact: finished folds leave the batch
            sel = jnp.asarray(live)
            st, best = (tmap(lambda a: a[sel], t) for t in (st, best))
            scaler = tuple(a[sel] for a in scaler)
            slots = [slots[k] for k in live]
        K = len(slots)
        idx = np.zeros((S_max if tcfg.strategy == "vmap" else S[slots[0]], K, B), np.int32)
        active = np.zeros(idx.shape[:2], bool)
        epochs = np.zeros(K, np.int32)
        for k, f in enumerate(slots):
            if f < 0:
                continue
            e = book[str(f)]["epoch"]
            b = epoch_batches(by_id[f], seed=tcfg.seed, epoch=e, batch_size=B)
            idx[:len(b), k] = b
            active[:len(b), k] = True
            epochs[k] = e
        fold_ids = np.array([by_id[f].fold_id if f >= 0 else 0 for f in slots], np.int32)
        st, train_loss = engine.run_epoch(st, scaler, idx, active, fold_ids, epochs)
        # validation on every slot at once (eval-mode BN, no dropout)
        vidx, vmask = _padded([by_id[f].val_idx if f >= 0 else np.zeros(0, np.int64) for f in slots])
        vlog = engine.logits({"params": st["params"], "batch_stats": st["batch_stats"]}, scaler, vidx)
        vy = engine.y_host[vidx]
        vloss = _bce(vlog, vy, vmask, st["class_w"])
        vm = M.binary_metrics(jnp.asarray(vy), jnp.asarray(vlog >= 0), jnp.asarray(vmask))
        vf1 = np.asarray(vm["f1"])
        train_loss = np.asarray(train_loss)
        improved = np.zeros(K, bool)
        finished = []
        for k, f in enumerate(slots):
            if f < 0:
                continue
            bk = book[str(f)]
            crit = sign * (vloss[k] if tcfg.criterion == "val_loss" else vf1[k])
            if crit < bk["best"]:
                improved[k] = True
                bk.update(best=float(crit), bad=0, best_epoch=bk["epoch"], best_val_loss=float(vloss[k]),
                          best_val_f1=float(vf1[k]))
            else:
                bk["bad"] += 1
            curves.append({"fold_id": by_id[f].fold_id, "session": by_id[f].test_session, "epoch": bk["epoch"],
                           "train_loss": float(train_loss[k]), "val_loss": float(vloss[k]),
                           "val_f1": float(vf1[k]), "improved": bool(improved[k]), **({"task": f} if grid else {})})
            bk["epoch"] += 1
            if bk["bad"] >= tcfg.patience or bk["epoch"] >= tcfg.max_epochs:
                finished.append(k)
        best = _tree_where(jnp.asarray(improved), {"params": st["params"], "batch_stats": st["batch_stats"]}, best)
        for k in finished:
            f = slots[k]
            bk = book.pop(str(f))
            pl = by_id[f]
            hp = {**engine.hyper_default(), **(hyper_of[f] or {})}
            variables = engine.to_literal(tmap(np.asarray, _slot(best, k)), pl.fold_id, pl.train_idx, int(hp["gamma"]))
            res = FoldResult(pl, bk["best_epoch"], bk["epoch"], bk["best_val_loss"], bk["best_val_f1"],
                             tmap(np.asarray, variables),
                             {"lo": np.asarray(scaler[0][k]), "hi": np.asarray(scaler[1][k])},
                             [c for c in curves if c.get("task", c["fold_id"]) == f],
                             hyper_of[f], f)
            results.append(res)
            if progress.on_fold_done:
                progress.on_fold_done(res)
            slots[k] = -1
        live = [k for k, f in enumerate(slots) if f >= 0]
        if progress.on_epoch:
            progress.on_epoch({"active": len(live), "pending": len(pending), "done": len(results),
                               "total": len(plans), "val_loss": [float(vloss[k]) for k in live] if live else [],
                               "book": book})
        if progress.save_state and slots:
            progress.save_state({"slots": list(slots), "state": tmap(np.asarray, st), "best": tmap(np.asarray, best),
                                 "scaler": tmap(np.asarray, scaler), "book": book, "pending": list(pending),
                                 "curves": curves})
    results.sort(key=lambda r: r.task_id if r.task_id is not None else r.plan.fold_id)
    return results, curves


def evaluate_folds(engine: Engine, results: list[FoldResult], *, n_slots: int) -> tuple[list[dict], list[np.ndarray]]:
    """Test metrics of each fold's best parameters on its test session (batched over folds)."""
    per_fold, probs = [], []
    n_slots = 1 if engine.tcfg.strategy == "sequential" else max(1, n_slots)
    for i in range(0, len(results), n_slots):
        chunk = results[i:i + n_slots]
        dflt = engine.hyper_default()["gamma"]
        variables = tmap(jnp.asarray, _stack([tmap(np.asarray, engine.to_engine_layout(
            r.variables, int((r.hyper or {}).get("gamma", dflt)))) for r in chunk]))
        scaler = (jnp.asarray(np.stack([r.scaler["lo"] for r in chunk])),
                  jnp.asarray(np.stack([r.scaler["hi"] for r in chunk])))
        tidx, tmask = _padded([r.plan.test_idx for r in chunk])
        logits = engine.logits(variables, scaler, tidx)
        y = engine.y_host[tidx]
        m = M.binary_metrics(jnp.asarray(y), jnp.asarray(logits >= 0), jnp.asarray(tmask))
        for k, r in enumerate(chunk):
            row = {"session": r.plan.test_session, **{n: float(np.asarray(m[n])[k]) for n in M.METRIC_NAMES},
                   "best_epoch": r.best_epoch, "epochs": r.epochs_run, "val_loss": r.best_val_loss,
                   "val_f1": r.best_val_f1, "n_train": len(r.plan.train_idx), "n_val": len(r.plan.val_idx),
                   "n_test": len(r.plan.test_idx)}
            per_fold.append(row)
            probs.append(1.0 / (1.0 + np.exp(-logits[k, :len(r.plan.test_idx)])))
    return per_fold, probs
