"""What every fold reads: one shared copy of the window arrays and each fold's fitted scaler.

:class:`FoldData` is frozen: it is built once by pure functions (:func:`fold_data` from the arrays,
:func:`with_scalers` for a list of fold plans, :func:`load_fold_data` from a window cache and the
plans) and only read afterwards. A fold's min-max scaler is fitted on its training windows alone
(``train.scaler_fit="all"`` is the reference's switch: every window, the test session's included),
so no test window reaches a scaler by default.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.arch import scaler_shape
from sonnet_jax.config import RunConfig
from sonnet_jax.spec import FeatureSpec


def uses_scaling(run: RunConfig) -> bool:
    """Min-max scaling of the window features (fitted per fold on its training windows)."""
    if run.train.scale == "auto":
        return "tcn" in run.model.name
    return run.train.scale == "minmax"


def scaler_granularity(run: RunConfig) -> str:
    """What a fold's min/max scaler holds: "column" (3, F) or "frame-column" (3, T, F); an unscaled
    run's identity scaler is per column."""
    return run.train.scaler_granularity if uses_scaling(run) else "column"


def fit_minmax(
    x: np.ndarray, idx: np.ndarray, chunk: int = 2048, per_frame: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Min and max over the windows `idx` only (a fold's training windows): per (diner slot, column),
    shape (3, F); with ``per_frame`` per (diner slot, frame, column), shape (3, T, F) (the reference
    TCN's MinMaxScaler on the flattened window)."""
    lo = np.full(x.shape[1:] if per_frame else x.shape[1:2] + x.shape[3:], np.inf, np.float32)
    hi = np.full_like(lo, -np.inf)
    idx = np.sort(idx)
    axes = (0,) if per_frame else (0, 2)
    for i in range(0, len(idx), chunk):
        xb = np.asarray(x[idx[i : i + chunk]])
        lo = np.minimum(lo, xb.min(axis=axes))
        hi = np.maximum(hi, xb.max(axis=axes))
    return lo, hi


@dataclasses.dataclass(frozen=True)
class FoldData:
    """The window arrays (on the device and on the host) and the fitted scalers, by fold id."""

    x: jax.Array  # (N, 3, T, F) float32: target, left, right
    bite: jax.Array  # (N, 2) float32 (zeros where the run drops the bite features)
    y: jax.Array  # (N,) int32
    x_host: np.ndarray  # the windows on the host: scaler fits, memory sizing
    y_host: np.ndarray  # (N,) int32: class weights, prior bias, metrics
    scale: bool  # min-max scaling on (uses_scaling)
    scaler_fit: str  # "train": a fold's training windows; "all": every window (the reference's)
    scaler_shape: tuple  # (3, F) per column, (3, T, F) per (frame, column)
    scalers: Mapping = dataclasses.field(default_factory=lambda: MappingProxyType({}))  # fold id -> (lo, hi)

    def scaler(self, fold_id: int, train_idx) -> tuple[np.ndarray, np.ndarray]:
        """The fold's fitted scaler; fitted now (the same pure fit) for a fold not in ``scalers``."""
        got = self.scalers.get(fold_id)
        return got if got is not None else fit_scaler(self, train_idx)


def fold_data(x, bite, y, run: RunConfig, *, scale: bool | None = None) -> FoldData:
    """FoldData of the arrays, without scalers; ``scale`` defaults to :func:`uses_scaling`."""
    scale = uses_scaling(run) if scale is None else bool(scale)
    y_host = np.asarray(y, np.int32)
    granularity = scaler_granularity(run)
    return FoldData(
        x=jnp.asarray(x),
        bite=jnp.asarray(bite, jnp.float32),
        y=jnp.asarray(y_host),
        x_host=x,
        y_host=y_host,
        scale=scale,
        scaler_fit=run.train.scaler_fit,
        scaler_shape=scaler_shape(granularity, frames=np.shape(x)[2], width=np.shape(x)[3]),
    )


def fit_scaler(data: FoldData, train_idx) -> tuple[np.ndarray, np.ndarray]:
    """A fold's (lo, hi): min-max over its training windows (``scaler_fit="all"``: every window),
    per column or per (frame, column); the identity when the run is unscaled."""
    if not data.scale:
        return np.zeros(data.scaler_shape, np.float32), np.ones(data.scaler_shape, np.float32)
    idx = np.arange(len(data.x_host)) if data.scaler_fit == "all" else np.asarray(train_idx)
    return fit_minmax(data.x_host, idx, per_frame=len(data.scaler_shape) == 3)


def with_scalers(data: FoldData, plans) -> FoldData:
    """``data`` holding the scaler of every plan's fold as well (fitted on its training windows)."""
    new = {p.fold_id: fit_scaler(data, p.train_idx) for p in plans if p.fold_id not in data.scalers}
    if not new:
        return data
    return dataclasses.replace(data, scalers=MappingProxyType({**data.scalers, **new}))


def load_fold_data(windows, spec: FeatureSpec, run: RunConfig, plans) -> FoldData:
    """FoldData of a loaded window cache (sonnet_jax/data/windows.py ``Windows``) and its fold plans."""
    bite = windows.bite if spec.use_bite else np.zeros_like(windows.bite)
    return with_scalers(fold_data(np.ascontiguousarray(windows.x), bite, windows.label, run), plans)
