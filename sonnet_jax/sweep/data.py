"""The window cache a sweep's points read (built once, under a lock)."""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

from sonnet_jax.config import DataConfig, ExecConfig
from sonnet_jax.data.session import read_meta
from sonnet_jax.data.synth import write_synth
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.data.windows import build_windows
from sonnet_jax.io.atomic import jsonable
from sonnet_jax.io.locks import FileLock
from sonnet_jax.overrides import apply_overrides
from sonnet_jax.presets import get_preset
from sonnet_jax.sweep.config import SweepConfig


def sweep_data_config(cfg: SweepConfig) -> DataConfig:
    """The data section every point shares: the preset's, with [data] and [options] data.* settings."""
    sets = {**cfg.data_settings(), **{k: v for k, v in cfg.options.items() if k.startswith("data.")}}
    run, _ = apply_overrides(get_preset(cfg.preset).run, ExecConfig(), sets)
    return run.data


def same_params(a, b) -> bool:
    """Canonical comparison (tuples and lists alike, key order ignored)."""
    return json.dumps(jsonable(a), sort_keys=True) == json.dumps(jsonable(b), sort_keys=True)


def prepare_data(cfg: SweepConfig, out: Path, data: str | None = None, quiet: bool = False) -> Path:
    """The window cache every point reads (built once, under a lock, when the sweep makes it)."""
    dcfg = sweep_data_config(cfg)
    fps = dcfg.fps
    source = data if data is not None else cfg.data.get("source", "synth")
    droot = Path(cfg.data["dir"]) if "dir" in cfg.data else out / "data"
    if source != "synth":
        p = Path(source)
        if (p / "manifest.json").exists():
            return p.resolve()
        if not p.exists():
            raise FileNotFoundError(
                f"{p}: no such sessions directory, window cache or all_samples.npy "
                f"(data source of {cfg.source or 'the sweep'})"
            )
        cache_dir = droot / f"windows-{p.name}-{fps:g}fps"
        with FileLock(droot.parent / f".{droot.name}.lock", wait=True):
            return build_windows(p, cache_dir, fps=fps, overwrite=True, progress=not quiet).resolve()
    scfg = SynthConfig.preset(dcfg.synth, seed=dcfg.synth_seed)
    sdir = droot / f"synth-{dcfg.synth}-seed{dcfg.synth_seed}"
    droot.mkdir(parents=True, exist_ok=True)
    with FileLock(droot.parent / f".{droot.name}.lock", wait=True):
        try:
            ok = same_params(read_meta(sdir)["params"], asdict(scfg))
        except (ValueError, KeyError, OSError):
            ok = False
        if not ok:
            if not quiet:
                print(
                    f"[sweep] generating synthetic sessions ({dcfg.synth}, seed {dcfg.synth_seed}) -> {sdir}",
                    file=sys.stderr,
                )
            write_synth(sdir, scfg)
        return build_windows(
            sdir, droot / f"windows-{sdir.name}-{fps:g}fps", fps=fps, overwrite=True, progress=not quiet
        ).resolve()
