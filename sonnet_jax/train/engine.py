"""The batched-fold LOSO trainer: the Engine of one (model, run config, data).

One model configuration is trained on every LOSO fold by one compiled program:
params, optimizer state and batch statistics carry a leading fold ("slot") axis, one jitted
call runs a whole epoch (lax.scan over steps, sonnet_jax/train/program.py) for every fold in
the slots, the stacked state donated, and each fold gathers its own batches from the one shared
copy of the window arrays (sonnet_jax/train/folddata.py). Folds that stop early leave their slot
to a pending fold (sonnet_jax/train/scheduler.py).

`strategy="sequential"` runs the same single-fold step, un-vmapped, one fold after
another: the equivalence oracle and the benchmark baseline. Batch orders, splits, inits
and dropout keys derive from (seed, fold id, epoch, step) only, so both strategies and a
resumed run give the same parameters up to float tolerance.

Grid batching (``Engine(folded_bite=True)`` with ``train_folds(points=...)``): the slots may also
hold different (gamma, learning rate) points of a sweep, so a whole gamma x lr grid shares one
compiled program. Each slot's learning rate and gamma are injected hyperparameters of its optimizer
state (sonnet_jax/train/step.py: the learning rate times the schedule of ``train.lr_schedule``);
gamma is folded (sonnet_jax/train/folded_gamma.py).
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import expit

from sonnet_jax.config import ExecConfig, RunConfig
from sonnet_jax.data.windows import reference_bite_source
from sonnet_jax.eval import metrics as M
from sonnet_jax.models.registry import Model
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train import folddata
from sonnet_jax.train.folddata import FoldData
from sonnet_jax.train.folded_gamma import BITE_LAYER, fold_bite_rows, foldable, unfold_bite_rows
from sonnet_jax.train.folds import GridPoint, padded
from sonnet_jax.train.memory import resolve_remat
from sonnet_jax.train.program import build_programs
from sonnet_jax.train.slots import JAX_OPS
from sonnet_jax.train.step import FoldState, lr_multiplier, make_optimizer, stack_trees, with_point

tmap = jax.tree_util.tree_map

# conv impls that differentiate through XLA's own convolution kernel gradient (docs/models.md)
SLOW_IN_SCAN_ON_CPU = ("lax",)


def batch_mean_f1(logits: np.ndarray, y: np.ndarray, mask: np.ndarray, batch_size: int) -> np.ndarray:
    """(K,) the reference's checkpoint metric: Keras' get_f1 (tp / predicted and actual positives of the
    rounded predictions, K.epsilon() = 1e-7 in each ratio) per batch of `batch_size` validation windows
    in order, averaged over the batches (Keras' mean of a batch-level metric)."""
    out = np.zeros(len(logits))
    for k in range(len(logits)):
        n = int(mask[k].sum())
        pred, yy = (logits[k, :n] > 0).astype(np.float64), y[k, :n].astype(np.float64)
        vals = []
        for b in range(0, n, batch_size):
            p, t = pred[b : b + batch_size], yy[b : b + batch_size]
            tp = (p * t).sum()
            prec, rec = tp / (p.sum() + 1e-7), tp / (t.sum() + 1e-7)
            vals.append(2 * prec * rec / (prec + rec + 1e-7))
        out[k] = np.mean(vals) if vals else 0.0
    return out


class Engine:
    """The compiled programs for one (model, run config, data) combination, and the fold states they
    run on.

    ``model``: a registry :class:`Model` (or any object with the same init/apply/l2_penalty);
    ``run`` the RunConfig (model, train); ``exe`` the ExecConfig (strategy, epoch driver, conv impl,
    eval batch). The data: ``data`` (a :class:`FoldData`), else the arrays ``x, bite, y`` with
    ``scale`` (min-max scaling on). The programs (sonnet_jax/train/program.py) are built and jitted
    once here; ``_compiled`` lowers and compiles each for the shapes it meets (``compile_seconds``).
    ``ops``: the pure functions the scheduler changes the slot arrays with (sonnet_jax/train/slots.py)."""

    ops = JAX_OPS

    def __init__(
        self,
        model,
        run: RunConfig,
        spec: FeatureSpec,
        x=None,
        bite=None,
        y=None,
        *,
        exe: ExecConfig = ExecConfig(),
        scale: bool | None = None,
        folded_bite: bool = False,
        data: FoldData | None = None,
    ):
        self.model, self.run, self.exe, self.spec = model, run, exe, spec
        self.mcfg, self.tcfg = run.model, run.train
        if exe.conv_impl in SLOW_IN_SCAN_ON_CPU and self.epoch_driver == "scan" and jax.default_backend() == "cpu":
            warnings.warn(
                f"conv_impl={exe.conv_impl!r} under the scan epoch driver on CPU: XLA CPU runs that "
                "conv's kernel gradient 20-50x slower inside a scan; use "
                "conv_impl='auto' or epoch_driver='loop'",
                RuntimeWarning,
                stacklevel=2,
            )
        self.data = data if data is not None else folddata.fold_data(x, bite, y, run, scale=scale)
        d = self.data
        self.scale, self.scaler_shape = d.scale, d.scaler_shape
        self.x, self.bite, self.y, self.x_host, self.y_host = d.x, d.bite, d.y, d.x_host, d.y_host
        # data.bite_alignment="reference": each fold state carries the window whose bites each window gets
        self.bite_slip = run.data.bite_alignment == "reference" and spec.use_bite
        self.folded = bool(folded_bite and spec.use_bite)
        self.bite_layer = BITE_LAYER.get(run.model.name, "out")
        if self.folded:
            why = foldable(run)
            if why is not None:
                raise ValueError(f"a folded-gamma engine needs the folding precondition: {why}")
        # Adam x schedule x the slot's learning rate (x its gamma on the folded bite rows): per-slot
        # hyperparameters are optimizer state (sonnet_jax/train/step.py)
        self.tx = make_optimizer(run.train, self.bite_layer if self.folded else None)
        self.lr_multiplier = lr_multiplier(run.train)  # step count -> the schedule's factor
        self.model_kw = {"conv": ConvSpec(exe.conv_impl, exe.conv_precision)} if isinstance(model, Model) else {}
        self.base_key = jax.random.PRNGKey(run.train.seed)
        self.remat = resolve_remat(run, exe, spec, np.asarray(d.x_host).nbytes)  # "off" | "conv" | "full"
        self.programs = build_programs(
            model,
            run,
            exe,
            spec,
            tx=self.tx,
            scale=self.scale,
            folded=self.folded,
            remat=self.remat,
            model_kw=self.model_kw,
        )
        self.compile_seconds = 0.0
        self._cache: dict = {}

    @property
    def default_point(self) -> GridPoint:
        """The (gamma, lr) of the run config: what a slot holds outside a grid."""
        return GridPoint.of(self.run)

    def fit_scaler(self, train_idx) -> tuple[np.ndarray, np.ndarray]:
        """A fold's (lo, hi) (sonnet_jax/train/folddata.py: fit_scaler): min-max over its training
        windows (``train.scaler_fit="all"``: every window), per column or per (frame, column); identity
        unscaled."""
        return folddata.fit_scaler(self.data, train_idx)

    def init_fold(self, fold_id: int, train_idx=None, point: GridPoint | None = None, test_idx=None) -> FoldState:
        """Fresh fold state: variables (folded layout on a folded engine), optimizer state holding the
        slot's (gamma, lr) (``point``; default: the run config's), class weights. With
        ``data.bite_alignment="reference"`` also ``bite_src`` (N,): the window whose bite features each
        window gets in the fold whose test windows are ``test_idx``."""
        point = point or self.default_point
        if not self.folded and self.spec.use_bite and point.gamma != self.default_point.gamma:
            raise ValueError(
                f"gamma {point.gamma} differs from the model config's {self.default_point.gamma}: "
                "per-slot gamma needs Engine(folded_bite=True)"
            )
        v, cw = literal_init(self, fold_id, train_idx, point.gamma)
        params = fold_bite_rows(v["params"], self.bite_layer, point.gamma) if self.folded else v["params"]
        bite_src = None
        if self.bite_slip:
            test = np.zeros(0, np.int64) if test_idx is None else np.asarray(test_idx)
            bite_src = jnp.asarray(reference_bite_source(self.y_host, test), jnp.int32)
        return FoldState(
            params=params,
            batch_stats=v.get("batch_stats", {}),
            opt_state=with_point(self.tx.init(params), point),
            class_w=jnp.asarray(cw, jnp.float32),
            bite_src=bite_src,
        )

    def to_literal(self, variables: dict, fold_id: int, train_idx, gamma: int) -> dict:
        """A folded engine's variables in the literal layout the model config describes."""
        if not self.folded:
            return variables
        init, _ = literal_init(self, fold_id, train_idx, gamma)
        return {
            **variables,
            "params": tmap(np.asarray, unfold_bite_rows(variables["params"], self.bite_layer, gamma, init["params"])),
        }

    def to_engine_layout(self, variables: dict, gamma: int) -> dict:
        """Literal variables -> the layout this engine applies (folded on a folded engine)."""
        if not self.folded:
            return variables
        return {**variables, "params": fold_bite_rows(variables["params"], self.bite_layer, gamma)}

    def _compiled(self, name, fn, *args):
        """``fn`` (one of ``self.programs``) lowered and compiled for these arguments' shapes, once."""
        shapes = tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves(args))
        key = (name, shapes)
        if key not in self._cache:
            t0 = time.perf_counter()
            self._cache[key] = fn.lower(*args).compile()
            self.compile_seconds += time.perf_counter() - t0
        return self._cache[key]

    @property
    def epoch_driver(self) -> str:
        d = self.exe.epoch_driver
        # auto = scan (the epoch in one program); "loop" (a jitted step per batch) is there for
        # machines where the scan is slower, e.g. oversubscribed cores (docs/benchmarks.md compares both)
        return "scan" if d == "auto" else d

    def run_epoch(self, st, scaler, idx, active, fold_ids, epochs):
        """One epoch of every slot: ``st`` (stacked FoldState) is DONATED (its buffers become the new
        state's: do not use it afterwards); returns (new state, (K,) mean training loss)."""
        fold_ids = jnp.asarray(fold_ids, jnp.int32)
        epochs = jnp.asarray(epochs, jnp.int32)
        p = self.programs
        if self.epoch_driver == "scan":
            args = (st, scaler, self.x, self.bite, self.y, jnp.asarray(idx), jnp.asarray(active), fold_ids, epochs)
            return self._compiled("epoch", p.epoch, *args)(*args)
        total = jnp.zeros(idx.shape[1])
        for s in range(idx.shape[0]):
            args = (st, scaler, self.x, self.bite, self.y, jnp.asarray(idx[s]), jnp.asarray(active[s]))
            args = args + (jnp.int32(s), fold_ids, epochs)
            st, loss = self._compiled("step", p.step, *args)(*args)
            total = total + loss
        return st, total / np.maximum(np.asarray(active).sum(0), 1)

    def logits(self, variables, scaler, idx: np.ndarray, bite_src=None) -> np.ndarray:
        """idx (K, V) -> logits (K, V), evaluated in chunks of eval_batch windows per fold. ``bite_src``
        (K, N): the window whose bite features each window gets (default: its own)."""
        K, V = idx.shape
        bidx_all = idx if bite_src is None else np.take_along_axis(np.asarray(bite_src), idx, axis=1)
        E = self.exe.eval_batch
        out = np.zeros((K, V), np.float32)
        for c in range(0, V, E):
            chunk = np.zeros((K, E), np.int32)
            part = idx[:, c : c + E]
            chunk[:, : part.shape[1]] = part
            bchunk = np.zeros((K, E), np.int32)
            bchunk[:, : part.shape[1]] = bidx_all[:, c : c + E]
            args = (variables, scaler, self.x, self.bite, jnp.asarray(chunk), jnp.asarray(bchunk))
            got = self._compiled("eval", self.programs.predict, *args)(*args)
            out[:, c : c + part.shape[1]] = np.asarray(got)[:, : part.shape[1]]
        return out

    def validation_scores(
        self, st: FoldState, scaler, vidx: np.ndarray, vmask: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(K,) validation loss and F1 of every slot (eval-mode BN, no dropout) on windows vidx (K, V).
        ``train.val_loss_l2`` adds each slot's L2 penalty to the loss (Keras' val_loss);
        ``train.checkpoint_f1="batch-mean"`` gives the reference's batch-averaged get_f1."""
        p = self.programs
        vlog = self.logits(st.variables, scaler, vidx, st.bite_src)
        vy = self.y_host[vidx]
        args = (jnp.asarray(vlog), jnp.asarray(vy, jnp.float32), jnp.asarray(vmask, jnp.float32), st.class_w)
        vloss = np.asarray(self._compiled("val_loss", p.val_loss, *args)(*args), np.float64)
        if self.tcfg.val_loss_l2:
            vloss = vloss + np.asarray(self._compiled("l2", p.l2, st.params)(st.params), np.float64)
        if self.tcfg.checkpoint_f1 == "batch-mean":
            return vloss, batch_mean_f1(vlog, vy, vmask, self.tcfg.batch_size)
        vm = M.binary_metrics(jnp.asarray(vy), jnp.asarray(vlog >= 0), jnp.asarray(vmask))
        return vloss, np.asarray(vm["f1"])

    def epoch_memory_bytes(self, n_slots: int, steps: int) -> int:
        """Peak temporary bytes XLA plans for one epoch call with `n_slots` folds (compiles and caches it)."""
        one = self.init_fold(0)
        st = tmap(lambda a: jnp.broadcast_to(jnp.asarray(a), (n_slots,) + jnp.shape(a)), one)
        sc = (jnp.zeros((n_slots,) + self.scaler_shape), jnp.ones((n_slots,) + self.scaler_shape))
        idx = jnp.zeros((steps, n_slots, self.tcfg.batch_size), jnp.int32)
        active = jnp.zeros((steps, n_slots), bool)
        ids = jnp.zeros(n_slots, jnp.int32)
        if self.epoch_driver == "scan":
            args = (st, sc, self.x, self.bite, self.y, idx, active, ids, ids)
            ma = self._compiled("epoch", self.programs.epoch, *args).memory_analysis()
        else:
            args = (st, sc, self.x, self.bite, self.y, idx[0], active[0], jnp.int32(0), ids, ids)
            ma = self._compiled("step", self.programs.step, *args).memory_analysis()
        state_bytes = sum(a.size * a.dtype.itemsize for a in jax.tree_util.tree_leaves(st))
        return int(ma.temp_size_in_bytes) + 3 * state_bytes


@functools.lru_cache(maxsize=64)
def _jitted_init(model, cfg, spec, kw: tuple):
    """``model.init(key, cfg, spec, **kw)`` as one compiled program of the key: XLA keeps the
    initialisers and drops init's dummy forward pass, which run op by op would compile and run every
    layer at B = 1 (6-7 s for a fresh tiny Triplet-SoNNET, against 1-2 s for this program)."""
    return jax.jit(lambda key: model.init(key, cfg, spec, **dict(kw)))


def literal_init(engine: Engine, fold_id: int, train_idx=None, gamma: int | None = None) -> tuple[dict, tuple]:
    """Variables of one fold in the literal gamma layout, and its (negative, positive) BCE weights.
    With ``train.prior_bias`` and the fold's training windows, the output unit's bias starts at
    logit(positive rate the loss sees), so the first epochs are not spent learning the class
    prior (training labels only: no leak)."""
    key = jax.random.fold_in(jax.random.fold_in(engine.base_key, fold_id), 0x1417)
    cfg, tcfg = engine.mcfg, engine.tcfg
    if gamma is not None and int(gamma) != cfg.gamma:
        cfg = dataclasses.replace(cfg, gamma=int(gamma))
    v = _jitted_init(engine.model, cfg, engine.spec, tuple(sorted(engine.model_kw.items())))(key)
    have = train_idx is not None and len(train_idx) > 0
    p = float(np.clip(engine.y_host[np.asarray(train_idx)].mean(), 1e-3, 1 - 1e-3)) if have else 0.5
    # (weight of a negative, weight of a positive) in the BCE; part of the fold state, never trained
    cw = (0.5 / (1 - p), 0.5 / p) if tcfg.class_weight == "balanced" and have else (1.0, 1.0)
    if tcfg.prior_bias and have and "out" in v["params"]:
        pw = p * cw[1] / (p * cw[1] + (1 - p) * cw[0])  # the positive rate the weighted loss sees
        out = dict(v["params"]["out"], bias=jnp.full_like(v["params"]["out"]["bias"], np.log(pw / (1 - pw))))
        v = dict(v, params=dict(v["params"], out=out))
    return v, cw


def evaluate_folds(engine: Engine, results: list, *, n_slots: int) -> tuple[list[dict], list[np.ndarray]]:
    """Test metrics of each fold's kept parameters (FoldResults of the scheduler) on its test session,
    batched over folds; and each fold's test probabilities."""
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
        tidx, tmask = padded([r.plan.test_idx for r in chunk])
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
