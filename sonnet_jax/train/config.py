"""Training configuration as data, and the presets every command takes."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

PRESETS = ("tiny", "quick", "paper")


@dataclass(frozen=True)
class TrainConfig:
    lr: float = 1e-4
    batch_size: int = 128
    max_epochs: int = 200
    patience: int = 10              # epochs without improvement of `criterion` before a fold stops
    criterion: str = "val_loss"     # "val_loss" | "val_f1": drives early stopping and the kept checkpoint
    val_fraction: float = 0.2
    val_split: str = "random"       # "random": 20 % of training windows; "sessions": whole training sessions
    scale: str = "auto"             # "none" | "minmax" | "auto" (minmax for TCNs, none for SoNNETs, as the reference)
    seed: int = 0
    eval_batch: int = 512
    fold_chunk: int = 0             # folds trained at once; 0 = all that fit (see loso.auto_fold_chunk)
    strategy: str = "vmap"          # "vmap" (folds batched) | "sequential" (one fold after another)
    checkpoint_every: int = 1       # epochs between resume checkpoints (0 = never)
    memory_gib: float = 0.0         # memory budget for auto fold chunking (0 = 60 % of this machine's RAM)
    epoch_driver: str = "auto"      # "scan" (epoch in one program) | "loop" (jitted step per batch) | "auto"
    prior_bias: bool = False        # start the output bias at the logit of the fold's training positive rate
    class_weight: str = "none"      # "none" | "balanced": BCE weights 0.5/p (positives), 0.5/(1-p) (negatives),
                                    # p = the fold's training positive rate; also weights the validation loss

    def __post_init__(self):
        if self.criterion not in ("val_loss", "val_f1"):
            raise ValueError(f"criterion must be 'val_loss' or 'val_f1', got {self.criterion!r}")
        if self.val_split not in ("random", "sessions"):
            raise ValueError(f"val_split must be 'random' or 'sessions', got {self.val_split!r}")
        if self.scale not in ("none", "minmax", "auto"):
            raise ValueError(f"scale must be 'none', 'minmax' or 'auto', got {self.scale!r}")
        if self.strategy not in ("vmap", "sequential"):
            raise ValueError(f"strategy must be 'vmap' or 'sequential', got {self.strategy!r}")
        if self.class_weight not in ("none", "balanced"):
            raise ValueError(f"class_weight must be 'none' or 'balanced', got {self.class_weight!r}")
        if self.epoch_driver not in ("auto", "scan", "loop"):
            raise ValueError(f"epoch_driver must be 'auto', 'scan' or 'loop', got {self.epoch_driver!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.batch_size < 2 or self.lr <= 0 or self.max_epochs < 1 or self.patience < 1:
            raise ValueError("batch_size >= 2, lr > 0, max_epochs >= 1 and patience >= 1 are required")

    def replace(self, **kw) -> "TrainConfig":
        return dataclasses.replace(self, **kw)


# Data-side preset: frame rate of the window cache (T = 6 s * fps), the synthetic generator preset,
# and feature groups the preset leaves out. XLA's CPU convolutions cost about the same for 1-16
# channels and scale with the T x F map, so the small presets shrink the map, not the filters:
# 15 frames (2.5 fps) and no face keypoints (33 of 173 columns) make the quick SoNNET ~9x cheaper
# per window than 30 frames x 173 columns (docs/models.md). The paper preset uses everything.
DATA_PRESETS = {
    "tiny": {"fps": 2.5, "synth": "tiny", "drop": ("face",)},
    "quick": {"fps": 2.5, "synth": "quick", "drop": ("face",)},
    "paper": {"fps": 15.0, "synth": "hhcd", "drop": ()},
}


def preset_drop(preset: str, drop=()) -> tuple[str, ...]:
    """The user's dropped groups plus the preset's own (sorted, unique)."""
    if preset not in DATA_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {list(DATA_PRESETS)}")
    return tuple(sorted(set(drop) | set(DATA_PRESETS[preset]["drop"])))

TRAIN_PRESETS = {
    "tiny": TrainConfig(batch_size=16, max_epochs=3, patience=2, eval_batch=64),
    "quick": TrainConfig(lr=1e-3, batch_size=32, max_epochs=20, patience=4, eval_batch=256, prior_bias=True,
                           class_weight="balanced"),
    "paper": TrainConfig(lr=1e-4, batch_size=128, max_epochs=200, patience=10, eval_batch=256),
}


def train_preset(name: str, **overrides) -> TrainConfig:
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {list(TRAIN_PRESETS)}")
    return TRAIN_PRESETS[name].replace(**{k: v for k, v in overrides.items() if v is not None})
