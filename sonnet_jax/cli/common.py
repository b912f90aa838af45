"""Helpers shared by the command modules: the run settings (--preset, --set, the shorthand flags) that
`loso`, `plan`, `train-deploy` and `config` take; `sweep` and `demo` take a preset, and a sweep file
sets the rest."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sonnet_jax.presets import PRESET_NAMES

PRESETS = PRESET_NAMES
# shorthand flags, each the same as one --set
SHORTCUTS = {"gamma": "model.gamma", "lr": "train.lr", "seed": "train.seed", "drop": "data.drop"}


def positive_int(s: str) -> int:
    """An argparse type: an integer >= 1 (a count of steps, nodes, points)."""
    try:
        v = int(s)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {s!r}")
    return v


def csv_list(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip()) if s else ()


class _Shortcut(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        sets = list(getattr(namespace, "sets", None) or [])
        sets.append(f"{SHORTCUTS[self.dest]}={values}")
        namespace.sets = sets


def add_run_options(s: argparse.ArgumentParser, default_preset: str = "quick") -> None:
    """--preset, --set KEY=VALUE (repeatable) and the shorthand flags."""
    s.add_argument(
        "--preset",
        default=default_preset,
        choices=PRESETS,
        help=f"settings preset (default {default_preset}); `sonnet-jax config --preset P` shows one",
    )
    s.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any setting, e.g. --set train.lr=1e-3 --set model.w=1 --set exec.strategy=sequential "
        "(`sonnet-jax config --list` lists every key)",
    )
    for flag, key in SHORTCUTS.items():
        s.add_argument(
            f"--{flag}",
            dest=flag,
            action=_Shortcut,
            metavar=key.split(".")[1].upper(),
            help=f"the same as --set {key}=...",
        )


def cache_fps(cache) -> float | None:
    try:
        return float(json.loads((Path(cache) / "manifest.json").read_text())["fps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def resolve_args(a, model: str, cache=None):
    """(RunConfig, ExecConfig) of a command's arguments; data.fps follows the cache unless --set."""
    from sonnet_jax.presets import check_model_name, resolve

    sets = list(a.sets or [])
    fps = cache_fps(cache) if cache is not None else None
    if fps is not None:
        sets.insert(0, f"data.fps={fps:g}")
    run, exe = resolve(a.preset, model, sets)
    check_model_name(run, model)
    if exe.conv_impl == "onednn":  # refused now, in one line, not as a traceback from inside training
        from sonnet_jax.ops import native

        if not native.available():
            raise native.unavailable_error()
    return run, exe
