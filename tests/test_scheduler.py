"""The slot scheduler is host bookkeeping (sonnet_jax/train/scheduler.py): it imports no JAX, and it runs
on numpy arrays when the engine's ``ops`` and programs are numpy ones. Here a numpy engine whose
"epoch" counts epochs and whose validation loss is lowest at a fold-dependent epoch: the scheduler must
stop, keep, refill, compact, save and resume each task by its own rows."""

import copy
import subprocess
import sys
from typing import NamedTuple

import numpy as np

from sonnet_jax.config import ExecConfig, TrainConfig
from sonnet_jax.train.folds import FoldPlan, GridPoint
from sonnet_jax.train.scheduler import Progress, train_folds


def test_the_scheduler_imports_no_jax():
    code = "import sys, sonnet_jax.train.scheduler; print(sorted(m for m in sys.modules if m.split('.')[0] == 'jax'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def _tmap(f, t, *rest):
    if isinstance(t, dict):
        return {k: _tmap(f, t[k], *[r[k] for r in rest]) for k in t}
    if isinstance(t, tuple):
        vals = [_tmap(f, a, *[r[i] for r in rest]) for i, a in enumerate(t)]
        return type(t)(*vals) if hasattr(t, "_fields") else tuple(vals)
    return f(t, *rest)


class St(NamedTuple):
    params: np.ndarray  # (fold id, epochs trained)

    @property
    def variables(self):
        return {"params": self.params}


class NumpyOps(NamedTuple):
    stack = staticmethod(lambda trees: _tmap(lambda *xs: np.stack(xs), *trees))
    put = staticmethod(lambda tree, k, row: _tmap(lambda a, b: np.concatenate([a[:k], [b], a[k + 1 :]]), tree, row))
    take = staticmethod(lambda tree, rows: _tmap(lambda a: a[np.asarray(rows)], tree))
    where = staticmethod(
        lambda mask, new, old: _tmap(lambda n, o: np.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old)
    )
    copy = staticmethod(lambda tree: _tmap(np.copy, tree))
    device = staticmethod(lambda tree: _tmap(np.asarray, tree))
    host = staticmethod(lambda tree: _tmap(np.asarray, tree))
    row = staticmethod(lambda tree, r: _tmap(lambda a: np.asarray(a[r]), tree))
    append = staticmethod(lambda tree, rows: _tmap(lambda a, *b: np.concatenate([a, np.stack(b)]), tree, *rows))
    repeat = staticmethod(lambda tree, n: _tmap(lambda a: np.repeat(np.asarray(a)[None], n, 0), tree))
    unpack = staticmethod(
        lambda engine, resume: (
            [tuple(t) if t is not None else None for t in list(resume["slots"]) + list(resume["parked"])],
            resume["state"],
            resume["best"],
            tuple(resume["scaler"]),
        )
    )


class Data:
    def scaler(self, fold_id, train_idx):
        return np.full((3, 2), fold_id, np.float32), np.full((3, 2), fold_id + 1, np.float32)


class NumpyEngine:
    """The engine surface the scheduler calls, in numpy. Fold f's validation loss is lowest after
    epoch ``best(f)``; an epoch call adds 1 to the trained-epochs entry of every active slot."""

    ops = NumpyOps()
    data = Data()
    scaler_shape = (3, 2)
    folded = False

    def __init__(self, tcfg, exe):
        self.tcfg, self.exe = tcfg, exe
        self.default_point = GridPoint(1, 1e-3)
        self.spec = type("Spec", (), {"use_bite": False})()
        self.lr_multiplier = lambda step: 1.0
        self.calls = []

    def init_fold(self, fold_id, train_idx=None, point=None, test_idx=None):
        return St(np.array([fold_id, 0.0], np.float32))

    def to_literal(self, variables, fold_id, train_idx, gamma):
        return variables

    def run_epoch(self, st, scaler, idx, active, fold_ids, epochs):
        self.calls.append(len(fold_ids))
        assert all(isinstance(a, np.ndarray) for a in (st.params, scaler[0], scaler[1]))
        np.testing.assert_array_equal(st.params[active.any(0), 0], fold_ids[active.any(0)])  # each row its task
        np.testing.assert_array_equal(scaler[0][active.any(0), 0, 0], fold_ids[active.any(0)])
        params = st.params.copy()
        params[:, 1] += active.any(0)
        return St(params), np.ones(len(fold_ids))

    def validation_scores(self, st, scaler, vidx, vmask):
        f, e = st.params[:, 0], st.params[:, 1]
        return np.abs(e - best(f)), np.zeros(len(f))


def best(fold):
    return np.asarray(fold) % 3 + 1  # epochs trained at the lowest validation loss


def _plans(n):
    idx = np.arange(8)
    return [FoldPlan(f, f"{f:02d}", idx, idx[:2], idx[:2]) for f in range(n)]


def test_the_scheduler_drives_numpy_slots_through_stop_refill_compact_and_resume():
    tcfg = TrainConfig(patience=2, max_epochs=10, batch_size=4)
    eng = NumpyEngine(tcfg, ExecConfig(checkpoint_every=1))
    plans = _plans(5)
    finished, saves, stats = [], [], {}
    prog = Progress(on_fold_done=finished.append, save_state=lambda s: saves.append((copy.deepcopy(s), list(finished))))
    res, curves = train_folds(eng, plans, n_slots=3, progress=prog, stats=stats)
    assert [r.plan.fold_id for r in res] == [0, 1, 2, 3, 4] and stats["slots"] == 3
    for r in res:
        f = r.plan.fold_id
        assert r.best_epoch == best(f) - 1 and r.epochs_run == best(f) + tcfg.patience
        np.testing.assert_array_equal(r.variables["params"], [f, best(f)])  # the kept epoch's row of this task
        np.testing.assert_array_equal(r.scaler["lo"], np.full((3, 2), f))
    assert min(eng.calls) < 3  # the slots were compacted once no task was pending
    assert len(curves) == sum(r.epochs_run for r in res)
    # resume from a state saved mid-run into another number of slots: the same results
    mid, done = saves[2]  # after epoch 3: fold 0 done, the others started or pending
    assert [r.plan.fold_id for r in done] == [0] and mid["pending"]
    eng2 = NumpyEngine(tcfg, ExecConfig(checkpoint_every=1))
    res2, curves2 = train_folds(eng2, plans, n_slots=2, resume=mid, done={r.task: r for r in done})
    assert [(r.plan.fold_id, r.best_epoch, r.epochs_run) for r in res2] == [
        (r.plan.fold_id, r.best_epoch, r.epochs_run) for r in res
    ]
    for a, b in zip(res, res2):
        np.testing.assert_array_equal(a.variables["params"], b.variables["params"])
    assert max(eng2.calls) <= 2 and curves2 == curves
