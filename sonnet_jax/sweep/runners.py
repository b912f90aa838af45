"""Running a sweep: locally (grid-batched) or on Ray, resumable point by point."""
from __future__ import annotations

import hashlib
import json
import os
import socket
import sys
import time
from pathlib import Path


from sonnet_jax.train.config import PRESETS
from sonnet_jax.io.locks import FileLock
from sonnet_jax.sweep.config import Point, SweepConfig, _canon, expand_grid, load_sweep, sweep_from_dict
from sonnet_jax.sweep.data import prepare_data
from sonnet_jax.sweep.results import _write_json, is_done, point_dir, write_results

FAULT_ENV = "SONNET_JAX_SWEEP_FAULT"  # testing: a directory; a Ray attempt crashes its worker unless
                                       # DIR/NAME.crashed exists (it writes it first: one crash per point)


def _run_point(cache: Path, out: Path, p: Point, preset: str, quiet: bool) -> dict:
    from sonnet_jax.train.runners import run_loso
    d = point_dir(out, p)
    d.mkdir(parents=True, exist_ok=True)
    _write_json(d / "point.json", {"name": p.name, "params": p.params, "preset": preset})
    try:
        return run_loso(cache, p.params["model"], d, preset=preset, quiet=quiet, **p.run_kwargs())
    except SystemExit as e:  # RunDir.prepare refuses a run dir of another configuration
        raise RuntimeError(f"point {p.name}: {e}") from None


RESULT_FILES = ("config.json", "per_fold.csv", "summary.json", "curves.csv", "predictions.csv", "timings.json")


def _ray_point(cache: str, out: str, params: dict, name: str, index: int, preset: str) -> dict:
    """Ray task body: run one point (a batched-fold run_loso) and return its small result files, so the
    driver can write them into the sweep directory when the worker's filesystem is not shared."""
    fault = os.environ.get(FAULT_ENV)
    if fault:
        marker = Path(fault) / f"{name}.crashed"
        if not marker.exists():
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(str(os.getpid()))
            os._exit(1)  # a crashed worker: Ray retries the task
    p = Point(name, params, index)
    _run_point(Path(cache), Path(out), p, preset, quiet=True)
    d = point_dir(Path(out), p)
    files = {f: (d / f).read_bytes() for f in RESULT_FILES if (d / f).exists()}
    files["point.json"] = (d / "point.json").read_bytes()
    return {"name": name, "host": socket.gethostname(), "files": files}


def _store_files(out: Path, p: Point, files: dict) -> None:
    d = point_dir(out, p)
    d.mkdir(parents=True, exist_ok=True)
    # timings.json last: it marks the run finished
    for f in sorted(files, key=lambda f: (f == "timings.json", f)):
        target = d / f
        if target.exists() and target.read_bytes() == files[f]:
            continue
        tmp = target.with_name(f".{f}.{os.getpid()}.tmp")
        tmp.write_bytes(files[f])
        os.replace(tmp, target)


def _bar(total, initial, quiet, desc):
    """tqdm bar over grid points (a silent no-op bar when quiet)."""
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit="point", dynamic_ncols=True, file=sys.stderr,
                position=0, disable=quiet)


def run_sweep(sweep: str | os.PathLike | SweepConfig, out: str | os.PathLike | None = None, *,
              preset: str | None = None, data: str | None = None, backend: str = "local",
              address: str | None = None, num_cpus: int | None = None, cpus_per_point: float = 1.0,
              models: tuple[str, ...] = (), quiet: bool = False, wait_busy: bool = True,
              max_retries: int = 2, batch_grid: bool = True) -> dict:
    """Run every grid point not yet done; returns {"out", "cache", "points", "ran", "skipped", "failed",
    "busy", "results"} (results: the DataFrame written to OUT/results.csv)."""
    cfg = load_sweep(sweep) if not isinstance(sweep, SweepConfig) else sweep
    if preset is not None:
        if preset not in PRESETS:
            raise ValueError(f"preset {preset!r} is not one of {list(PRESETS)}")
        cfg = (sweep_from_dict(cfg.raw, cfg.source, preset=preset) if cfg.raw
               else SweepConfig(**{**cfg.__dict__, "preset": preset}))
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    out = Path(out if out is not None else Path("runs") / "sweeps" / f"{cfg.name}-{cfg.preset}").absolute()
    out.mkdir(parents=True, exist_ok=True)
    (out / "points").mkdir(exist_ok=True)
    cache = prepare_data(cfg, out, data=data, quiet=quiet)
    data_key = json.loads((cache / "manifest.json").read_text())["key"]
    points = expand_grid(cfg, data_key, models=tuple(models))
    axes = cfg.axes
    _write_json(out / "sweep.json", {
        "name": cfg.name, "description": cfg.description, "source": cfg.source, "preset": cfg.preset,
        "data": cfg.data, "cache": str(cache), "data_key": data_key, "grid": cfg.grid, "options": cfg.options,
        "models": cfg.models, "select": {"criterion": cfg.criterion, "over": cfg.over, "metric": cfg.metric},
        "axes": axes, "points": [{"name": p.name, "params": p.params} for p in points]})
    todo = [p for p in points if not is_done(out, p)]
    skipped = len(points) - len(todo)
    bar = _bar(len(points), skipped, quiet, f"sweep {cfg.name} ({cfg.preset})")
    runner = _run_local if backend == "local" else _run_ray
    try:
        ran, failed, busy = runner(cfg, out, cache, todo, axes, bar, quiet=quiet, address=address,
                                   num_cpus=num_cpus, cpus_per_point=cpus_per_point, max_retries=max_retries,
                                   batch_grid=batch_grid)
        if busy and wait_busy:  # points another process holds: wait for them, or take them over if it dies
            while busy:
                time.sleep(1.0)
                rest = []
                for p in busy:
                    if is_done(out, p):
                        bar.update(1)
                    elif FileLock(out / "points" / f"{p.name}.lock").is_stale():
                        r, f, b = runner(cfg, out, cache, [p], axes, bar, quiet=quiet, address=address,
                                         num_cpus=num_cpus, cpus_per_point=cpus_per_point,
                                         max_retries=max_retries)
                        ran += r
                        failed += f
                        rest += b
                    else:
                        rest.append(p)
                busy = rest
    finally:
        bar.close()
    df = write_results(out, points, axes)
    return {"out": out, "cache": cache, "points": points, "ran": ran, "skipped": skipped, "failed": failed,
            "busy": [p.name for p in busy], "results": df}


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


GRID_KEYS = ("gamma", "lr")


def grid_groups(points: list[Point]) -> list[list[Point]]:
    """Points that may train as one batched job: same neural model and every parameter but gamma
    and lr equal (and not the sequential strategy). Order: first appearance; singletons stay alone."""
    from sonnet_jax.train.runners import NEURAL
    groups: dict[str, list[Point]] = {}
    for p in points:
        batchable = p.params["model"] in NEURAL and p.params.get("strategy") != "sequential"
        key = _canon({k: v for k, v in p.params.items() if k not in GRID_KEYS}) if batchable else f"single:{p.name}"
        groups.setdefault(key, []).append(p)
    return list(groups.values())


def _run_group(cache: Path, out: Path, group: list[Point], preset: str, quiet: bool) -> None:
    from sonnet_jax.train.runners import run_loso_grid
    for p in group:
        d = point_dir(out, p)
        d.mkdir(parents=True, exist_ok=True)
        _write_json(d / "point.json", {"name": p.name, "params": p.params, "preset": preset})
    kw = {k: v for k, v in group[0].run_kwargs().items() if k not in GRID_KEYS}
    gid = hashlib.sha1(",".join(sorted(p.name for p in group)).encode()).hexdigest()[:12]
    try:
        run_loso_grid(cache, group[0].params["model"], [point_dir(out, p) for p in group],
                      [{k: p.params.get(k) for k in GRID_KEYS} for p in group],
                      state_dir=Path(out) / "groups" / gid, preset=preset, quiet=quiet, **kw)
    except SystemExit as e:
        raise RuntimeError(f"points {[p.name for p in group]}: {e}") from None


def _run_local(cfg, out, cache, todo, axes, bar, *, quiet, batch_grid=True, **_):
    ran, failed, busy = [], [], []
    all_points = expand_grid_from_disk(out)
    groups = grid_groups(todo) if batch_grid else [[p] for p in todo]
    for grp in (g for g in groups if len(g) > 1):
        locks, mine = [], []
        for p in grp:
            lock = _claim(out, p, bar, busy)
            if lock is not None:
                locks.append(lock)
                mine.append(p)
        try:
            for p in [q for q in mine if is_done(out, q)]:
                mine.remove(p)
                bar.update(1)
            if mine:
                bar.set_postfix_str(f"{len(mine)} points of {mine[0].params['model']} batched")
                t0 = time.perf_counter()
                try:
                    if len(mine) == 1:
                        _run_point(cache, out, mine[0], cfg.preset, quiet)
                    else:
                        _run_group(cache, out, mine, cfg.preset, quiet)
                    ran += [p.name for p in mine]
                except Exception as e:  # one bad group does not stop the sweep
                    for p in mine:
                        failed.append({"point": p.name, "error": f"{type(e).__name__}: {e}"})
                    print(f"[sweep] batched points {[p.name for p in mine]} failed: {type(e).__name__}: {e}",
                          file=sys.stderr)
                if not quiet:
                    print(f"[sweep] {len(mine)} batched points: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        finally:
            for lock in locks:
                lock.release()
        for _ in mine:
            bar.update(1)
        write_results(out, all_points or todo, axes)
    for p in (g[0] for g in groups if len(g) == 1):
        lock = _claim(out, p, bar, busy)
        if lock is None:
            continue
        try:
            if is_done(out, p):  # finished by another process between the check and the lock
                bar.update(1)
                continue
            bar.set_postfix_str(p.name)
            t0 = time.perf_counter()
            try:
                _run_point(cache, out, p, cfg.preset, quiet)
                ran.append(p.name)
            except Exception as e:  # one bad point does not stop the sweep
                failed.append({"point": p.name, "error": f"{type(e).__name__}: {e}"})
                print(f"[sweep] point {p.name} failed: {type(e).__name__}: {e}", file=sys.stderr)
            if not quiet:
                print(f"[sweep] {p.name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        finally:
            lock.release()
        bar.update(1)
        write_results(out, all_points or todo, axes)
    return ran, failed, busy


def expand_grid_from_disk(out: Path) -> list[Point]:
    """The points of OUT/sweep.json, in grid order."""
    try:
        s = json.loads((Path(out) / "sweep.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []
    return [Point(q["name"], q["params"], i) for i, q in enumerate(s["points"])]


def _run_ray(cfg, out, cache, todo, axes, bar, *, quiet, address, num_cpus, cpus_per_point, max_retries, **_):
    """One Ray task per point (grid batching is a local-backend feature: batch_grid is ignored)."""
    import ray
    started = False
    if not ray.is_initialized():
        env = {}
        if not address:  # a local instance: workers import sonnet_jax from this checkout
            pkg_root = str(Path(__file__).resolve().parent.parent)
            env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, os.environ.get("PYTHONPATH", "")) if x)
        fault = os.environ.get(FAULT_ENV)
        if fault:
            env[FAULT_ENV] = fault
        kw = {"runtime_env": {"env_vars": env}, "logging_level": "ERROR", "log_to_driver": not quiet}
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, **kw)
        started = True
    all_points = expand_grid_from_disk(out)
    ran, failed, busy, locks, pending = [], [], [], {}, {}
    task = ray.remote(num_cpus=cpus_per_point, max_retries=max_retries, retry_exceptions=True)(_ray_point)
    try:
        for p in todo:
            lock = _claim(out, p, bar, busy)
            if lock is None:
                continue
            locks[p.name] = lock
            ref = task.remote(str(cache), str(out), p.params, p.name, p.index, cfg.preset)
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
    finally:
        for lock in locks.values():
            lock.release()
        if started:
            ray.shutdown()
    return ran, failed, busy
