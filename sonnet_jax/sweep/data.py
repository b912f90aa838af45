"""The window cache a sweep's points read (built once, under a lock)."""
from __future__ import annotations

import sys
from pathlib import Path


from sonnet_jax.train.config import DATA_PRESETS
from sonnet_jax.io.locks import FileLock
from sonnet_jax.sweep.config import SweepConfig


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
            return build_windows(p, cache_dir, fps=fps, overwrite=True, progress=not quiet).resolve()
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
        return build_windows(sdir, droot / f"windows-{sdir.name}-{fps:g}fps", fps=fps, overwrite=True,
                             progress=not quiet).resolve()
