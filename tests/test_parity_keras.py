"""Parity of the JAX models with Keras 3 / keras-tcn given identical weights (inference mode).

Skipped unless the [keras] extra (tensorflow-cpu, keras, keras-tcn) is installed.
"""

import os
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.keras

keras = pytest.importorskip("keras")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from benchmarks import keras_ref  # noqa: E402
from sonnet_jax.models.registry import get_model, model_config  # noqa: E402
from sonnet_jax.ops.conv import ConvSpec  # noqa: E402
from sonnet_jax.spec import FeatureSpec  # noqa: E402


def _perturb(variables, seed):
    """Random values everywhere (biases, BN scale/offset and moving stats included)."""
    rng = np.random.default_rng(seed)

    def f(path, x):
        key = path[-1].key
        if key == "var":
            return jnp.asarray(rng.uniform(0.5, 2.0, x.shape), jnp.float32)
        if key == "scale":
            return jnp.asarray(rng.uniform(0.5, 1.5, x.shape), jnp.float32)
        if key in ("bias", "mean"):
            return jnp.asarray(rng.normal(0, 0.3, x.shape), jnp.float32)
        return x

    return jax.tree_util.tree_map_with_path(f, variables)


def _batch(spec, B=3, seed=0):
    rng = np.random.default_rng(seed)
    b = {k: rng.normal(size=(B, spec.frames, spec.width)).astype(np.float32) for k in ("target", "left", "right")}
    b["bite"] = rng.uniform(0, 3, size=(B, 2)).astype(np.float32)
    return b


SONNET_SPECS = [
    FeatureSpec(groups=("body", "gaze", "headpose", "speaking"), fps=2.5),  # T=15, F=33 (3x3, pool 2)
    FeatureSpec(groups=("gaze", "headpose", "speaking"), fps=2.5),  # F=5: pool 1
    FeatureSpec(groups=("gaze", "headpose"), fps=2.5, use_bite=False),  # F=4: 1x1 kernels, no bite
]


def _sonnet_and_keras(spec, triplet, w):
    """(model, cfg, perturbed variables, batch, the Keras twin's logits on the batch) of a tiny SoNNET
    at width ``w``, the Keras model given the same weights."""
    name = "triplet-sonnet" if triplet else "couplet-sonnet"
    cfg = model_config(name, "tiny", w=w, gamma=3)
    model = get_model(name)
    v = _perturb(model.init(jax.random.PRNGKey(1), cfg, spec), seed=2)
    kmodel = keras_ref.build_keras_sonnet(cfg, spec, triplet)
    keras_ref.jax_to_keras_sonnet(kmodel, v)
    assert kmodel.count_params() == sum(x.size for x in jax.tree_util.tree_leaves(v))
    batch = _batch(spec)
    ref = np.asarray(kmodel(keras_ref.sonnet_inputs(batch, triplet, spec.use_bite), training=False))[:, 0]
    assert np.std(ref) > 1e-3  # non-degenerate outputs
    return model, cfg, v, batch, ref


@pytest.mark.slow
@pytest.mark.parametrize("triplet", [True, False])
@pytest.mark.parametrize("spec", SONNET_SPECS, ids=lambda s: f"F{s.width}")
def test_sonnet_matches_keras(spec, triplet):
    model, cfg, v, batch, ref = _sonnet_and_keras(spec, triplet, w=0.25)
    for impl in ("lax", "im2col"):
        out, _ = model.apply(v, batch, cfg=cfg, spec=spec, train=False, conv=ConvSpec(impl))
        np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5, err_msg=impl)


@pytest.mark.slow
@pytest.mark.parametrize("triplet", [True, False])
def test_sonnet_matches_keras_with_native_winograd(triplet):
    """conv_impl="winograd_native" at 16 channels (w = 0.5), where its native kernels run."""
    from sonnet_jax.ops import onednn

    ok, why = onednn.winograd_native_support()
    if not ok:
        pytest.skip(f"native Winograd conv unavailable: {why}")
    spec = SONNET_SPECS[0]
    model, cfg, v, batch, ref = _sonnet_and_keras(spec, triplet, w=0.5)
    fn = jax.jit(lambda v, b: model.apply(v, b, cfg=cfg, spec=spec, train=False, conv=ConvSpec("winograd_native"))[0])
    assert 'custom_call_target="sonnet_winograd_fwd"' in fn.lower(v, batch).compile().as_text()
    np.testing.assert_allclose(np.asarray(fn(v, batch)), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("triplet", [True, False])
def test_tcn_matches_keras_tcn(triplet):
    pytest.importorskip("tcn")
    name = "triplet-tcn" if triplet else "couplet-tcn"
    spec = FeatureSpec(groups=("body", "gaze"), fps=3.0)  # T=18, F=30
    cfg = model_config(name, "tiny", tcn_filters=6, tcn_kernel=3, tcn_dilations=(1, 2, 4), gamma=3)
    model = get_model(name)
    v = _perturb(model.init(jax.random.PRNGKey(3), cfg, spec), seed=4)
    kmodel = keras_ref.build_keras_tcn(cfg, spec, triplet)
    keras_ref.jax_to_keras_tcn(kmodel, v)
    assert kmodel.count_params() == sum(x.size for x in jax.tree_util.tree_leaves(v))
    batch = _batch(spec, B=4, seed=5)
    ref = np.asarray(kmodel(keras_ref.tcn_inputs(batch, triplet), training=False))[:, 0]
    for impl in ("lax", "im2col"):
        out, _ = model.apply(v, batch, cfg=cfg, spec=spec, train=False, conv=ConvSpec(impl))
        np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5, err_msg=impl)
    assert np.std(ref) > 1e-3
