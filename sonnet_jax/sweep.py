"""`sonnet-jax sweep`: a grid of LOSO runs from a TOML file, resumable, local or on Ray.

A sweep file (see sweeps/*.toml and docs/sweeps.md):

    name = "gamma_lr"
    preset = "quick"                 # tiny | quick | paper; `--preset` overrides it
    [data]
    source = "synth"                 # "synth" or a path: sessions directory, window cache, all_samples.npy
    seed = 0                         # synthetic generator seed (synth only)
    [grid]                           # every value a list; the Cartesian product gives the points
    model = ["triplet-sonnet", "couplet-sonnet"]
    gamma = [1, 25, 50, 100]
    lr = [1e-4, 3e-4, 1e-3]
    [options]                        # fixed run_loso keywords for every point
    criterion = "val_loss"
    [models.svm]                     # per-model axes: a list replaces the axis, [] removes it, a scalar fixes it
    gamma = [100]
    [presets.quick]                  # entries that replace the above when the sweep runs at that preset
    grid = { gamma = [10], lr = [1e-3] }
    [select]
    criterion = "val_loss"           # nested selection: val_loss (lower) or val_f1 (higher)
    over = ["gamma", "lr"]           # the hyperparameters chosen per fold; the other axes name variants
    metric = "nmcc"                  # best-on-test view, heatmap, Wilcoxon

SWEEP_DIR/
  sweep.json          the resolved sweep (preset, data, points in grid order)
  data/               synthetic sessions and the window cache (when the sweep builds them)
  points/NAME/        one run directory per grid point (sonnet_jax.train.run) plus point.json
  points/NAME.lock    held while a process runs the point (pid, host, heartbeat)
  results.csv         one row per grid point and fold, rebuilt from the run directories

Baselines ignore hyperparameters they do not have (always-feed: gamma, lr, seed; svm: lr), so those
axes collapse for them. Grid batching (local backend, default on): the points of one neural model
that differ only in gamma and lr train as ONE batched job, every (point, fold) a slot of one
compiled program (train/run.py run_loso_grid; the folded-gamma equivalence is in train/loso.py and
tested); each point still gets its own run directory. `batch_grid=False` (CLI `--no-batch-grid`)
runs every point on its own. Ray runs one point per task.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import socket
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.train.config import DATA_PRESETS, PRESETS

RUN_KEYS = ("gamma", "lr", "drop", "seed", "strategy", "fold_chunk", "criterion", "val_split", "max_epochs",
            "patience", "test_sessions", "exclude_sessions", "model_overrides", "batch_size")
AXIS_ORDER = ("model", "gamma", "lr", "drop", "seed")
# hyperparameters a baseline does not have: the axis collapses for it
IRRELEVANT = {"always-feed": ("gamma", "lr", "seed", "max_epochs", "patience", "criterion", "strategy", "fold_chunk",
                              "batch_size"),
              "svm": ("lr", "max_epochs", "patience", "criterion", "strategy", "fold_chunk", "batch_size")}
FOLD_COLUMNS = ("session", "accuracy", "precision", "recall", "f1", "nmcc", "best_epoch", "epochs", "val_loss",
                "val_f1", "n_train", "n_val", "n_test")
CRITERIA = {"val_loss": "min", "val_f1": "max"}
FAULT_ENV = "SONNET_JAX_SWEEP_FAULT"  # testing: a directory; a Ray attempt crashes its worker unless
                                       # DIR/NAME.crashed exists (it writes it first: one crash per point)
LOCK_STALE_S = 600.0                   # a lock without heartbeat for this long is stale (any host)
HEARTBEAT_S = 30.0


# ---------------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Point:
    name: str
    params: dict          # model + run_loso keywords (None-valued keys left out)
    index: int            # position in grid order

    def run_kwargs(self) -> dict:
        kw = {k: v for k, v in self.params.items() if k != "model"}
        for k in ("drop", "exclude_sessions"):
            if k in kw:
                kw[k] = tuple(kw[k])
        if "test_sessions" in kw and kw["test_sessions"] is not None:
            kw["test_sessions"] = list(kw["test_sessions"])
        return kw


@dataclass
class SweepConfig:
    name: str
    preset: str
    data: dict
    grid: dict
    options: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)
    select: dict = field(default_factory=dict)
    description: str = ""
    source: str = ""
    raw: dict = field(default_factory=dict)   # the file as parsed (to re-resolve at another preset)

    @property
    def axes(self) -> list[str]:
        """Table columns naming a point: model, then every axis used by any model."""
        keys = [k for k in self.grid if k != "model"]
        for ov in self.models.values():
            keys += [k for k in ov if k not in keys]
        return ["model"] + sorted(dict.fromkeys(keys), key=lambda k: (AXIS_ORDER.index(k) if k in AXIS_ORDER
                                                                       else len(AXIS_ORDER), k))

    @property
    def criterion(self) -> str:
        return self.select.get("criterion", "val_loss")

    @property
    def metric(self) -> str:
        return self.select.get("metric", "nmcc")

    @property
    def over(self) -> list[str]:
        return list(self.select.get("over", ["gamma", "lr"]))


def _err(src, msg):
    return ValueError(f"{src}: {msg}")


def _norm_drop(v, src) -> tuple[str, ...]:
    if v is None:
        return ()
    if isinstance(v, str):
        parts = [p.strip() for p in v.replace("+", ",").split(",")]
    elif isinstance(v, (list, tuple)):
        parts = [str(p).strip() for p in v]
    else:
        raise _err(src, f"drop must be a string like 'speaking,gaze' or a list, got {v!r}")
    parts = [p for p in parts if p and p != "none"]
    ok = {"speaking", "gaze", "body_face", "bite"}
    bad = sorted(set(parts) - ok)
    if bad:
        raise _err(src, f"unknown feature group(s) to drop {bad}; choose from {sorted(ok)}")
    return tuple(sorted(set(parts)))


def _norm_value(key, v, src):
    if key == "drop":
        return list(_norm_drop(v, src))
    if key in ("test_sessions", "exclude_sessions"):
        if v is None:
            return None if key == "test_sessions" else []
        if isinstance(v, str):
            v = [x.strip() for x in v.split(",") if x.strip()]
        return [f"{int(x):02d}" if str(x).isdigit() else str(x) for x in v]
    if key == "gamma":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 1:
            raise _err(src, f"gamma must be a positive integer, got {v!r}")
        return int(v)
    if key == "lr":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise _err(src, f"lr must be a positive number, got {v!r}")
        return float(v)
    if key in ("seed", "fold_chunk", "max_epochs", "patience", "batch_size"):
        if isinstance(v, bool) or not isinstance(v, int):
            raise _err(src, f"{key} must be an integer, got {v!r}")
        return int(v)
    return v


def load_sweep(path: str | os.PathLike) -> SweepConfig:
    """Parse and validate a sweep TOML file (ValueError naming the file and the problem)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such sweep file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise _err(path, f"not valid TOML: {e}") from None
    return sweep_from_dict(raw, source=str(path))


def _at_preset(raw: dict, preset: str, src) -> dict:
    """The sweep as it runs at `preset`: a ``[presets.NAME]`` table's ``grid`` / ``options`` /
    ``models`` entries replace the base file's entries of the same key (per model for ``models``)."""
    per = raw.get("presets", {})
    if not isinstance(per, dict):
        raise _err(src, "[presets] must be a table of preset names")
    for name, tab in per.items():
        if name not in PRESETS:
            raise _err(src, f"[presets.{name}]: {name!r} is not one of {list(PRESETS)}")
        bad = sorted(set(tab) - {"grid", "options", "models"})
        if bad:
            raise _err(src, f"[presets.{name}] key(s) {bad} unknown; allowed: grid, options, models")
    over = per.get(preset, {})
    out = {k: v for k, v in raw.items() if k != "presets"}
    for part in ("grid", "options"):
        if part in over:
            out[part] = {**dict(raw.get(part, {})), **over[part]}
    if "models" in over:
        models = {m: dict(v) for m, v in dict(raw.get("models", {})).items()}
        for m, v in over["models"].items():
            models[m] = {**models.get(m, {}), **v}
        out["models"] = models
    return out


def sweep_from_dict(raw: dict, source: str = "<sweep>", preset: str | None = None) -> SweepConfig:
    """Validate a sweep; `preset` (default: the file's) also applies its ``[presets.NAME]`` table."""
    from sonnet_jax.train.run import ALL_MODELS
    src = source
    known = {"name", "description", "preset", "data", "grid", "options", "models", "select", "presets"}
    bad = sorted(set(raw) - known)
    if bad:
        raise _err(src, f"unknown top-level key(s) {bad}; allowed: {sorted(known)}")
    original = raw
    preset = preset or raw.get("preset", "quick")
    if preset not in PRESETS:
        raise _err(src, f"preset {preset!r} is not one of {list(PRESETS)}")
    raw = _at_preset(raw, preset, src)
    grid = dict(raw.get("grid", {}))
    if "model" not in grid:
        raise _err(src, "[grid] needs a `model` list")
    for k, v in grid.items():
        if k != "model" and k not in RUN_KEYS:
            raise _err(src, f"[grid] key {k!r} is not a trainer option; allowed: {['model', *RUN_KEYS]}")
        if not isinstance(v, list) or not v:
            raise _err(src, f"[grid] {k} must be a non-empty list, got {v!r}")
    for m in grid["model"]:
        if m not in ALL_MODELS:
            raise _err(src, f"unknown model {m!r}; choose from {list(ALL_MODELS)}")
    options = dict(raw.get("options", {}))
    for k in options:
        if k not in RUN_KEYS:
            raise _err(src, f"[options] key {k!r} is not a trainer option; allowed: {list(RUN_KEYS)}")
        if k in grid:
            raise _err(src, f"{k!r} is both a [grid] axis and an [options] value")
    models = {}
    for m, ov in dict(raw.get("models", {})).items():
        if m not in grid["model"]:
            raise _err(src, f"[models.{m}] names a model that is not in [grid] model")
        for k in ov:
            if k not in RUN_KEYS:
                raise _err(src, f"[models.{m}] key {k!r} is not a trainer option; allowed: {list(RUN_KEYS)}")
        models[m] = dict(ov)
    data = dict(raw.get("data", {"source": "synth"}))
    data.setdefault("source", "synth")
    for k in data:
        if k not in ("source", "seed", "synth", "fps", "dir"):
            raise _err(src, f"[data] key {k!r} unknown; allowed: source, seed, synth, fps, dir")
    select = dict(raw.get("select", {}))
    for k in select:
        if k not in ("criterion", "over", "metric"):
            raise _err(src, f"[select] key {k!r} unknown; allowed: criterion, over, metric")
    if select.get("criterion", "val_loss") not in CRITERIA:
        raise _err(src, f"[select] criterion must be one of {list(CRITERIA)}, got {select['criterion']!r}")
    from sonnet_jax.metrics import METRIC_NAMES
    if select.get("metric", "nmcc") not in METRIC_NAMES:
        raise _err(src, f"[select] metric must be one of {list(METRIC_NAMES)}, got {select['metric']!r}")
    cfg = SweepConfig(name=str(raw.get("name", Path(source).stem)), preset=preset, data=data, grid=grid,
                      options=options, models=models, select=select, description=str(raw.get("description", "")),
                      source=source, raw=original)
    expand_grid(cfg)  # validates every value
    return cfg


def _canon(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def point_name(params: dict, preset: str, data_key: str = "") -> str:
    """Stable short name: readable parameters plus 8 hex digits of a hash of everything that matters."""
    h = hashlib.sha1(_canon({"params": params, "preset": preset, "data": data_key}).encode()).hexdigest()[:8]
    parts = [params["model"]]
    if params.get("gamma") is not None:
        parts.append(f"g{params['gamma']}")
    if params.get("lr") is not None:
        parts.append(f"lr{params['lr']:.0e}".replace("e-0", "e-").replace("e+0", "e"))
    if params.get("drop"):
        parts.append("no-" + "+".join(params["drop"]))
    if params.get("seed") is not None:
        parts.append(f"s{params['seed']}")
    return "-".join(parts + [h])


def expand_grid(cfg: SweepConfig, data_key: str = "", models: tuple[str, ...] = ()) -> list[Point]:
    """The grid points in grid order (models as listed, then the Cartesian product of the axes)."""
    src = cfg.source or "<sweep>"
    points, seen = [], set()
    base_axes = {k: v for k, v in cfg.grid.items() if k != "model"}
    for model in cfg.grid["model"]:
        if models and model not in models:
            continue
        axes = {k: list(v) for k, v in base_axes.items() if k not in IRRELEVANT.get(model, ())}
        fixed = {k: v for k, v in cfg.options.items() if k not in IRRELEVANT.get(model, ())}
        for k, v in cfg.models.get(model, {}).items():
            fixed.pop(k, None)
            if isinstance(v, list):
                if v:
                    axes[k] = list(v)
                else:
                    axes.pop(k, None)
            else:
                axes[k] = [v]
        keys = list(axes)
        for combo in itertools.product(*(axes[k] for k in keys)):
            params = {"model": model}
            for k, v in {**fixed, **dict(zip(keys, combo))}.items():
                v = _norm_value(k, v, f"{src} ({model}, {k})")
                if v is None or (k in ("drop", "exclude_sessions") and not v):
                    continue  # the trainer's default; one name whether or not the axis exists
                params[k] = v
            key = _canon(params)
            if key in seen:
                continue
            seen.add(key)
            points.append(Point(point_name(params, cfg.preset, data_key), params, len(points)))
    if models and not points:
        raise _err(src, f"none of the models {list(models)} is in the sweep's grid {cfg.grid['model']}")
    return points


# ---------------------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------------------
def prepare_data(cfg: SweepConfig, out: Path, data: str | None = None, quiet: bool = False) -> Path:
    """The window cache every point reads (built once, under a lock, when the sweep makes it)."""
    from sonnet_jax.data.windows import build_windows
    dp = DATA_PRESETS[cfg.preset]
    fps = float(cfg.data.get("fps", dp["fps"]))
    source = data if data is not None else cfg.data.get("source", "synth")
    droot = Path(cfg.data["dir"]) if "dir" in cfg.data else out / "data"
    if source != "synth":
        p = Path(source)
        if (p / "manifest.json").exists():
            return p.resolve()
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such sessions directory, window cache or all_samples.npy "
                                    f"(data source of {cfg.source or 'the sweep'})")
        cache_dir = droot / f"windows-{p.name}-{fps:g}fps"
        with FileLock(droot.parent / f".{droot.name}.lock", wait=True):
            return build_windows(p, cache_dir, fps=fps, progress=not quiet).resolve()
    from dataclasses import asdict
    from sonnet_jax.data.session import read_meta
    from sonnet_jax.data.synth import SynthConfig, write_synth
    synth = cfg.data.get("synth", dp["synth"])
    seed = int(cfg.data.get("seed", 0))
    scfg = SynthConfig.preset(synth, seed=seed)
    sdir = droot / f"synth-{synth}-seed{seed}"
    droot.mkdir(parents=True, exist_ok=True)
    with FileLock(droot.parent / f".{droot.name}.lock", wait=True):
        try:
            ok = read_meta(sdir)["params"] == asdict(scfg)
        except ValueError:
            ok = False
        if not ok:
            if not quiet:
                print(f"[sweep] generating synthetic sessions ({synth}, seed {seed}) -> {sdir}", file=sys.stderr)
            write_synth(sdir, scfg)
        return build_windows(sdir, droot / f"windows-{sdir.name}-{fps:g}fps", fps=fps,
                             progress=not quiet).resolve()


# ---------------------------------------------------------------------------------------------------
# locks
# ---------------------------------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FileLock:
    """An exclusive lock file (O_CREAT | O_EXCL) holding pid, host and time; a heartbeat thread keeps
    its mtime fresh. A lock is stale when its pid is gone (same host) or its heartbeat is older than
    LOCK_STALE_S (any host); a stale lock is broken."""

    def __init__(self, path: Path, wait: bool = False, poll: float = 0.5):
        self.path, self.wait, self.poll = Path(path), wait, poll
        self._stop = threading.Event()
        self._thread = None
        self.held = False

    def is_stale(self) -> bool:
        try:
            info = json.loads(self.path.read_text())
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return True
        except (json.JSONDecodeError, OSError):
            try:  # being written right now, or garbage: only its age tells
                return time.time() - self.path.stat().st_mtime > LOCK_STALE_S
            except FileNotFoundError:
                return True
        if info.get("host") == socket.gethostname() and not _pid_alive(int(info.get("pid", -1))):
            return True
        return age > LOCK_STALE_S

    def try_acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if not self.is_stale():
                    return False
                # break the stale lock: rename first so only one breaker wins
                grave = self.path.with_name(f"{self.path.name}.stale-{os.getpid()}")
                try:
                    os.replace(self.path, grave)
                    os.unlink(grave)
                except FileNotFoundError:
                    pass
                continue
            with os.fdopen(fd, "w") as f:
                json.dump({"pid": os.getpid(), "host": socket.gethostname(), "time": time.time()}, f)
            self.held = True
            self._thread = threading.Thread(target=self._beat, daemon=True)
            self._thread.start()
            return True
        return False

    def _beat(self):
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.path)
            except OSError:
                return

    def acquire(self) -> bool:
        while not self.try_acquire():
            if not self.wait:
                return False
            time.sleep(self.poll)
        return True

    def release(self) -> None:
        if self.held:
            self._stop.set()
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            self.held = False

    def __enter__(self):
        if not self.acquire():
            raise RuntimeError(f"{self.path}: held by another process")
        return self

    def __exit__(self, *exc):
        self.release()


# ---------------------------------------------------------------------------------------------------
# points on disk and the results table
# ---------------------------------------------------------------------------------------------------
def point_dir(out: Path, p: Point) -> Path:
    return Path(out) / "points" / p.name


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


def is_done(out: Path, p: Point) -> bool:
    """A point is done when its run dir holds point.json of these params and a finished run
    (config.json, per_fold.csv, summary.json, timings.json; timings.json is written last)."""
    d = point_dir(out, p)
    if not all((d / f).exists() for f in ("point.json", "config.json", "per_fold.csv", "summary.json",
                                          "timings.json")):
        return False
    try:
        info = json.loads((d / "point.json").read_text())
    except json.JSONDecodeError:
        return False
    return _canon(info.get("params")) == _canon(p.params)


def _read_csv(path) -> pd.DataFrame:
    return pd.read_csv(path, dtype={"session": str, "drop": str, "point": str}, keep_default_na=True)


def point_rows(out: Path, p: Point, axes: list[str]) -> pd.DataFrame:
    pf = _read_csv(point_dir(out, p) / "per_fold.csv")
    for c in FOLD_COLUMNS:
        if c not in pf.columns:
            pf[c] = np.nan
    head = {"point": p.name}
    for a in axes:
        v = p.params.get(a)
        head[a] = "+".join(v or []) if a == "drop" else (np.nan if v is None else v)
    front = pd.DataFrame([head] * len(pf))
    return pd.concat([front, pf[list(FOLD_COLUMNS) + [c for c in pf.columns if c not in FOLD_COLUMNS]]], axis=1)


def collect_results(out: Path, points: list[Point], axes: list[str]) -> pd.DataFrame:
    frames = [point_rows(out, p, axes) for p in points if is_done(out, p)]
    if not frames:
        return pd.DataFrame(columns=["point", *axes, *FOLD_COLUMNS])
    return pd.concat(frames, ignore_index=True)


def write_results(out: Path, points: list[Point], axes: list[str]) -> pd.DataFrame:
    """Rebuild OUT/results.csv from the run directories (temp file + os.replace: never half written)."""
    df = collect_results(out, points, axes)
    path = Path(out) / "results.csv"
    tmp = path.with_name(f".results.csv.{os.getpid()}.{threading.get_ident()}.tmp")
    df.to_csv(tmp, index=False, lineterminator="\n")
    os.replace(tmp, path)
    return df


def read_results(path: str | os.PathLike) -> pd.DataFrame:
    """results.csv with session ids as strings ("07") and drop as "" when nothing is dropped."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no results table (run `sonnet-jax sweep` first)")
    df = _read_csv(path)
    if "drop" in df.columns:
        df["drop"] = df["drop"].fillna("")
    return df


def is_sweep_dir(path: str | os.PathLike) -> bool:
    p = Path(path)
    return (p / "sweep.json").is_file() and (p / "points").is_dir()


# ---------------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------------
def _run_point(cache: Path, out: Path, p: Point, preset: str, quiet: bool) -> dict:
    from sonnet_jax.train.run import run_loso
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
    from sonnet_jax.train.run import NEURAL
    groups: dict[str, list[Point]] = {}
    for p in points:
        batchable = p.params["model"] in NEURAL and p.params.get("strategy") != "sequential"
        key = _canon({k: v for k, v in p.params.items() if k not in GRID_KEYS}) if batchable else f"single:{p.name}"
        groups.setdefault(key, []).append(p)
    return list(groups.values())


def _run_group(cache: Path, out: Path, group: list[Point], preset: str, quiet: bool) -> None:
    from sonnet_jax.train.run import run_loso_grid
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


# ---------------------------------------------------------------------------------------------------
# selection
# ---------------------------------------------------------------------------------------------------
def point_axes(df: pd.DataFrame) -> list[str]:
    """The axis columns of a results table: those between "point" and "session"."""
    cols = list(df.columns)
    if "session" not in cols:
        raise ValueError("results table has no 'session' column")
    return [c for c in cols[: cols.index("session")] if c != "point"]


def variant_columns(df: pd.DataFrame, over: list[str]) -> list[str]:
    """Columns naming a variant (a table row): the point axes that are not selected over."""
    return [c for c in point_axes(df) if c not in over]


def _key(row, cols) -> tuple:
    return tuple("" if (isinstance(row[c], float) and math.isnan(row[c])) else row[c] for c in cols)


def nested_select(df: pd.DataFrame, criterion: str = "val_loss", over: list[str] = ("gamma", "lr")) -> dict:
    """Nested selection: for every variant (model, drop, ...) and outer fold (test session), choose the
    grid point with the best validation score of THAT fold (val_loss lowest, or val_f1 highest; the
    validation windows come from the fold's training sessions only); the reported score of the fold is
    the chosen point's test score. Ties and all-missing validation scores (baselines have none) go to
    the first point in grid order, flagged with selected_by="grid-order".

    Returns {variant_key: {"variant": {col: value}, "summary": metrics.aggregate(...),
    "chosen": DataFrame (one row per fold: the chosen point's row plus selected_by)}}.
    """
    from sonnet_jax import metrics as M
    if criterion not in CRITERIA:
        raise ValueError(f"criterion must be one of {list(CRITERIA)}, got {criterion!r}")
    over = [c for c in over if c in df.columns]
    vcols = variant_columns(df, over)
    df = df.reset_index(drop=True)
    out = {}
    groups = {}
    for i, row in df.iterrows():
        groups.setdefault(_key(row, vcols), []).append(i)
    for vk, idx in groups.items():
        sub = df.loc[idx]
        chosen = []
        for s in dict.fromkeys(sub["session"]):
            cand = sub[sub["session"] == s]
            score = pd.to_numeric(cand[criterion], errors="coerce").to_numpy(dtype=float)
            if np.all(np.isnan(score)):
                pick, how = cand.index[0], "grid-order"
            else:
                pos = np.nanargmin(score) if CRITERIA[criterion] == "min" else np.nanargmax(score)
                pick, how = cand.index[int(pos)], criterion
            r = df.loc[pick].copy()
            r["selected_by"] = how
            chosen.append(r)
        ch = pd.DataFrame(chosen).reset_index(drop=True)
        summary = M.aggregate(ch[["session", *M.METRIC_NAMES]].to_dict("records"))
        out[vk] = {"variant": dict(zip(vcols, vk)), "summary": summary, "chosen": ch}
    return out


def best_on_test(df: pd.DataFrame, metric: str = "nmcc", over: list[str] = ("gamma", "lr")) -> dict:
    """OPTIMISTIC view: per variant, the point with the best mean TEST `metric` over folds (chosen by
    looking at the test sessions, so it overestimates). {variant_key: {"variant", "point", "summary"}}."""
    from sonnet_jax import metrics as M
    over = [c for c in over if c in df.columns]
    vcols = variant_columns(df, over)
    res = {}
    means = df.groupby("point", sort=False)[metric].mean()
    first = df.drop_duplicates("point").set_index("point")
    by_variant = {}
    for pt in means.index:
        by_variant.setdefault(_key(first.loc[pt], vcols), []).append(pt)
    for vk, pts in by_variant.items():
        best = max(pts, key=lambda q: (means[q], -pts.index(q)))
        rows = df[df["point"] == best]
        res[vk] = {"variant": dict(zip(vcols, vk)), "point": best, "n_points": len(pts),
                   "params": {c: first.loc[best, c] for c in over},
                   "summary": M.aggregate(rows[["session", *M.METRIC_NAMES]].to_dict("records"))}
    return res
