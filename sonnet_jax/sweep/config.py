"""Sweep files: the TOML schema, presets and the grid of points (see sonnet_jax.sweep)."""
from __future__ import annotations

import hashlib
import itertools
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path


from sonnet_jax.train.config import PRESETS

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
    from sonnet_jax.train.runners import ALL_MODELS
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
    from sonnet_jax.eval.metrics import METRIC_NAMES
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
