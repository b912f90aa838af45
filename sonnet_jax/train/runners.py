"""`sonnet-jax loso`: one model configuration over every LOSO fold, written to a run directory.

RUN_DIR/
  config.json          model, train and feature configs, cache key, versions
  per_fold.csv         test metrics per fold (plus best epoch, validation scores, sizes)
  summary.json         {"folds", "mean", "std", "per_fold"} (sonnet_jax.metrics.aggregate)
  curves.csv           per fold and epoch: train loss, validation loss and F1
  predictions.csv      per test window: session, diner, start_frame, label, probability
  timings.json         compile, train, evaluate seconds
  checkpoints/fold-SS/ best parameters of the fold (Orbax), fold-SS.json its metadata
  state/               the last epoch's resume state (removed when the run completes)
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.eval import metrics as M
from sonnet_jax.data.windows import Windows, load_windows
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.config import TrainConfig, train_preset
from sonnet_jax.train.folds import FoldPlan, plan_folds
from sonnet_jax.train.rundir import RunDir, _versions, _write_csv, _write_json


NEURAL = ("triplet-sonnet", "couplet-sonnet", "triplet-tcn", "couplet-tcn")


BASELINES = ("svm", "logistic-sgd", "always-feed")


ALL_MODELS = NEURAL + BASELINES


def auto_fold_chunk(engine, plans: list[FoldPlan], tcfg: TrainConfig) -> int:
    """Folds per chunk: the flag if given, else the most folds whose compiled epoch fits the
    memory budget (XLA's own memory analysis; halving from all folds, compiles are reused)."""
    if tcfg.fold_chunk > 0:
        return min(tcfg.fold_chunk, len(plans))
    if tcfg.strategy == "sequential" or len(plans) == 1:
        return 1
    if tcfg.memory_gib > 0:
        budget = tcfg.memory_gib * 2**30
    else:
        try:
            total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        except (ValueError, OSError):
            total = 16 * 2**30
        budget = 0.6 * total - engine.x_host.nbytes
    from sonnet_jax.train.folds import steps_per_epoch
    steps = max(steps_per_epoch(len(p.train_idx), tcfg.batch_size) for p in plans)
    k = len(plans)
    while k > 1:
        try:
            need = engine.epoch_memory_bytes(k, steps)
        except Exception:  # memory analysis is best effort on some backends
            return k
        if need <= budget:
            return k
        k = max(1, min(k // 2, int(k * budget / max(need, 1))))
    return 1


@dataclasses.dataclass
class _Setup:
    run: RunDir
    windows: Windows
    spec: FeatureSpec
    tcfg: TrainConfig
    mcfg: object
    plans: list
    resuming: bool
    summary: dict | None      # a finished run's summary.json (nothing left to do)


def _load(cache, preset: str, drop, exclude_sessions):
    from sonnet_jax.train.config import preset_drop
    manifest = json.loads((Path(cache) / "manifest.json").read_text()) if (Path(cache) / "manifest.json").exists() else None
    if manifest is None:
        load_windows(cache)  # raises the clear error
    spec = FeatureSpec.from_drop(preset_drop(preset, drop), fps=float(manifest["fps"]))
    return load_windows(cache, spec, exclude_sessions=tuple(exclude_sessions))


def _setup(cache, model, out, *, preset, gamma, lr, drop, seed, strategy, fold_chunk, criterion, val_split,
           max_epochs, patience, test_sessions, exclude_sessions, model_overrides, train_overrides, overwrite,
           batch_size=None, loaded=None) -> _Setup:
    """Configs, run directory (resume check) and fold plans of one run."""
    if model not in ALL_MODELS:
        raise ValueError(f"unknown model {model!r}; choose from {list(ALL_MODELS)}")
    windows, spec = loaded or _load(cache, preset, drop, exclude_sessions)
    explicit = dict(lr=lr, seed=seed, strategy=strategy, fold_chunk=fold_chunk, criterion=criterion,
                    val_split=val_split, max_epochs=max_epochs, patience=patience, batch_size=batch_size)
    tcfg = train_preset(preset, **{**(train_overrides or {}), **{k: v for k, v in explicit.items() if v is not None}})
    mcfg = None
    if model in NEURAL:
        from sonnet_jax.models.registry import model_preset
        mcfg = model_preset(model, preset, **({"gamma": gamma} if gamma is not None else {}),
                            **(model_overrides or {}))
    run = RunDir(Path(out))
    config = {"model": model, "preset": preset, "model_config": mcfg, "train_config": tcfg,
              "feature_spec": spec.to_dict(), "drop": sorted(drop), "cache": str(cache),
              "cache_key": windows.manifest["key"], "test_sessions": test_sessions,
              "exclude_sessions": sorted(exclude_sessions),
              "gamma": (mcfg.gamma if mcfg is not None else gamma), "versions": _versions()}
    resuming = run.prepare(config, overwrite)
    summary = None
    if resuming and (run.path / "summary.json").exists():
        summary = json.loads((run.path / "summary.json").read_text())
    plans = plan_folds(windows.session, seed=tcfg.seed, val_fraction=tcfg.val_fraction, val_split=tcfg.val_split,
                       test_sessions=test_sessions)
    return _Setup(run, windows, spec, tcfg, mcfg, plans, resuming, summary)


def run_loso(cache: str | os.PathLike, model: str, out: str | os.PathLike, *, preset: str = "quick",
             gamma: int | None = None, lr: float | None = None, drop: tuple[str, ...] = (),
             seed: int | None = None, strategy: str | None = None, fold_chunk: int | None = None,
             criterion: str | None = None, val_split: str | None = None, max_epochs: int | None = None,
             patience: int | None = None, test_sessions: list[str] | None = None, exclude_sessions=(),
             model_overrides: dict | None = None, train_overrides: dict | None = None, quiet: bool = False,
             overwrite: bool = False, batch_size: int | None = None) -> dict:
    """Train and evaluate `model` on every LOSO fold of a window cache; returns summary.json's content.

    ``model_overrides`` / ``train_overrides``: any other ModelConfig / TrainConfig fields."""
    su = _setup(cache, model, out, preset=preset, gamma=gamma, lr=lr, drop=drop, seed=seed, strategy=strategy,
                fold_chunk=fold_chunk, criterion=criterion, val_split=val_split, max_epochs=max_epochs,
                patience=patience, test_sessions=test_sessions, exclude_sessions=exclude_sessions,
                model_overrides=model_overrides, train_overrides=train_overrides, overwrite=overwrite,
                batch_size=batch_size)
    if su.summary is not None:
        return su.summary  # finished: nothing to do
    windows, spec, tcfg, plans, run = su.windows, su.spec, su.tcfg, su.plans, su.run
    timings = {}
    t_all = time.perf_counter()
    if model in BASELINES:
        per_fold, probs = _run_baseline(model, windows, spec, plans, tcfg, gamma if gamma is not None else 100)
        curves = []
        timings["train_seconds"] = time.perf_counter() - t_all
    else:
        per_fold, probs, curves, timings = _run_neural(model, su.mcfg, spec, tcfg, windows, plans, run, su.resuming,
                                                       quiet)
    timings["total_seconds"] = time.perf_counter() - t_all
    return _write_outputs(run, windows, plans, per_fold, probs, curves, timings)


def run_loso_grid(cache: str | os.PathLike, model: str, outs: list, grid: list[dict], *,
                  state_dir: str | os.PathLike, preset: str = "quick", quiet: bool = False,
                  overwrite: bool = False, **kw) -> list[dict]:
    """Several (gamma, lr) points of one neural model trained as ONE batched job: every (point, fold)
    pair is a slot of the same compiled program (the folded-gamma engine, see train/folded_gamma.py). Each
    point gets the run directory `run_loso` would write for it (same config.json, so either command
    resumes or skips the other's runs). ``grid``: [{"gamma": G or None, "lr": LR or None}, ...];
    ``kw``: the other `run_loso` keywords, shared by every point. ``state_dir`` holds the group's
    resume state (removed when the group completes). Returns each point's summary."""
    if model not in NEURAL:
        raise ValueError(f"grid batching trains a neural model; choose from {list(NEURAL)}")
    if len(outs) != len(grid):
        raise ValueError("one output directory per grid point is required")
    if kw.get("strategy") == "sequential":
        raise ValueError("grid batching needs the vmap strategy")
    allowed = dict(drop=(), seed=None, strategy=None, fold_chunk=None, criterion=None, val_split=None,
                   max_epochs=None, patience=None, test_sessions=None, exclude_sessions=(), model_overrides=None,
                   train_overrides=None, batch_size=None)
    unknown = sorted(set(kw) - set(allowed))
    if unknown:
        raise TypeError(f"run_loso_grid: unknown keyword(s) {unknown}")
    base = {**allowed, **kw}
    base["drop"], base["exclude_sessions"] = tuple(base["drop"] or ()), tuple(base["exclude_sessions"] or ())
    loaded = _load(cache, preset, base["drop"], base["exclude_sessions"])
    setups = [_setup(cache, model, o, preset=preset, gamma=g.get("gamma"), lr=g.get("lr"), overwrite=overwrite,
                     loaded=loaded, **base) for o, g in zip(outs, grid)]
    summaries: list = [su.summary for su in setups]
    todo = [i for i, su in enumerate(setups) if su.summary is None]
    if not todo:
        return summaries
    first = setups[todo[0]]
    for i in todo:  # only gamma and lr may differ between the points of one batched job
        a, b = setups[i], first
        if (dataclasses.replace(a.mcfg, gamma=0), a.tcfg.replace(lr=1.0)) != (dataclasses.replace(b.mcfg, gamma=0),
                                                                          b.tcfg.replace(lr=1.0)):
            raise ValueError("points of a batched grid may differ in gamma and lr only")
    hypers = [{"gamma": int(setups[i].mcfg.gamma), "lr": float(setups[i].tcfg.lr)} for i in todo]
    from sonnet_jax.train.scheduler import TASK_STRIDE, Progress, evaluate_folds, train_folds

    windows, spec, tcfg, plans = first.windows, first.spec, first.tcfg, first.plans
    engine = _make_engine(model, first.mcfg, spec, tcfg, windows, folded_bite=True)
    group = RunDir(Path(state_dir))
    group.path.mkdir(parents=True, exist_ok=True)
    names = [str(setups[i].run.path) for i in todo]
    gfile = group.path / "group.json"
    same_group = gfile.exists() and json.loads(gfile.read_text()).get("points") == names
    if not same_group:  # another set of points: an old group state does not apply
        shutil.rmtree(group.state, ignore_errors=True)
        _write_json(gfile, {"points": names, "hypers": hypers})
    done = {}
    for h, i in enumerate(todo):
        if setups[i].resuming:
            for fid, r in setups[i].run.load_done(plans).items():
                r.hyper, r.task_id = hypers[h], h * TASK_STRIDE + fid
                done[r.task_id] = r
    resume = group.load_state() if same_group else None
    n_slots = auto_fold_chunk(engine, plans * len(todo), tcfg)
    bar = _FoldBar(len(plans) * len(todo), len(done), f"{model} {len(todo)} points x {len(plans)} folds", quiet)

    def on_fold_done(res):
        setups[todo[res.task_id // TASK_STRIDE]].run.save_fold(res)
        bar.fold_done()

    prog = Progress(on_epoch=bar.on_epoch, on_fold_done=on_fold_done,
                    save_state=group.save_state if tcfg.checkpoint_every else None)
    t0 = time.perf_counter()
    results, curves = train_folds(engine, plans, n_slots=n_slots, progress=prog, resume=resume, done=done,
                                  hypers=hypers)
    t_train = time.perf_counter() - t0
    bar.close()
    for h, i in enumerate(todo):
        mine = [r for r in results if r.task_id // TASK_STRIDE == h]
        t1 = time.perf_counter()
        per_fold, probs = evaluate_folds(engine, mine, n_slots=n_slots)
        my_curves = [{k: v for k, v in c.items() if k != "task"} for c in curves if c["task"] // TASK_STRIDE == h]
        timings = {**_timings(engine, mine, n_slots, t_train, time.perf_counter() - t1),
                   "grid_batched_points": len(todo), "note": "train_seconds and compile_seconds: the whole batched grid"}
        timings["total_seconds"] = t_train + timings["evaluate_seconds"]
        summaries[i] = _write_outputs(setups[i].run, windows, plans, per_fold, probs, my_curves, timings)
        shutil.rmtree(setups[i].run.state, ignore_errors=True)
    shutil.rmtree(group.state, ignore_errors=True)
    gfile.unlink(missing_ok=True)
    return summaries


def _run_baseline(model, windows: Windows, spec, plans, tcfg, gamma):
    per_fold, probs = [], []
    if model != "always-feed":  # svm, logistic-sgd: one design, the loss differs (models/baselines.py)
        from sonnet_jax.models.baselines import LOSSES, svm_decision, svm_fit
    for p in plans:
        y = windows.label[p.test_idx].astype(np.int32)
        if model == "always-feed":
            score = np.ones(len(p.test_idx), np.float32)
        else:
            tr = np.sort(np.concatenate([p.train_idx, p.val_idx]))  # SGD's own early stopping splits off validation
            bite = windows.bite if spec.use_bite else np.zeros_like(windows.bite)
            clf = svm_fit(windows.x[tr], bite[tr], windows.label[tr], gamma=gamma, seed=tcfg.seed,
                          loss=LOSSES[model])
            score = svm_decision(clf, windows.x[p.test_idx], bite[p.test_idx])
        m = M.binary_metrics(y, (score > 0).astype(np.int32))
        per_fold.append({"session": p.test_session, **{n: float(m[n]) for n in M.METRIC_NAMES},
                         "n_train": len(p.train_idx), "n_val": len(p.val_idx), "n_test": len(p.test_idx)})
        probs.append(1.0 / (1.0 + np.exp(-np.clip(score, -50, 50))) if model != "always-feed" else score)
    return per_fold, probs


def _make_engine(model, mcfg, spec, tcfg, windows, *, folded_bite: bool = False):
    from sonnet_jax.models.registry import get_model
    from sonnet_jax.train.engine import Engine, uses_scaling
    bite = windows.bite if spec.use_bite else np.zeros_like(windows.bite)
    return Engine(get_model(model), mcfg, spec, tcfg, np.ascontiguousarray(windows.x), bite, windows.label,
                  scale=uses_scaling(model, tcfg), folded_bite=folded_bite)


class _FoldBar:
    """tqdm bar over finished folds (tasks) with the trainer's epoch state; silent when quiet."""

    def __init__(self, total: int, initial: int, desc: str, quiet: bool):
        from tqdm import tqdm
        self.bar = tqdm(total=total, desc=desc, unit="fold", initial=initial, dynamic_ncols=True, file=sys.stderr,
                        disable=quiet)

    def on_epoch(self, info):
        if not self.bar.disable:
            ep = [b["epoch"] for b in info["book"].values()]
            vl = min(info["val_loss"]) if info["val_loss"] else float("nan")
            self.bar.set_postfix_str(f"active {info['active']} pending {info['pending']} "
                                     f"epoch {min(ep) if ep else '-'}-{max(ep) if ep else '-'} best-val-loss {vl:.4f}")

    def fold_done(self):
        self.bar.update(1)

    def close(self):
        self.bar.close()


def _timings(engine, results, n_slots: int, t_train: float, t_eval: float) -> dict:
    return {"compile_seconds": engine.compile_seconds, "train_seconds": t_train, "evaluate_seconds": t_eval,
            "fold_chunk": n_slots, "strategy": engine.tcfg.strategy,
            "fold_epochs": int(sum(r.epochs_run for r in results)),
            "fold_windows_trained": int(sum(r.epochs_run * len(r.plan.train_idx) for r in results))}


def _run_neural(model, mcfg, spec, tcfg, windows, plans, run: RunDir, resuming: bool, quiet: bool):
    from sonnet_jax.train.scheduler import Progress, evaluate_folds, train_folds

    engine = _make_engine(model, mcfg, spec, tcfg, windows)
    done = run.load_done(plans) if resuming else {}
    resume = run.load_state() if resuming else None
    n_slots = auto_fold_chunk(engine, plans, tcfg)
    bar = _FoldBar(len(plans), len(done), f"{model} folds", quiet)

    def on_fold_done(res):
        run.save_fold(res)
        bar.fold_done()

    prog = Progress(on_epoch=bar.on_epoch, on_fold_done=on_fold_done,
                    save_state=run.save_state if tcfg.checkpoint_every else None)
    t0 = time.perf_counter()
    results, curves = train_folds(engine, plans, n_slots=n_slots, progress=prog, resume=resume, done=done)
    t_train = time.perf_counter() - t0
    bar.close()
    t0 = time.perf_counter()
    per_fold, probs = evaluate_folds(engine, results, n_slots=n_slots)
    t_eval = time.perf_counter() - t0
    shutil.rmtree(run.state, ignore_errors=True)
    return per_fold, probs, curves, _timings(engine, results, n_slots, t_train, t_eval)


def _write_outputs(run: RunDir, windows, plans, per_fold, probs, curves, timings) -> dict:
    _write_csv(run.path / "per_fold.csv", pd.DataFrame(per_fold))
    summary = M.aggregate(per_fold)
    _write_json(run.path / "summary.json", summary)
    if curves:
        _write_csv(run.path / "curves.csv", pd.DataFrame(curves))
    rows = []
    for p, pr in zip(plans, probs):
        rows.append(pd.DataFrame({"session": windows.session[p.test_idx], "diner": windows.diner[p.test_idx],
                                  "start_frame": windows.start_frame[p.test_idx],
                                  "label": windows.label[p.test_idx].astype(int), "probability": pr}))
    _write_csv(run.path / "predictions.csv", pd.concat(rows, ignore_index=True))
    _write_json(run.path / "timings.json", timings)
    return summary


def run_deploy(cache: str | os.PathLike, out: str | os.PathLike, *, model: str = "couplet-sonnet",
               preset: str = "quick", gamma: int | None = None, lr: float | None = None, drop: tuple[str, ...] = (),
               seed: int | None = None, max_epochs: int | None = None, patience: int | None = None,
               quiet: bool = False, overwrite: bool = False) -> dict:
    """The deployable model (paper: Couplet-SoNNET): train on a random 80 % of all windows,
    early-stop on the other 20 %, no test fold. Writes RUN/checkpoints/fold-all and deploy.json."""
    if model not in NEURAL:
        raise ValueError(f"train-deploy trains a neural model; choose from {list(NEURAL)}")
    from sonnet_jax.models.registry import model_preset
    from sonnet_jax.train.scheduler import Progress, train_folds

    from sonnet_jax.train.config import preset_drop
    w0, _ = load_windows(cache)
    spec = FeatureSpec.from_drop(preset_drop(preset, drop), fps=float(w0.manifest["fps"]))
    windows, spec = load_windows(cache, spec)
    tcfg = train_preset(preset, lr=lr, seed=seed, max_epochs=max_epochs, patience=patience, strategy="sequential")
    mcfg = model_preset(model, preset, **({"gamma": gamma} if gamma is not None else {}))
    run = RunDir(Path(out))
    config = {"mode": "deploy", "model": model, "preset": preset, "model_config": mcfg, "train_config": tcfg,
              "feature_spec": spec.to_dict(), "drop": sorted(drop), "cache": str(cache),
              "cache_key": windows.manifest["key"], "gamma": mcfg.gamma, "versions": _versions()}
    run.prepare(config, overwrite=True if overwrite else False)
    rng = np.random.default_rng([tcfg.seed, 0xDE9107])
    perm = rng.permutation(len(windows))
    n_val = max(1, int(round(tcfg.val_fraction * len(perm))))
    plan = FoldPlan(0, "all", np.sort(perm[n_val:]), np.sort(perm[:n_val]), np.zeros(0, np.int64))
    engine = _make_engine(model, mcfg, spec, tcfg, windows)
    t0 = time.perf_counter()
    (res,), curves = train_folds(engine, [plan], n_slots=1, progress=Progress(on_fold_done=run.save_fold))
    info = {"model": model, "best_epoch": res.best_epoch, "epochs_run": res.epochs_run,
            "best_val_loss": res.best_val_loss, "best_val_f1": res.best_val_f1, "n_train": len(plan.train_idx),
            "n_val": len(plan.val_idx), "train_seconds": time.perf_counter() - t0,
            "checkpoint": str(run.ckpt / "fold-all")}
    _write_csv(run.path / "curves.csv", pd.DataFrame(curves))
    _write_json(run.path / "deploy.json", info)
    return info
