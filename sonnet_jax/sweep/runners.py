"""Running a sweep: locally (grid-batched) or on Ray, resumable point by point.

SWEEP_DIR/
  sweep.json          {"format": "sonnet-jax-sweep/1", the resolved sweep, points in grid order}
  data/               synthetic sessions and the window cache (when the sweep builds them)
  points/NAME/        one run directory per grid point (sonnet_jax.train.runners) plus point.json
  points/NAME.lock    held (flock) while a process runs the point
  groups/ID/          the resume state of a batched group of points (removed when it completes)
  results.csv         one row per grid point and fold, rebuilt from the run directories

Grid batching (local backend, default on): the points of one neural model that differ only in
gamma and lr train as ONE job (train/runners.py run_loso_grid). Where the folding precondition does
not hold (sonnet_jax/train/folded_gamma.py: `foldable`, e.g. L2 on the bite layer) the points are
batched per gamma value over lr only, and the sweep says so. On Ray a neural point, or a batched group
of points, runs as tasks of (its points, a chunk of folds) (sonnet_jax/sweep/ray_loso.py), a
baseline point as one task.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

from tqdm import tqdm

from sonnet_jax.config import ConfigError
from sonnet_jax.io.atomic import write_bytes, write_json
from sonnet_jax.io.locks import FileLock
from sonnet_jax.io.outdir import check_output
from sonnet_jax.plan import plan_run
from sonnet_jax.presets import PRESET_NAMES
from sonnet_jax.sweep.config import Point, SweepConfig, canonical_json, expand_grid, load_sweep, sweep_from_dict
from sonnet_jax.sweep.data import prepare_data
from sonnet_jax.sweep.ray_loso import TASKS_DIR, ray_fold_runner, ray_init
from sonnet_jax.sweep.results import is_done, point_dir, write_results
from sonnet_jax.train.folded_gamma import foldable
from sonnet_jax.train.runners import NEURAL, grid_invariant, run_loso, run_loso_grid

SWEEP_FORMAT = "sonnet-jax-sweep/1"
RESULT_FILES = ("config.json", "per_fold.csv", "curves.csv", "predictions.csv", "timings.json", "summary.json")


def _write_point_json(out: Path, p: Point, preset: str) -> None:
    """point.json goes into the point's run directory once the run is finished (is_done needs both)."""
    write_json(point_dir(out, p) / "point.json", {"name": p.name, "params": p.params, "preset": preset})


def _run_point(cache: Path, out: Path, p: Point, preset: str, quiet: bool, remote=None) -> dict:
    run, exe = p.resolve(preset)
    summary = run_loso(cache, run, point_dir(out, p), exe, quiet=quiet, remote=remote(run, exe) if remote else None)
    _write_point_json(out, p, preset)
    return summary


def _ray_point(cache: str, out: str, params: dict, name: str, index: int, preset: str, hook=None) -> dict:
    """Ray task body: run one point (a batched-fold run_loso) and return its small result files, so the
    driver can write them into the sweep directory when the worker's filesystem is not shared.
    ``hook(name)`` runs first (tests use it to crash a worker)."""
    if hook is not None:
        hook(name)
    p = Point(name, params, index)
    _run_point(Path(cache), Path(out), p, preset, quiet=True)
    d = point_dir(Path(out), p)
    files = {f: (d / f).read_bytes() for f in RESULT_FILES if (d / f).exists()}
    files["point.json"] = (d / "point.json").read_bytes()
    return {"name": name, "host": socket.gethostname(), "files": files}


def _store_files(out: Path, p: Point, files: dict) -> None:
    d = point_dir(out, p)
    d.mkdir(parents=True, exist_ok=True)
    order = [f for f in files if f != "summary.json"] + (["summary.json"] if "summary.json" in files else [])
    for f in order:  # summary.json last: it marks the run finished
        target = d / f
        if target.exists() and target.read_bytes() == files[f]:
            continue
        write_bytes(target, files[f])


def _bar(total, initial, quiet, desc):
    """tqdm bar over grid points (a silent no-op bar when quiet)."""
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit="point",
        dynamic_ncols=True,
        file=sys.stderr,
        position=0,
        disable=quiet,
    )


def run_sweep(
    sweep: str | os.PathLike | SweepConfig,
    out: str | os.PathLike | None = None,
    *,
    preset: str | None = None,
    data: str | None = None,
    backend: str = "local",
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_point: float = 1.0,
    models: tuple[str, ...] = (),
    quiet: bool = False,
    wait_busy: bool = True,
    max_retries: int = 2,
    batch_grid: bool = True,
    ray_task_hook=None,
    dry_run: bool = False,
    nodes: int = 1,
    plan_steps: int = 3,
    connect_timeout: float | None = None,
) -> dict:
    """Run every grid point not yet done; returns {"out", "cache", "points", "ran", "skipped", "failed",
    "busy", "results"} (results: the DataFrame written to OUT/results.csv). ``ray_task_hook``: a
    picklable callable(point name) run first in each Ray task (tests). ``cpus_per_point``: a baseline
    point's Ray task; a neural point's fold-chunk tasks are sized by its exec.cpus_per_task
    (sonnet_jax/sweep/ray_loso.py). ``connect_timeout``: seconds connecting to ``address`` may take."""
    cfg = load_sweep(sweep) if not isinstance(sweep, SweepConfig) else sweep
    if preset is not None:
        if preset not in PRESET_NAMES:
            raise ConfigError(f"preset {preset!r} is not one of {list(PRESET_NAMES)}")
        cfg = (
            sweep_from_dict(cfg.raw, cfg.source, preset=preset)
            if cfg.raw
            else SweepConfig(**{**cfg.__dict__, "preset": preset})
        )
    if backend not in ("local", "ray"):
        raise ConfigError(f"backend must be 'local' or 'ray', got {backend!r}")
    out = Path(out if out is not None else Path("runs") / "sweeps" / f"{cfg.name}-{cfg.preset}").absolute()
    if check_output(out, "sweep", what="the sweep directory") == "new":
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "sweep.json", {"format": SWEEP_FORMAT, "name": cfg.name, "points": []})  # the marker first
    (out / "points").mkdir(parents=True, exist_ok=True)
    cache = prepare_data(cfg, out, data=data, quiet=quiet)
    manifest = json.loads((cache / "manifest.json").read_text())
    data_key = manifest["key"]
    if "fps" not in cfg.data:  # a given cache: the points run at its frame rate
        cfg = SweepConfig(**{**cfg.__dict__, "data": {**cfg.data, "fps": float(manifest["fps"])}})
    points = expand_grid(cfg, data_key, models=tuple(models))
    axes = cfg.axes
    write_json(
        out / "sweep.json",
        {
            "format": SWEEP_FORMAT,
            "name": cfg.name,
            "description": cfg.description,
            "source": cfg.source,
            "preset": cfg.preset,
            "data": cfg.data,
            "cache": str(cache),
            "data_key": data_key,
            "grid": cfg.grid,
            "options": cfg.options,
            "models": cfg.models,
            "select": {"criterion": cfg.criterion, "over": cfg.over, "metric": cfg.metric},
            "axes": axes,
            "variants": cfg.variants,
            "points": [{"name": p.name, "params": p.params, "variant": p.variant} for p in points],
        },
    )
    todo = [p for p in points if not is_done(out, p)]
    skipped = len(points) - len(todo)
    if dry_run:  # the plan of every group of points still to run (sonnet_jax/plan.py); nothing trains
        groups = grid_groups(todo, cfg.preset, quiet) if batch_grid else [[p] for p in todo]
        plans = []
        for grp in groups:
            run, exe = grp[0].resolve(cfg.preset)
            plans.append(plan_run(cache, run, exe, nodes=nodes, points=len(grp), steps=plan_steps))
        return {"out": out, "cache": cache, "points": points, "skipped": skipped, "plan": plans}
    bar = _bar(len(points), skipped, quiet, f"sweep {cfg.name} ({cfg.preset})")
    runner = _run_local if backend == "local" else _run_ray
    kw = dict(
        quiet=quiet,
        address=address,
        num_cpus=num_cpus,
        cpus_per_point=cpus_per_point,
        max_retries=max_retries,
        batch_grid=batch_grid,
        hook=ray_task_hook,
        connect_timeout=connect_timeout,
    )
    try:
        ran, failed, busy = runner(cfg, out, cache, todo, axes, bar, **kw)
        if busy and wait_busy:  # points another process holds: wait for them, or take them over if it dies
            while busy:
                time.sleep(1.0)
                rest = []
                for p in busy:
                    if is_done(out, p):
                        bar.update(1)
                    elif FileLock(out / "points" / f"{p.name}.lock").is_stale():
                        r, f, b = runner(cfg, out, cache, [p], axes, bar, **kw)
                        ran += r
                        failed += f
                        rest += b
                    else:
                        rest.append(p)
                busy = rest
    finally:
        bar.close()
    df = write_results(out, points, axes)
    return {
        "out": out,
        "cache": cache,
        "points": points,
        "ran": ran,
        "skipped": skipped,
        "failed": failed,
        "busy": [p.name for p in busy],
        "results": df,
    }


def _claim(out: Path, p: Point, bar, busy: list):
    """The point's lock when this process should run it; None when it is done or another process has it."""
    if is_done(out, p):
        bar.update(1)
        return None
    lock = FileLock(out / "points" / f"{p.name}.lock")
    if not lock.try_acquire():
        busy.append(p)
        return None
    return lock


def grid_groups(points: list[Point], preset: str, quiet: bool = True) -> list[list[Point]]:
    """Points that may train as one batched job: same neural model, every setting but gamma and lr
    equal, the vmap strategy; and, where the folding precondition fails, the same gamma too (the
    sweep says so once per group). Order: first appearance; singletons stay alone."""
    groups: dict[str, list[Point]] = {}
    warned = set()
    for p in points:
        run, exe = p.resolve(preset)
        if p.model not in NEURAL or exe.strategy == "sequential":
            groups[f"single:{p.name}"] = [p]
            continue
        key = canonical_json({"run": grid_invariant(run), "exec": exe.__dict__})
        why = foldable(run)
        if why is not None:
            if key not in warned and not quiet:
                print(
                    f"[sweep] {p.model}: gamma points train one job per gamma (literal layout): {why}", file=sys.stderr
                )
            warned.add(key)
            key += f"|gamma={run.model.gamma}"
        groups.setdefault(key, []).append(p)
    return list(groups.values())


def _run_group(cache: Path, out: Path, group: list[Point], preset: str, quiet: bool, remote=None) -> None:
    resolved = [p.resolve(preset) for p in group]
    rem = remote(*resolved[0]) if remote else None
    gid = hashlib.sha1(",".join(sorted(p.name for p in group)).encode()).hexdigest()[:12]
    run_loso_grid(
        cache,
        [r for r, _ in resolved],
        [point_dir(out, p) for p in group],
        resolved[0][1],
        state_dir=Path(out) / "groups" / gid,
        quiet=quiet,
        remote=rem,
    )
    for p in group:
        _write_point_json(out, p, preset)


def _run_local(cfg, out, cache, todo, axes, bar, *, quiet, batch_grid=True, **_):
    ran, failed, busy = [], [], []
    all_points = expand_grid_from_disk(out)
    groups = grid_groups(todo, cfg.preset, quiet) if batch_grid else [[p] for p in todo]
    for grp in groups:
        locks, mine = _claim_group(out, grp, bar, busy)
        try:
            for p in [q for q in mine if is_done(out, q)]:  # finished by another process meanwhile
                mine.remove(p)
                bar.update(1)
            if not mine:
                continue
            label = mine[0].name if len(mine) == 1 else f"{len(mine)} points of {mine[0].model} batched"
            bar.set_postfix_str(label)
            t0 = time.perf_counter()
            try:
                if len(mine) == 1:
                    _run_point(cache, out, mine[0], cfg.preset, quiet)
                else:
                    _run_group(cache, out, mine, cfg.preset, quiet)
                ran += [p.name for p in mine]
            except Exception as e:  # one bad point or group does not stop the sweep
                for p in mine:
                    failed.append({"point": p.name, "error": f"{type(e).__name__}: {e}"})
                print(f"[sweep] {label} failed: {type(e).__name__}: {e}", file=sys.stderr)
            if not quiet:
                print(f"[sweep] {label}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
            for _ in mine:
                bar.update(1)
        finally:
            for lock in locks:
                lock.release()
        write_results(out, all_points or todo, axes)
    return ran, failed, busy


def expand_grid_from_disk(out: Path) -> list[Point]:
    """The points of OUT/sweep.json, in grid order."""
    try:
        s = json.loads((Path(out) / "sweep.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []
    return [Point(q["name"], q["params"], i, q.get("variant", "")) for i, q in enumerate(s["points"])]


def _claim_group(out, grp, bar, busy) -> tuple[list, list]:
    """The locks and points of `grp` that this process claimed (the others are busy elsewhere)."""
    locks, mine = [], []
    for p in grp:
        lock = _claim(out, p, bar, busy)
        if lock is not None:
            locks.append(lock)
            mine.append(p)
    return locks, mine


def _run_ray(
    cfg,
    out,
    cache,
    todo,
    axes,
    bar,
    *,
    quiet,
    address,
    num_cpus,
    cpus_per_point,
    max_retries,
    hook=None,
    batch_grid=True,
    connect_timeout=None,
    **_,
):
    """Neural points as (grid points, fold chunk) tasks, baselines as one task per point."""
    import ray

    started = ray_init(address, num_cpus, quiet, connect_timeout)
    all_points = expand_grid_from_disk(out)
    ran, failed, busy, locks, pending = [], [], [], {}, {}
    task = ray.remote(num_cpus=cpus_per_point, max_retries=max_retries, retry_exceptions=True)(_ray_point)
    neural = [p for p in todo if p.model in NEURAL]
    todo = [p for p in todo if p.model not in NEURAL]  # baselines: one task a point
    threads = _ray_neural_groups(
        cfg, out, cache, neural, bar, busy, ran, failed, cpus_per_point, max_retries, quiet, batch_grid
    )
    try:
        for p in todo:
            lock = _claim(out, p, bar, busy)
            if lock is None:
                continue
            locks[p.name] = lock
            ref = task.remote(str(cache), str(out), p.params, p.name, p.index, cfg.preset, hook)
            pending[ref] = p
        while pending:
            bar.set_postfix_str(f"{len(pending)} running on Ray")
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            p = pending.pop(ref)
            try:
                res = ray.get(ref)
                _store_files(out, p, res["files"])
                ran.append(p.name)
            except Exception as e:
                failed.append({"point": p.name, "error": f"{type(e).__name__}: {e}"})
                print(f"[sweep] point {p.name} failed on Ray after {max_retries} retries: {e}", file=sys.stderr)
            finally:
                locks.pop(p.name).release()
            bar.update(1)
            write_results(out, all_points or todo, axes)
        for th in threads:
            th.join()
        write_results(out, all_points or todo, axes)
    finally:
        for th in threads:
            th.join()
        for lock in locks.values():
            lock.release()
        if started:
            ray.shutdown()
    return ran, failed, busy


def _ray_neural_groups(cfg, out, cache, points, bar, busy, ran, failed, cpus, max_retries, quiet, batch_grid=True):
    """Neural points on Ray as tasks of (grid points, fold chunk) (sonnet_jax/sweep/ray_loso.py): each group
    of points the local backend would batch is driven by a thread of this process, which submits its
    fold-chunk tasks, saves the results into the points' run directories and evaluates them; the
    threads' tasks share the cluster. Returns the started threads (the caller joins them)."""

    def remote(run, exe):  # tasks sized by the point's exec.cpus_per_task and memory estimate
        return ray_fold_runner(cache, run, exe, max_retries=max_retries, quiet=True, record_dir=out / TASKS_DIR)

    def drive(grp, locks):
        label = grp[0].name if len(grp) == 1 else f"{len(grp)} points of {grp[0].model} batched"
        try:
            if len(grp) == 1:
                _run_point(cache, out, grp[0], cfg.preset, True, remote=remote)
            else:
                _run_group(cache, out, grp, cfg.preset, True, remote=remote)
            ran.extend(p.name for p in grp)
        except Exception as e:  # noqa: BLE001 - one bad group does not stop the sweep
            failed.extend({"point": p.name, "error": f"{type(e).__name__}: {e}"} for p in grp)
            print(f"[sweep] {label} failed on Ray: {type(e).__name__}: {e}", file=sys.stderr)
        finally:
            for lock in locks:
                lock.release()
            bar.update(len(grp))

    threads = []
    for grp in grid_groups(points, cfg.preset, quiet) if batch_grid else [[p] for p in points]:
        locks, mine = _claim_group(out, grp, bar, busy)
        if mine:
            th = threading.Thread(target=drive, args=(mine, locks), daemon=True)
            th.start()
            threads.append(th)
    return threads
