"""Runs: one RunConfig over every LOSO fold (`run_loso`), a gamma x lr grid of one model as one
batched job (`run_loso_grid`), and the deployable model (`run_deploy`). Each writes a run
directory (sonnet_jax/train/rundir.py) under the output-directory policy and its lock."""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
import pandas as pd

from sonnet_jax.config import BASELINE_MODELS, NEURAL_MODELS, ConfigError, ExecConfig, RunConfig, run_key
from sonnet_jax.data.cache import Windows, load_windows
from sonnet_jax.eval import metrics as M
from sonnet_jax.io.atomic import write_csv, write_json
from sonnet_jax.io.outdir import LockedOutput
from sonnet_jax.io.tensorboard import RunEvents
from sonnet_jax.models import baselines
from sonnet_jax.models.registry import get_model
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train.engine import Engine, evaluate_folds
from sonnet_jax.train.folddata import load_fold_data
from sonnet_jax.train.folded_gamma import foldable
from sonnet_jax.train.folds import FoldPlan, GridPoint, plan_folds
from sonnet_jax.train.memory import auto_fold_chunk
from sonnet_jax.train.progress import FoldBar
from sonnet_jax.train.rundir import RunDir
from sonnet_jax.train.scheduler import Progress, train_folds
from sonnet_jax.train.slots import check_resume

NEURAL, BASELINES = NEURAL_MODELS, BASELINE_MODELS
ALL_MODELS = NEURAL + BASELINES


# ---------------------------------------------------------------------------------------------------
# data and run directories
# ---------------------------------------------------------------------------------------------------
def load_run_data(cache: str | os.PathLike, run: RunConfig) -> tuple[Windows, FeatureSpec]:
    """The windows and feature spec a run sees: its dropped groups and excluded sessions (and the
    sessions without speaking status when speaking is used). The cache must be at run.data.fps."""
    w0, _ = load_windows(cache)
    fps = float(w0.manifest["fps"])
    if abs(fps - run.data.fps) > 1e-9:
        raise ConfigError(
            f"{cache}: the window cache is at {fps:g} fps, the run's data.fps is {run.data.fps:g}; "
            f"pass --set data.fps={fps:g} or build a cache with `sonnet-jax windows --fps "
            f"{run.data.fps:g}`"
        )
    spec = FeatureSpec.from_drop(run.data.drop, fps=fps)
    return load_windows(cache, spec, exclude_sessions=run.data.exclude_sessions)


def _meta(cache, windows: Windows, spec: FeatureSpec, mode: str) -> dict:
    return {"mode": mode, "cache": str(cache), "cache_key": windows.manifest["key"], "feature_spec": spec.to_dict()}


def fold_plans(windows: Windows, run: RunConfig) -> list[FoldPlan]:
    t = run.train
    return plan_folds(
        windows.session,
        seed=t.seed,
        val_fraction=t.val_fraction,
        val_split=t.val_split,
        test_sessions=list(run.data.test_sessions) or None,
        validation=t.validation if run.model.name in NEURAL else "split",  # a baseline trains on train + val
        label=windows.label,
        reference_val_order=t.checkpoint_f1 == "batch-mean",  # the reference TCN's class-sorted batches
    )


def _summary_if_done(rd: RunDir) -> dict | None:
    p = rd.path / "summary.json"
    return json.loads(p.read_text()) if p.exists() else None


# ---------------------------------------------------------------------------------------------------
# one run
# ---------------------------------------------------------------------------------------------------
def run_loso(
    cache: str | os.PathLike,
    run: RunConfig,
    out: str | os.PathLike,
    exe: ExecConfig = ExecConfig(),
    *,
    quiet: bool = False,
    overwrite: bool = False,
    remote=None,
) -> dict:
    """Train and evaluate `run` on every LOSO fold of a window cache; returns summary.json's content.
    Resumes a killed run of the same RunConfig in `out`; a finished one returns at once.

    ``remote(plans, n_slots, save)``: trains the folds not yet done elsewhere (e.g. Ray tasks of
    :func:`train_fold_chunk`, sonnet_jax/sweep/ray_loso.py) and hands each FoldResult to ``save`` as it
    arrives (saved into the run directory: a killed driver resumes from them); evaluation and every
    result file are then the local run's own."""
    with LockedOutput(out, "run"):
        windows, spec = load_run_data(cache, run)
        rd = RunDir(out)
        resuming = rd.prepare(run, exe, _meta(cache, windows, spec, "loso"), overwrite)
        if resuming and (summary := _summary_if_done(rd)) is not None:
            return summary
        plans = fold_plans(windows, run)
        rd.write_splits(windows, plans)
        t_all = time.perf_counter()
        if run.model.name in BASELINES:
            per_fold, probs = run_baseline(run, windows, spec, plans)
            curves, timings = [], {"train_seconds": time.perf_counter() - t_all}
            events = RunEvents({0: rd.path}, quiet)
            events.restart([])
            events.test_metrics(per_fold, M.METRIC_NAMES)
        else:
            per_fold, probs, curves, timings = _run_neural(run, exe, spec, windows, plans, rd, resuming, quiet, remote)
        timings["total_seconds"] = time.perf_counter() - t_all
        return _write_outputs(rd, windows, plans, per_fold, probs, curves, timings)


def run_baseline(run: RunConfig, windows: Windows, spec, plans):
    name, gamma = run.model.name, run.model.gamma
    per_fold, probs = [], []
    for p in plans:
        y = windows.label[p.test_idx].astype(np.int32)
        if name == "always-feed":
            score = np.ones(len(p.test_idx), np.float32)
        else:
            tr = np.sort(np.concatenate([p.train_idx, p.val_idx]))  # SGD's own early stopping splits off validation
            bite = windows.bite if spec.use_bite else np.zeros_like(windows.bite)
            clf = baselines.svm_fit(
                windows.x,
                bite,
                windows.label,
                index=tr,
                gamma=gamma,
                alpha=run.model.svm_alpha,
                seed=run.train.seed,
                loss=baselines.LOSSES[name],
                **baselines.linear_options(run),
            )
            score = baselines.svm_decision(clf, windows.x[p.test_idx], bite[p.test_idx])
        m = M.binary_metrics(y, (score > 0).astype(np.int32))
        per_fold.append(
            {
                "session": p.test_session,
                **{n: float(m[n]) for n in M.METRIC_NAMES},
                "n_train": len(p.train_idx),
                "n_val": len(p.val_idx),
                "n_test": len(p.test_idx),
            }
        )
        probs.append(score if name == "always-feed" else 1.0 / (1.0 + np.exp(-np.clip(score, -50, 50))))
    return per_fold, probs


def make_engine(run: RunConfig, exe: ExecConfig, spec, windows, plans=(), *, folded_bite: bool = False) -> Engine:
    """The run's Engine on the windows, with the scalers of ``plans``' folds (each on its training
    windows; a fold not in ``plans`` is fitted when it starts)."""
    data = load_fold_data(windows, spec, run, plans)
    return Engine(get_model(run.model.name), run, spec, exe=exe, folded_bite=folded_bite, data=data)


def _timings(engine, results, n_slots: int, t_train: float, t_eval: float) -> dict:
    """``fold_chunk``: the most slots a training epoch ran with (this process; the chunk when it
    trained nothing)."""
    return {
        "compile_seconds": engine.compile_seconds,
        "train_seconds": t_train,
        "evaluate_seconds": t_eval,
        "fold_chunk": n_slots,
        "strategy": engine.exe.strategy,
        "fold_epochs": int(sum(r.epochs_run for r in results)),
        "fold_windows_trained": int(sum(r.epochs_run * len(r.plan.train_idx) for r in results)),
    }


def _run_neural(run, exe, spec, windows, plans, rd: RunDir, resuming: bool, quiet: bool, remote=None):
    done = rd.load_done(plans) if resuming else {}
    local = [p for p in plans if (0, p.fold_id) not in done] if remote is None else []  # the folds trained here
    engine = make_engine(run, exe, spec, windows, local)
    resume = rd.load_state(check=lambda s: check_resume(engine, plans, s)) if resuming else None
    n_slots = auto_fold_chunk(engine, len(plans), max(len(p.train_idx) for p in plans), exe)
    if remote is not None:  # train elsewhere, fold chunk by fold chunk; each result saved as it comes
        t0 = time.perf_counter()
        remote([p for p in plans if (0, p.fold_id) not in done], n_slots, rd.save_fold, engine=engine)
        rd.clear_state()  # a local partial state does not apply to folds trained elsewhere
        done, resume = rd.load_done(plans), None
        t_remote = time.perf_counter() - t0
    bar = FoldBar(len(plans), len(done), f"{run.model.name} folds", quiet, run.train)

    def on_fold_done(res):
        rd.save_fold(res)
        bar.fold_done()

    events = RunEvents({0: rd.path}, quiet)
    prog = Progress(bar.on_epoch, on_fold_done, rd.save_state, events.on_curves)
    t0 = time.perf_counter()
    stats = {}
    try:
        results, curves = train_folds(
            engine, plans, n_slots=n_slots, progress=prog, resume=resume, done=done, stats=stats
        )
    finally:
        bar.close()
    t_train = time.perf_counter() - t0 + (t_remote if remote is not None else 0.0)
    t0 = time.perf_counter()
    per_fold, probs = evaluate_folds(engine, results, n_slots=n_slots)
    t_eval = time.perf_counter() - t0
    events.test_metrics(per_fold, M.METRIC_NAMES)
    return per_fold, probs, curves, _timings(engine, results, stats.get("slots") or n_slots, t_train, t_eval)


def train_fold_chunk(
    cache: str | os.PathLike, run: RunConfig, exe: ExecConfig, fold_ids, points=None, folded: bool = False
) -> list:
    """One chunk of a LOSO run's folds trained as the local run trains them (one fold-batched job,
    every fold of the chunk in a slot; with ``points``, every (point, fold) pair of a batched grid as in
    run_loso_grid); returns their FoldResults (host numpy). A Ray task's body."""
    windows, spec = load_run_data(cache, run)
    want = {int(f) for f in fold_ids}
    plans = [p for p in fold_plans(windows, run) if p.fold_id in want]
    if len(plans) != len(want):
        raise ValueError(f"{cache}: folds {sorted(want - {p.fold_id for p in plans})} are not in this cache's plan")
    engine = make_engine(run, exe, spec, windows, plans, folded_bite=folded)
    results, _ = train_folds(engine, plans, n_slots=len(plans) * len(points or [0]), points=points)
    return results


def _write_outputs(rd: RunDir, windows, plans, per_fold, probs, curves, timings) -> dict:
    """Every result file, summary.json last (it marks the run finished); then the resume state goes."""
    write_csv(rd.path / "per_fold.csv", pd.DataFrame(per_fold))
    if curves:
        write_csv(rd.path / "curves.csv", pd.DataFrame(curves))
    rows = []
    for p, pr in zip(plans, probs):
        rows.append(
            pd.DataFrame(
                {
                    "session": windows.session[p.test_idx],
                    "diner": windows.diner[p.test_idx],
                    "start_frame": windows.start_frame[p.test_idx],
                    "label": windows.label[p.test_idx].astype(int),
                    "probability": pr,
                }
            )
        )
    write_csv(rd.path / "predictions.csv", pd.concat(rows, ignore_index=True))
    write_json(rd.path / "timings.json", timings)
    summary = M.aggregate(per_fold)
    write_json(rd.path / "summary.json", summary)
    rd.clear_state()
    return summary


# ---------------------------------------------------------------------------------------------------
# a gamma x lr grid as one job
# ---------------------------------------------------------------------------------------------------
GRID_FIELDS = (("model", "gamma"), ("train", "lr"))


def grid_invariant(run: RunConfig) -> dict:
    """`run` as a dict without the fields a batched grid may vary (model.gamma, train.lr): the points
    of one batched grid have equal invariants."""
    d = run.to_dict()
    for section, name in GRID_FIELDS:
        d[section] = {k: v for k, v in d[section].items() if k != name}
    return d


def run_loso_grid(
    cache: str | os.PathLike,
    runs: list[RunConfig],
    outs: list,
    exe: ExecConfig = ExecConfig(),
    *,
    state_dir: str | os.PathLike,
    quiet: bool = False,
    overwrite: bool = False,
    remote=None,
) -> list[dict]:
    """Several (gamma, lr) points of one neural model trained as ONE batched job: every (point, fold)
    pair is a slot of the same compiled program. gamma differences need the folding precondition
    (sonnet_jax/train/folded_gamma.py: `foldable`); without it only lr may differ. Each point gets
    the run directory `run_loso` would write for it (same config.json, so either command resumes or
    skips the other's runs). ``state_dir`` holds the group's resume state (removed when the group
    completes). ``remote(plans, folds_per_task, save, points=, folded=)``: as run_loso's, every point
    of the group in each task (sonnet_jax/sweep/ray_loso.py). Returns each point's summary."""
    if not runs or len(outs) != len(runs):
        raise ValueError("one output directory per grid point is required")
    if any(r.model.name not in NEURAL for r in runs):
        raise ValueError(f"grid batching trains a neural model; choose from {list(NEURAL)}")
    if exe.strategy == "sequential":
        raise ValueError("grid batching needs the vmap strategy")
    if any(grid_invariant(r) != grid_invariant(runs[0]) for r in runs):
        raise ValueError("points of a batched grid may differ in model.gamma and train.lr only")
    gammas = {r.model.gamma for r in runs}
    folded = len(gammas) > 1
    if folded and (why := foldable(runs[0])) is not None:
        raise ValueError(f"a batched grid over gamma needs the folding precondition: {why}")
    locks = [LockedOutput(o, "run") for o in outs]
    for lk in locks:
        lk.__enter__()
    try:
        windows, spec = load_run_data(cache, runs[0])
        meta = _meta(cache, windows, spec, "loso")
        rds = [RunDir(o) for o in outs]
        resuming = [rd.prepare(r, exe, meta, overwrite) for rd, r in zip(rds, runs)]
        summaries = [(_summary_if_done(rd) if res else None) for rd, res in zip(rds, resuming)]
        todo = [i for i, s in enumerate(summaries) if s is None]
        if not todo:
            return summaries
        base = runs[todo[0]]
        points = [GridPoint.of(runs[i]) for i in todo]
        plans = fold_plans(windows, base)
        for rd in rds:
            rd.write_splits(windows, plans)
        engine = make_engine(base, exe, spec, windows, plans if remote is None else [], folded_bite=folded)
        group = RunDir(state_dir)
        group.path.mkdir(parents=True, exist_ok=True)
        names = [run_key(runs[i]) for i in todo]
        gfile = group.path / "group.json"
        same_group = gfile.exists() and json.loads(gfile.read_text()).get("points") == names
        if not same_group:  # another set of points: an old group state does not apply
            group.clear_state()
            write_json(gfile, {"points": names, "hypers": [p._asdict() for p in points]})

        def load_done():
            done = {}
            for h, i in enumerate(todo):
                if resuming[i] or remote is not None:
                    for (_, fid), r in rds[i].load_done(plans, point=h).items():
                        r.hyper = points[h]
                        done[(h, fid)] = r
            return done

        done = load_done()
        resume = group.load_state(check=lambda s: check_resume(engine, plans, s, len(todo))) if same_group else None
        n_slots = auto_fold_chunk(engine, len(plans) * len(todo), max(len(p.train_idx) for p in plans), exe)
        if remote is not None:  # every point of the group x a chunk of folds, one remote task each

            def save(res):
                if (res.point, res.plan.fold_id) not in done:
                    rds[todo[res.point]].save_fold(res)

            todo_plans = [p for p in plans if any((h, p.fold_id) not in done for h in range(len(todo)))]
            remote(
                todo_plans, max(1, n_slots // len(todo)), save, points=points, folded=folded, run_=base, engine=engine
            )
            group.clear_state()
            done, resume = load_done(), None
        bar = FoldBar(
            len(plans) * len(todo),
            len(done),
            f"{base.model.name} {len(todo)} points x {len(plans)} folds",
            quiet,
            base.train,
        )

        def on_fold_done(res):
            rds[todo[res.point]].save_fold(res)
            bar.fold_done()

        events = RunEvents({h: rds[i].path for h, i in enumerate(todo)}, quiet)
        prog = Progress(bar.on_epoch, on_fold_done, group.save_state, events.on_curves)
        t0 = time.perf_counter()
        stats = {}
        try:
            results, curves = train_folds(
                engine, plans, n_slots=n_slots, progress=prog, resume=resume, done=done, points=points, stats=stats
            )
        finally:
            bar.close()
        t_train = time.perf_counter() - t0
        for h, i in enumerate(todo):
            mine = [r for r in results if r.point == h]
            t1 = time.perf_counter()
            per_fold, probs = evaluate_folds(engine, mine, n_slots=n_slots)
            events.test_metrics(per_fold, M.METRIC_NAMES, point=h)
            my_curves = [{k: v for k, v in c.items() if k != "point"} for c in curves if c.get("point", 0) == h]
            timings = {
                **_timings(engine, mine, stats.get("slots") or n_slots, t_train, time.perf_counter() - t1),
                "grid_batched_points": len(todo),
                "note": "train_seconds and compile_seconds: the whole batched grid",
            }
            timings["total_seconds"] = t_train + timings["evaluate_seconds"]
            summaries[i] = _write_outputs(rds[i], windows, plans, per_fold, probs, my_curves, timings)
        group.clear_state()
        gfile.unlink(missing_ok=True)
        return summaries
    finally:
        for lk in locks:
            lk.__exit__(None, None, None)


# ---------------------------------------------------------------------------------------------------
# the deployable model
# ---------------------------------------------------------------------------------------------------
def run_deploy(
    cache: str | os.PathLike,
    run: RunConfig,
    out: str | os.PathLike,
    exe: ExecConfig = ExecConfig(),
    *,
    quiet: bool = False,
    overwrite: bool = False,
) -> dict:
    """The deployable model (paper: Couplet-SoNNET): train on a random share (1 - train.val_fraction)
    of all windows, early-stop on the rest, no test fold. Writes RUN/checkpoints/fold-all and
    deploy.json."""
    if run.model.name not in NEURAL:
        raise ValueError(f"train-deploy trains a neural model; choose from {list(NEURAL)}")
    if run.train.validation == "test-session":
        raise ConfigError("train.validation=test-session: train-deploy has no test session; use 'split'")
    exe = dataclasses.replace(exe, strategy="sequential")
    with LockedOutput(out, "run"):
        windows, spec = load_run_data(cache, run)
        rd = RunDir(out)
        rd.prepare(run, exe, _meta(cache, windows, spec, "deploy"), overwrite)  # trains afresh either way
        rng = np.random.default_rng([run.train.seed, 0xDE9107])
        perm = rng.permutation(len(windows))
        n_val = max(1, int(round(run.train.val_fraction * len(perm))))
        plan = FoldPlan(0, "all", np.sort(perm[n_val:]), np.sort(perm[:n_val]), np.zeros(0, np.int64))
        rd.write_splits(windows, [plan])
        engine = make_engine(run, exe, spec, windows, [plan])
        t0 = time.perf_counter()
        events = RunEvents({0: rd.path}, quiet)
        prog = Progress(on_fold_done=rd.save_fold, on_curves=events.on_curves)
        (res,), curves = train_folds(engine, [plan], n_slots=1, progress=prog)
        info = {
            "model": run.model.name,
            "best_epoch": res.best_epoch,
            "epochs_run": res.epochs_run,
            "best_val_loss": res.best_val_loss,
            "best_val_f1": res.best_val_f1,
            "n_train": len(plan.train_idx),
            "n_val": len(plan.val_idx),
            "train_seconds": time.perf_counter() - t0,
            "checkpoint": str(rd.ckpt / "fold-all"),
        }
        write_csv(rd.path / "curves.csv", pd.DataFrame(curves))
        write_json(rd.path / "deploy.json", info)
        return info
