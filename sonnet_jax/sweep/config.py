"""Sweep files: the TOML schema, presets and the grid of points.

A sweep file (see sweeps/*.toml and docs/sweeps.md)::

    name = "gamma_lr"                # a plain name: letters, digits, '.', '_', '-'
    preset = "quick"                 # tiny | quick | paper | reference; `--preset` overrides it
    [data]
    source = "synth"                 # "synth" or a path: sessions directory, window cache, all_samples.npy
    seed = 0                         # = data.synth_seed; also synth = data.synth, fps = data.fps
    [grid]                           # every value a list; the Cartesian product gives the points
    model = ["triplet-sonnet", "couplet-sonnet"]
    gamma = [1, 25, 50, 100]         # any setting key (sonnet_jax.config): "gamma", "model.gamma", ...
    lr = [1e-4, 3e-4, 1e-3]
    [options]                        # fixed settings for every point ("train.criterion" = "val_f1", ...)
    [models.svm]                     # per-model axes: a list replaces the axis, [] removes it, a scalar fixes it
    gamma = [100]
    [presets.quick]                  # entries that replace the above when the sweep runs at that preset
    grid = { gamma = [10], lr = [1e-3] }
    [select]
    criterion = "val_loss"           # nested selection: val_loss (lower) or val_f1 (higher)
    over = ["gamma", "lr"]           # the settings chosen per fold; the other axes name variants
    metric = "nmcc"                  # best-on-test view, heatmap, Wilcoxon
    [variants.NAME]                  # optional named setting sets: every model x variant x grid point
    models = ["triplet-tcn"]         # (optional) the models the variant applies to
    label = "reference-as-ran"       # (optional) the name in the table (default NAME; tables may share one)
    "train.validation" = "test-session"

With ``[variants]`` the results table has a ``variant`` column; the variant named ``reference`` is
what the report's "What the reference's deviations do" section compares the others with.

A point is (model, settings); its identity is the run key of the RunConfig the preset and the
settings resolve to (sonnet_jax.config.run_key), so two axes values that train the same thing (an
SVM's learning rate) are one point, and `exec.*` settings never change which point it is.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from sonnet_jax.config import ALL_MODELS, SECTIONS, ConfigError, ExecConfig, RunConfig, reads, run_key
from sonnet_jax.eval.metrics import METRIC_NAMES
from sonnet_jax.overrides import canonical_key
from sonnet_jax.presets import PRESET_NAMES, resolve

AXIS_ORDER = ("model", "gamma", "lr", "drop", "seed")
FOLD_COLUMNS = (
    "session",
    "accuracy",
    "precision",
    "recall",
    "f1",
    "nmcc",
    "best_epoch",
    "epochs",
    "val_loss",
    "val_f1",
    "n_train",
    "n_val",
    "n_test",
)
CRITERIA = {"val_loss": "min", "val_f1": "max"}
MAX_POINTS = 10_000  # grid-size limit: a bigger grid is refused before anything runs
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
DATA_KEYS = {"source": None, "dir": None, "seed": "data.synth_seed", "synth": "data.synth", "fps": "data.fps"}
ONE_CACHE = ("data.fps", "data.synth", "data.synth_seed")  # one window cache per sweep: these cannot vary


def short_key(key: str) -> str:
    """ "model.gamma" -> "gamma" (the bare name where it is unique), for tables and point names."""
    ck = canonical_key(key)
    bare = ck.split(".", 1)[1]
    try:
        return bare if canonical_key(bare) == ck else ck
    except ConfigError:
        return ck


@dataclass(frozen=True)
class Point:
    name: str
    params: dict  # {"model": NAME, canonical setting key: value}; settings the model ignores left out
    index: int  # position in grid order
    variant: str = ""  # the [variants] entry the point belongs to ("" without variants)

    @property
    def model(self) -> str:
        return self.params["model"]

    def settings(self) -> dict:
        return {k: v for k, v in self.params.items() if k != "model"}

    def resolve(self, preset: str) -> tuple[RunConfig, ExecConfig]:
        return resolve(preset, self.model, self.settings())

    def axis_values(self) -> dict:
        """{short key: value} for the results table (the sweep-wide data settings left out)."""
        out = {short_key(k): v for k, v in self.settings().items() if k not in ONE_CACHE}
        return {"variant": self.variant, **out} if self.variant else out


@dataclass
class SweepConfig:
    name: str
    preset: str
    data: dict
    grid: dict
    options: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)
    select: dict = field(default_factory=dict)
    variants: dict = field(default_factory=dict)  # name -> {"models": [...] or None, "settings": {key: value}}
    description: str = ""
    source: str = ""
    raw: dict = field(default_factory=dict)  # the file as parsed (to re-resolve at another preset)

    @property
    def axes(self) -> list[str]:
        """Table columns naming a point: model, then every axis used by any model (short keys)."""
        keys = [short_key(k) for k in self.grid if k != "model"]
        for ov in self.models.values():
            keys += [short_key(k) for k in ov if short_key(k) not in keys]
        return (
            ["model"]
            + (["variant"] if self.variants else [])
            + sorted(
                dict.fromkeys(keys), key=lambda k: (AXIS_ORDER.index(k) if k in AXIS_ORDER else len(AXIS_ORDER), k)
            )
        )

    @property
    def criterion(self) -> str:
        return self.select.get("criterion", "val_loss")

    @property
    def metric(self) -> str:
        return self.select.get("metric", "nmcc")

    @property
    def over(self) -> list[str]:
        return [short_key(k) for k in self.select.get("over", ["gamma", "lr"])]

    def data_settings(self) -> dict:
        """The [data] table's settings as canonical keys (synth preset, seed, fps)."""
        return {DATA_KEYS[k]: v for k, v in self.data.items() if DATA_KEYS.get(k)}


def _err(src, msg):
    return ConfigError(f"{src}: {msg}")


def load_sweep(path: str | os.PathLike) -> SweepConfig:
    """Parse and validate a sweep TOML file (ConfigError naming the file and the problem)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such sweep file")
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise _err(path, f"not valid TOML: {e}") from None
    return sweep_from_dict(raw, source=str(path))


def _at_preset(raw: dict, preset: str, src) -> dict:
    """The sweep as it runs at `preset`: a ``[presets.NAME]`` table's ``grid`` / ``options`` /
    ``models`` entries replace the base file's entries of the same key (per model for ``models``)."""
    per = raw.get("presets", {})
    if not isinstance(per, dict):
        raise _err(src, "[presets] must be a table of preset names")
    for name, tab in per.items():
        if name not in PRESET_NAMES:
            raise _err(src, f"[presets.{name}]: {name!r} is not one of {list(PRESET_NAMES)}")
        bad = sorted(set(tab) - {"grid", "options", "models", "variants"})
        if bad:
            raise _err(src, f"[presets.{name}] key(s) {bad} unknown; allowed: grid, options, models, variants")
    over = per.get(preset, {})
    out = {k: v for k, v in raw.items() if k != "presets"}
    for part in ("grid", "options"):
        if part in over:
            out[part] = {**dict(raw.get(part, {})), **over[part]}
    for part in ("models", "variants"):
        if part in over:
            tabs = {m: dict(v) for m, v in dict(raw.get(part, {})).items()}
            for m, v in over[part].items():
                if v is False and part == "variants":  # `NAME = false`: no such variant at this preset
                    tabs.pop(m, None)
                    continue
                tabs[m] = {**tabs.get(m, {}), **v}
            out[part] = tabs
    return out


def _flat(table: dict) -> dict:
    """TOML dotted keys (``train.lr = ...`` or ``[options.train]``) parse as nested tables: flatten them."""
    out = {}
    for k, v in table.items():
        if k in SECTIONS and isinstance(v, dict):
            out.update({f"{k}.{kk}": vv for kk, vv in v.items()})
        else:
            out[k] = v
    return out


def _keys(table: dict, where: str, src) -> dict:
    """Setting keys of a table, canonical, each checked."""
    out = {}
    for k, v in _flat(table).items():
        try:
            ck = canonical_key(k)
        except ConfigError as e:
            raise _err(src, f"{where}: {e}") from None
        if ck == "model.name":  # the [grid] model axis names the model; a setting would mislabel it
            raise _err(src, f"{where}: model.name is not a setting here; list the models in [grid] model")
        if ck in out:
            raise _err(src, f"{where}: {k!r} and another key both name {ck}")
        out[ck] = v
    return out


def sweep_from_dict(raw: dict, source: str = "<sweep>", preset: str | None = None) -> SweepConfig:
    """Validate a sweep; `preset` (default: the file's) also applies its ``[presets.NAME]`` table."""
    src = source
    known = {"name", "description", "preset", "data", "grid", "options", "models", "select", "presets", "variants"}
    bad = sorted(set(raw) - known)
    if bad:
        raise _err(src, f"unknown top-level key(s) {bad}; allowed: {sorted(known)}")
    original = raw
    preset = preset or raw.get("preset", "quick")
    if preset not in PRESET_NAMES:
        raise _err(src, f"preset {preset!r} is not one of {list(PRESET_NAMES)}")
    raw = _at_preset(raw, preset, src)
    name = str(raw.get("name", Path(source).stem))
    if not NAME_RE.match(name) or name in (".", ".."):
        raise _err(src, f"name {name!r} must be a plain name (letters, digits, '.', '_', '-'; no path)")
    grid = dict(raw.get("grid", {}))
    if "model" not in grid:
        raise _err(src, "[grid] needs a `model` list")
    models_axis = grid.pop("model")
    if not isinstance(models_axis, list) or not models_axis:
        raise _err(src, f"[grid] model must be a non-empty list, got {models_axis!r}")
    for m in models_axis:
        if m not in ALL_MODELS:
            raise _err(src, f"unknown model {m!r}; choose from {list(ALL_MODELS)}")
    grid = _keys(grid, "[grid]", src)
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise _err(src, f"[grid] {short_key(k)} must be a non-empty list, got {v!r}")
    options = _keys(dict(raw.get("options", {})), "[options]", src)
    for k in options:
        if k in grid:
            raise _err(src, f"{short_key(k)!r} is both a [grid] axis and an [options] value")
    models = {}
    for m, ov in dict(raw.get("models", {})).items():
        if m not in models_axis:
            raise _err(src, f"[models.{m}] names a model that is not in [grid] model")
        models[m] = _keys(dict(ov), f"[models.{m}]", src)
    variants = {}
    for vname, tab in dict(raw.get("variants", {})).items():
        if not NAME_RE.match(str(vname)) or not isinstance(tab, dict):
            raise _err(src, f"[variants.{vname}] must be a table under a plain name")
        tab = dict(tab)
        vm = tab.pop("models", None)
        label = str(tab.pop("label", vname))
        if not NAME_RE.match(label):
            raise _err(src, f"[variants.{vname}] label {label!r} must be a plain name")
        if vm is not None and (not isinstance(vm, list) or any(m not in ALL_MODELS for m in vm)):
            raise _err(src, f"[variants.{vname}] models must be a list of models {list(ALL_MODELS)}, got {vm!r}")
        vs = _keys(tab, f"[variants.{vname}]", src)
        for k in vs:
            if k in grid or k in ONE_CACHE:
                raise _err(src, f"[variants.{vname}]: {short_key(k)!r} is a [grid] axis or a [data] setting")
        variants[str(vname)] = {"models": vm, "settings": vs, "label": label}
    for k in ONE_CACHE:
        if k in grid or any(k in ov and isinstance(ov[k], list) for ov in models.values()):
            raise _err(src, f"{k} cannot be a grid axis: a sweep reads one window cache (set it in [data])")
    data = dict(raw.get("data", {"source": "synth"}))
    data.setdefault("source", "synth")
    for k in data:
        if k not in DATA_KEYS:
            raise _err(src, f"[data] key {k!r} unknown; allowed: {sorted(DATA_KEYS)}")
    select = dict(raw.get("select", {}))
    for k in select:
        if k not in ("criterion", "over", "metric"):
            raise _err(src, f"[select] key {k!r} unknown; allowed: criterion, over, metric")
    if select.get("criterion", "val_loss") not in CRITERIA:
        raise _err(src, f"[select] criterion must be one of {list(CRITERIA)}, got {select['criterion']!r}")
    if select.get("metric", "nmcc") not in METRIC_NAMES:
        raise _err(src, f"[select] metric must be one of {list(METRIC_NAMES)}, got {select['metric']!r}")
    cfg = SweepConfig(
        name=name,
        preset=preset,
        data=data,
        grid={"model": models_axis, **grid},
        options=options,
        models=models,
        select=select,
        variants=variants,
        description=str(raw.get("description", "")),
        source=source,
        raw=original,
    )
    expand_grid(cfg)  # validates every value
    return cfg


def canonical_json(obj) -> str:
    """Compact JSON with sorted keys: equal settings give equal text (identity keys, comparisons)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def point_name(params: dict, key: str, variant: str = "") -> str:
    """Stable short name: readable settings plus 8 hex digits of the point's identity `key`."""
    s = {short_key(k): v for k, v in params.items() if k != "model"}
    parts = [params["model"]] + ([variant] if variant else [])
    if s.get("gamma") is not None:
        parts.append(f"g{s['gamma']}")
    if s.get("lr") is not None:
        parts.append(f"lr{float(s['lr']):.0e}".replace("e-0", "e-").replace("e+0", "e"))
    if s.get("drop"):
        parts.append("no-" + "+".join(s["drop"]))
    if s.get("seed") is not None:
        parts.append(f"s{s['seed']}")
    return "-".join(parts + [key[:8]])


def expand_grid(cfg: SweepConfig, data_key: str = "", models: tuple[str, ...] = ()) -> list[Point]:
    """The grid points in grid order (models as listed, then the Cartesian product of the axes).
    Settings a model ignores are left out of its points, and points that resolve to the same
    RunConfig are one point."""
    src = cfg.source or "<sweep>"
    points, seen = [], set()
    base_axes = {k: v for k, v in cfg.grid.items() if k != "model"}
    n_total = 0
    for model in cfg.grid["model"]:
        if models and model not in models:
            continue
        axes = {k: list(v) for k, v in base_axes.items()}
        fixed = {**cfg.data_settings(), **dict(cfg.options)}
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
        vlist = [
            (v.get("label", n), v["settings"])
            for n, v in cfg.variants.items()
            if v["models"] is None or model in v["models"]
        ] or ([] if cfg.variants else [("", {})])
        n_total += max(1, int(_prod(len(axes[k]) for k in keys))) * len(vlist)
        if n_total > MAX_POINTS:
            raise _err(src, f"the grid has more than {MAX_POINTS} points; split it into several sweeps")
        for (vname, vset), combo in itertools.product(vlist, itertools.product(*(axes[k] for k in keys))):
            params = {**fixed, **vset, **dict(zip(keys, combo))}
            try:
                run, exe = resolve(cfg.preset, model, params)
            except ConfigError as e:
                raise _err(src, f"model {model}{' variant ' + vname if vname else ''}: {e}") from None
            kept = {k: v for k, v in _canonical_values(run, exe, _relevant(model, params)).items() if v != []}
            key = hashlib.sha256(f"{run_key(run)}|{data_key}".encode()).hexdigest()
            if key in seen:
                continue
            seen.add(key)
            p = {"model": model, **kept}
            points.append(Point(point_name(p, key, vname), p, len(points), vname))
    if models and not points:
        raise _err(src, f"none of the models {list(models)} is in the sweep's grid {cfg.grid['model']}")
    return points


def _prod(it) -> int:
    out = 1
    for x in it:
        out *= x
    return out


def _canonical_values(run: RunConfig, exe: ExecConfig, params: dict) -> dict:
    """Each setting as the resolved config holds it (sorted drops, padded session ids; lists for tuples)."""
    out = {}
    for k in params:
        s, f = k.split(".")
        v = getattr(exe if s == "exec" else getattr(run, s), f)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


def _relevant(model: str, params: dict) -> dict:
    """The settings of `params` that `model` reads (sonnet_jax.config.reads)."""
    return {k: v for k, v in params.items() if reads(model, k)}
