"""The formulation each conv shape of a run resolved to: recorded in the run directory's config.json
(ops/record.py), and a resume that resolves a shape to another formulation says so."""

from __future__ import annotations

import json
import warnings

import jax
import pytest

from sonnet_jax.data.windows import build_windows
from sonnet_jax.ops import IMPLS, record
from sonnet_jax.ops import conv as C
from sonnet_jax.presets import resolve
from tests.conftest import make_sessions

SETS = {"train.max_epochs": 1, "train.patience": 1, "train.batch_size": 8}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("conv-record") / "sessions"
    make_sessions(root, n_sessions=4, minutes=0.4, no_speaking=())
    return build_windows(root, root.parent / "cache", fps=2.5)


def _conv_warnings(rec):
    return [str(w.message) for w in rec if "resolved to" in str(w.message)]


def test_run_convs_lists_what_conv2d_resolves():
    run, exe = resolve("tiny", "triplet-sonnet", {"exec.conv_impl": "im2col"})
    convs = record.run_convs(run, exe)
    assert convs and {c["resolved"] for c in convs} == {"im2col"}
    for c in convs:
        x_shape, k_shape, stride, dilation, precision = c["args"]
        assert c["shape"] == C.shape_name(x_shape, k_shape, stride, dilation, precision)
    auto = record.resolutions(record.run_convs(run, resolve("tiny", "triplet-sonnet")[1]))
    assert set(auto) == {c["shape"] for c in convs}
    assert set(auto.values()) <= set(IMPLS)
    run_b, exe_b = resolve("tiny", "always-feed")
    assert record.run_convs(run_b, exe_b) == []  # a model without convolutions


@pytest.mark.slow
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="'auto' is 'lax' off CPU: nothing would differ")
def test_a_run_records_its_convs_and_a_resume_that_resolves_otherwise_warns(cache, tmp_path):
    from sonnet_jax.train import runners

    out = tmp_path / "run"
    run, exe = resolve("tiny", "triplet-sonnet", SETS)
    runners.run_loso(cache, run, out, exe, quiet=True)
    first = json.loads((out / "config.json").read_text())[record.KEY]
    assert first == record.resolutions(record.run_convs(run, exe)) and "lax" not in first.values()
    with warnings.catch_warnings(record=True) as rec:  # the same exec: nothing to say
        warnings.simplefilter("always")
        runners.run_loso(cache, run, out, exe, quiet=True)
    assert _conv_warnings(rec) == []
    run2, exe2 = resolve("tiny", "triplet-sonnet", {**SETS, "exec.conv_impl": "lax"})
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        runners.run_loso(cache, run2, out, exe2, quiet=True)  # the same run: resumed (here: already done)
    said = _conv_warnings(rec)
    assert len(said) == len(first), said
    for shape, impl in first.items():
        assert any(f"conv {shape} resolved to {impl!r}" in m and "now to 'lax'" in m for m in said), (shape, said)
    assert set(json.loads((out / "config.json").read_text())[record.KEY].values()) == {"lax"}
