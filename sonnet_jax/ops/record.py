"""Which formulation each conv shape of a run resolves to: computed before anything is traced for
training (an abstract trace of the model's init, :func:`run_convs`), calibrated where "auto" needs it
(:func:`calibrate_run`) and recorded in the run directory's config.json as ``conv_resolved``
({shape: formulation}, :func:`note_run`); a resume whose resolution differs warns, naming the shape
and both formulations."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import jax

from sonnet_jax.io.atomic import write_json
from sonnet_jax.models.registry import get_model
from sonnet_jax.spec import FeatureSpec

from . import conv, onednn, tuning

KEY = "conv_resolved"  # config.json's field


def run_convs(run, exe) -> list[dict]:
    """The conv calls of ``run``'s model with ``exe``'s conv settings, as conv.recording() lists them
    (one abstract trace of the model's init at the run's feature spec; nothing is computed); [] for a
    model without convolutions (the baselines)."""
    try:
        model = get_model(run.model.name)
    except ValueError:
        return []
    spec = FeatureSpec.from_drop(run.data.drop, fps=run.data.fps)
    cs = conv.ConvSpec(exe.conv_impl, exe.conv_precision)
    with conv.recording() as seen:
        jax.eval_shape(lambda: model.init(jax.random.key(0), run.model, spec, conv=cs))
    return seen


def resolutions(convs: list[dict]) -> dict[str, str]:
    """{shape: formulation} of conv.recording() entries."""
    return {c["shape"]: c["resolved"] for c in convs}


def calibrate_run(run, exe, log=None) -> list[dict]:
    """Before a run is traced: calibrate the paper-size conv shapes of its model that "auto" would look
    up and this machine has no record of (tuning.calibrate_missing: one line each); the records."""
    if exe.conv_impl != "auto" or jax.default_backend() != "cpu" or tuning.calibration_mode() == "0":
        return []
    if not onednn.winograd_native_support()[0]:  # nothing to choose between
        return []
    return tuning.calibrate_missing([c["args"] for c in run_convs(run, exe)], log=log)


def note_run(path: str | Path, run, exe, resuming: bool) -> dict[str, str]:
    """Write ``run``'s {shape: formulation} into ``path``/config.json (field ``conv_resolved``); on a
    resume, warn (UserWarning) for each shape that resolved to another formulation before."""
    cfg_path = Path(path) / "config.json"
    old = json.loads(cfg_path.read_text())
    now = resolutions(run_convs(run, exe))
    before = old.get(KEY)
    if resuming and isinstance(before, dict):
        for shape, impl in now.items():
            if shape in before and before[shape] != impl:
                warnings.warn(
                    f"{cfg_path}: conv {shape} resolved to {before[shape]!r} in the run being resumed, "
                    f"now to {impl!r} (exec.conv_impl={exe.conv_impl}); the results stay comparable "
                    "(every formulation computes the same function) but the speed may differ",
                    stacklevel=2,
                )
    write_json(cfg_path, {**old, KEY: now})
    return now
