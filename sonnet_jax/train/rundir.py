"""A run directory on disk: config, finished folds (Orbax checkpoints) and the crash-safe resume state."""
from __future__ import annotations
import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path
import numpy as np
import pandas as pd
from sonnet_jax.train.folds import FoldPlan


def _jsonable(o):
    if dataclasses.is_dataclass(o):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(o).items()}
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    return o


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_jsonable(obj), indent=2, sort_keys=True))
    os.replace(tmp, path)


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    df.to_csv(tmp, index=False, lineterminator="\n")
    os.replace(tmp, path)


class RunDir:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.ckpt = self.path / "checkpoints"
        self.state = self.path / "state"

    def prepare(self, config: dict, overwrite: bool) -> bool:
        """Returns True when resuming an earlier run of the same config."""
        cfg_path = self.path / "config.json"
        if cfg_path.exists():
            old = json.loads(cfg_path.read_text())
            same = {k: v for k, v in old.items() if k != "versions"} == {k: v for k, v in _jsonable(config).items() if k != "versions"}
            if same and not overwrite:
                return True
            if not overwrite:
                raise SystemExit(f"error: {self.path} holds a run of a different configuration; "
                                 "pass --overwrite to replace it or choose another --out")
            shutil.rmtree(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        _write_json(cfg_path, config)
        return False

    # finished folds --------------------------------------------------------------------
    def save_fold(self, res) -> None:
        import orbax.checkpoint as ocp
        self.ckpt.mkdir(exist_ok=True)
        name = f"fold-{res.plan.test_session}"
        target = self.ckpt / name
        tmp = self.ckpt / f".tmp-{name}"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(target, ignore_errors=True)
        ck = ocp.StandardCheckpointer()
        ck.save(tmp.absolute(), {"variables": res.variables, "scaler": res.scaler})
        ck.wait_until_finished()
        os.replace(tmp, target)
        _write_json(self.ckpt / f"{name}.json", {"fold_id": res.plan.fold_id, "best_epoch": res.best_epoch,
                                                 "epochs_run": res.epochs_run, "best_val_loss": res.best_val_loss,
                                                 "best_val_f1": res.best_val_f1, "curves": res.curves})

    def load_done(self, plans: list[FoldPlan]) -> dict:
        from sonnet_jax.train.scheduler import FoldResult
        done = {}
        for p in plans:
            meta = self.ckpt / f"fold-{p.test_session}.json"
            if meta.exists() and (self.ckpt / f"fold-{p.test_session}").exists():
                m = json.loads(meta.read_text())
                tree = load_fold_checkpoint(self.ckpt / f"fold-{p.test_session}")
                done[p.fold_id] = FoldResult(p, m["best_epoch"], m["epochs_run"], m["best_val_loss"], m["best_val_f1"],
                                             tree["variables"], tree["scaler"], m["curves"])
        return done

    # resume state ----------------------------------------------------------------------
    def save_state(self, state: dict) -> None:
        """Atomic: a new numbered folder, then the LATEST pointer, then old folders go."""
        self.state.mkdir(exist_ok=True)
        latest = self._latest()
        seq = (int(latest.name[2:]) + 1) if latest else 0
        target = self.state / f"s-{seq:06d}"
        target.mkdir()
        arrays = {}
        for part in ("state", "best", "scaler"):
            for i, leaf in enumerate(jax_leaves(state[part])):
                arrays[f"{part}_{i:05d}"] = np.asarray(leaf)
        np.savez(target / "arrays.npz", **arrays)
        _write_json(target / "book.json", {k: state[k] for k in ("slots", "book", "pending", "curves")})
        _write_json(self.state / "LATEST.json", {"name": target.name})
        for old in self.state.glob("s-*"):
            if old != target:
                shutil.rmtree(old, ignore_errors=True)

    def _latest(self) -> Path | None:
        p = self.state / "LATEST.json"
        if not p.exists():
            return None
        t = self.state / json.loads(p.read_text())["name"]
        return t if (t / "book.json").exists() else None

    def load_state(self) -> dict | None:
        """The last saved state as flat leaves; train_folds rebuilds the trees from a fresh init."""
        t = self._latest()
        if t is None:
            return None
        with np.load(t / "arrays.npz") as z:
            leaves = {part: [z[k] for k in sorted(z.files) if k.startswith(part + "_")]
                      for part in ("state", "best", "scaler")}
        book = json.loads((t / "book.json").read_text())
        return {**leaves, **book, "flat": True}


def jax_leaves(tree):
    import jax
    return jax.tree_util.tree_leaves(tree)


def load_fold_checkpoint(path: str | os.PathLike) -> dict:
    """{"variables": {"params", "batch_stats"}, "scaler": {"lo", "hi"}} of one fold (numpy)."""
    import orbax.checkpoint as ocp
    tree = ocp.StandardCheckpointer().restore(Path(path).absolute())
    tree["variables"].setdefault("batch_stats", {})
    return tree


def _versions() -> dict:
    import importlib.metadata as md
    out = {"python": sys.version.split()[0]}
    for p in ("jax", "jaxlib", "flax", "optax", "numpy"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return out
