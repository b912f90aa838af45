"""Batched numpy prediction from a bundle: the JAX model's output on the same windows."""
from __future__ import annotations

import os

import numpy as np

from .bundle import Bundle, load_bundle
from .models import sonnet_forward, tcn_forward
from .nn import BN_EPS, sigmoid


class Predictor:
    """``predict_proba(target, left, right, bite)`` for windows at the bundle's fps and layout.

    Diner windows are (B, T, W) (or (T, W) for one window), cleaned (no NaN, see
    ``sonnet_jax.runtime.clean_frames``) and *unscaled*: the bundle's min-max scaler is applied
    here when the model was trained with one. ``bite`` is (B, 2) (time since last bite in s,
    number of bites) as the model saw them in training: no robot factor is applied here (the
    streaming predictor does that).
    """

    def __init__(self, bundle: Bundle | str | os.PathLike, *, expected_spec=None, dtype=np.float32):
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle, expected_spec)
        self.dtype = np.dtype(dtype)
        b = self.bundle
        cast = lambda t: {k: cast(v) if isinstance(v, dict) else np.asarray(v, self.dtype) for k, v in t.items()}
        self._params, self._stats = cast(b.params), cast(b.batch_stats)
        lo = np.asarray(b.scaler_lo, self.dtype)
        self._lo, self._span = lo, np.maximum(np.asarray(b.scaler_hi, self.dtype) - lo, self.dtype.type(1e-6))
        self._eps = float(b.manifest.get("architecture", {}).get("bn_eps", BN_EPS))
        self._pool = b.manifest.get("architecture", {}).get("pool")
        self.triplet = b.model_name.startswith("triplet")

    @property
    def threshold(self) -> float:
        return self.bundle.threshold

    def _window(self, x, name: str, slot: int) -> np.ndarray:
        b = self.bundle
        x = np.asarray(x, self.dtype)
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3 or x.shape[1:] != (b.frames, b.width):
            raise ValueError(f"{name!r} windows must be (B, {b.frames}, {b.width}) (frames at {b.fps:g} fps x "
                             f"features {b.groups}), got {tuple(np.shape(x))}")
        if np.isnan(x).any():
            raise ValueError(f"{name!r} windows contain NaN: clean them first (sonnet_jax.runtime.clean_frames)")
        if b.scaled:
            x = (x - self._lo[slot]) / self._span[slot]
        return x

    def logits(self, target, left, right, bite) -> np.ndarray:
        b = self.bundle
        batch = {"left": self._window(left, "left", 1), "right": self._window(right, "right", 2)}
        B = batch["left"].shape[0]
        if self.triplet:
            batch["target"] = self._window(target, "target", 0)
        elif target is not None:
            self._window(target, "target", 0)  # shape check only: Couplet models ignore it
        bite = np.asarray(bite if bite is not None else np.zeros((B, 2)), self.dtype).reshape(-1, 2)
        if bite.shape[0] != B or any(v.shape[0] != B for v in batch.values()):
            raise ValueError(f"batch sizes differ: diners {[v.shape[0] for v in batch.values()]}, bite {bite.shape[0]}")
        batch["bite"] = bite if b.use_bite else np.zeros_like(bite)
        cfg = b.model_config
        common = dict(gamma=b.gamma, frames=b.frames, width=b.width, use_bite=b.use_bite, triplet=self.triplet,
                      dtype=self.dtype, bite_scale=tuple(cfg.get("bite_scale", (1.0, 1.0))))
        if "sonnet" in b.model_name:
            z = sonnet_forward(self._params, self._stats, batch, pool=self._pool, bn_eps=self._eps, **common)
        else:
            z = tcn_forward(self._params, batch, dilations=cfg["tcn_dilations"], **common)
        return np.asarray(z, np.float64)

    def predict_proba(self, target, left, right, bite) -> np.ndarray:
        """P(feed now) per window, (B,) float64."""
        return sigmoid(self.logits(target, left, right, bite))

    def predict(self, target, left, right, bite) -> np.ndarray:
        """Feed decisions (probability >= the bundle's threshold), (B,) bool."""
        return self.predict_proba(target, left, right, bite) >= self.threshold
