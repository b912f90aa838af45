"""The Keras 3 / TensorFlow reference case: one fold's epoch of S steps with ``model.fit``, the way the
reference pipeline trained (folds one after another), same layer sizes as the project's model
(benchmarks/keras_ref.py). Optional: needs the ``[keras]`` extra (tensorflow, keras, keras-tcn).

Result fields (report.json's ``keras`` list): ``case``, ``label``, ``batch``, ``first_fit_s`` (the
first fit traces: never a timing), ``build_and_trace_s``, ``call_s``, ``epoch_s`` (median),
``windows_per_s``, ``params``, ``peak_rss_bytes``, ``keras`` (version).
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict

import numpy as np

from benchmarks.cases import SHAPES, KerasCase
from benchmarks.loso_case import RandomWindows, reps_within
from benchmarks.machine import peak_rss_bytes, reset_peak_rss


def keras_status() -> dict:
    """Which optional Keras parts are importable (without importing TensorFlow twice)."""
    st = {}
    for mod in ("tensorflow", "keras", "tcn"):
        try:
            m = __import__(mod)
            st[mod] = getattr(m, "__version__", "installed")
        except Exception as e:  # noqa: BLE001 - any import failure means "missing"
            st[mod] = None
            st[f"{mod}_error"] = f"{type(e).__name__}: {e}"[:200]
    return st


def needs(kc: KerasCase) -> tuple[str, ...]:
    """The optional modules case `kc` imports."""
    return ("tensorflow", "keras") + (("tcn",) if "tcn" in kc.model else ())


def run_keras_case(kc: KerasCase, data: RandomWindows, deadline: float | None = None) -> dict:
    """One fold's epoch of S steps with keras `fit` (the reference's way), median of reps after a warm-up fit."""
    os.environ.setdefault("KERAS_BACKEND", "tensorflow")
    import keras

    from benchmarks import keras_ref
    from sonnet_jax.models.registry import model_config

    cfg = model_config(kc.model, SHAPES[kc.shapes]["preset"])
    triplet = kc.model.startswith("triplet")
    B, S = data.batch, kc.steps
    rng = np.random.default_rng(1)
    idx = rng.integers(0, data.x.shape[0], size=S * B)
    xb = data.x[idx]
    batch = {"target": xb[:, 0], "left": xb[:, 1], "right": xb[:, 2], "bite": data.bite[idx]}
    y = data.y[idx].astype(np.float32)[:, None]
    reset_peak_rss()
    t0 = time.perf_counter()
    if "sonnet" in kc.model:
        model = keras_ref.build_keras_sonnet(cfg, data.spec, triplet=triplet)
        xs = keras_ref.sonnet_inputs(batch, triplet=triplet, use_bite=data.spec.use_bite)
    else:
        model = keras_ref.build_keras_tcn(cfg, data.spec, triplet=triplet)
        xs = keras_ref.tcn_inputs(batch, triplet=triplet, use_bite=data.spec.use_bite)
    # the reference's Keras (2.x era) ran without XLA: jit_compile=False
    model.compile(
        optimizer=keras.optimizers.Adam(1e-4), loss=keras.losses.BinaryCrossentropy(from_logits=True), jit_compile=False
    )

    def fit():
        t = time.perf_counter()
        model.fit(xs, y, batch_size=B, epochs=1, shuffle=False, verbose=0)
        return time.perf_counter() - t

    t_first = fit()
    build_s = time.perf_counter() - t0
    times = [fit() for _ in range(max(1, reps_within(kc.reps, t_first, deadline)))]  # the first fit traces
    t = float(np.median(times))
    out = {
        "case": asdict(kc),
        "label": f"{kc.model} {kc.shapes} keras3-tf sequential",
        "batch": B,
        "first_fit_s": t_first,
        "build_and_trace_s": build_s,
        "call_s": times,
        "epoch_s": t,
        "windows_per_s": S * B / t,
        "params": int(model.count_params()),
        "peak_rss_bytes": peak_rss_bytes(),
        "keras": keras.__version__,
    }
    keras.backend.clear_session()
    return out
