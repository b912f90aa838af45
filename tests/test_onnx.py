"""ONNX export: the graph in ONNX Runtime equals the JAX model and the numpy runtime; backends; no custom ops."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")
onnx = pytest.importorskip("onnx")
pytestmark = pytest.mark.slow  # the module's fixture exports four models (about 20 s on 2 cores)

from sonnet_jax.data.windows import load_windows
from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.models.registry import MODEL_NAMES
from sonnet_jax.runtime import BundleError, Predictor, StreamingPredictor, load_bundle
from sonnet_jax.spec import FeatureSpec
from tests.test_export import jax_proba, make_run, tiny_data  # noqa: F401 (a fixture)


@pytest.fixture(scope="module")
def onnx_bundles(tiny_data, tmp_path_factory):  # noqa: F811
    """One run and one --onnx bundle per model (tiny preset)."""
    _, cache = tiny_data
    root = tmp_path_factory.mktemp("onnx")
    out = {}
    for m in MODEL_NAMES:
        run = make_run(root / f"run-{m}", cache, m)
        out[m] = (run, export_bundle(run, root / f"bundle-{m}", onnx=True))
    return out


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_onnx_equals_jax_and_numpy(onnx_bundles, tiny_data, model):  # noqa: F811
    _, cache = tiny_data
    run, bdir = onnx_bundles[model]
    w, spec = load_windows(cache, FeatureSpec(fps=5.0))
    idx = np.sort(np.random.default_rng(1).choice(len(w), size=16, replace=False))
    x = np.asarray(w.x[idx])
    bite = np.asarray(w.bite[idx]).copy()
    bite[::2, 0] *= 0.2
    pj = jax_proba(run, x, bite)
    b = load_bundle(bdir, expected_spec=spec)
    assert b.has_onnx
    po = Predictor(b, backend="onnx", threads=1)
    pn = Predictor(b, backend="numpy")
    assert po.backend == "onnx" and pn.backend == "numpy"
    assert Predictor(b).backend == "onnx"  # auto: onnxruntime is installed and the bundle has a graph
    p_onnx = po.predict_proba(x[:, 0], x[:, 1], x[:, 2], bite)
    p_np = pn.predict_proba(x[:, 0], x[:, 1], x[:, 2], bite)
    assert np.abs(p_onnx - pj).max() < 1e-5, np.abs(p_onnx - pj).max()
    assert np.abs(p_onnx - p_np).max() < 1e-5
    assert ((pj > 0.02) & (pj < 0.98)).mean() > 0.5 and pj.std() > 1e-3  # not a vacuous comparison
    # one window, and a batch of another size (the batch axis is dynamic)
    one = po.predict_proba(x[0, 0], x[0, 1], x[0, 2], bite[:1])
    assert abs(one[0] - p_onnx[0]) < 1e-6
    if model.startswith("couplet"):  # the target input exists in the graph but does not reach the output
        assert np.allclose(po.predict_proba(x[:, 0] * 0 + 5, x[:, 1], x[:, 2], bite), p_onnx, atol=1e-7)


def test_graph_has_standard_ops_only_and_is_listed(onnx_bundles):
    for _, bdir in onnx_bundles.values():
        m = json.loads((bdir / "manifest.json").read_text())
        assert set(m["files"]) == {"weights.safetensors", "model.onnx"}
        assert m["onnx"]["file"] == "model.onnx" and m["onnx"]["includes_scaler"] is True
        assert m["onnx"]["logit_rel_diff_vs_numpy"] < 1e-4 and m["onnx"]["opset"] == 17
        proto = onnx.load(str(bdir / "model.onnx"))
        onnx.checker.check_model(proto)
        ops = {(n.domain, n.op_type) for n in proto.graph.node}
        assert all(d in ("", "ai.onnx") for d, _ in ops), ops
        assert ("", "Conv") in ops and not proto.functions
        assert [i.name for i in proto.graph.input] == ["target", "left", "right", "bite"]
        assert [o.name for o in proto.graph.output] == ["logit"]


def test_scaled_tcn_graph_holds_the_scaler(onnx_bundles, tiny_data, tmp_path):  # noqa: F811
    """A LOSO Couplet-TCN fold is min-max scaled: the graph must apply the scaler itself."""
    _, cache = tiny_data
    run = make_run(tmp_path / "loso", cache, "couplet-tcn", folds=("01",))
    bdir = export_bundle(run, tmp_path / "b", fold="01", onnx=True)
    b = load_bundle(bdir)
    assert b.scaled and (b.scaler_hi > b.scaler_lo).any()
    w, _ = load_windows(cache)
    x = np.asarray(w.x[:8])
    po = Predictor(b, backend="onnx").predict_proba(x[:, 0], x[:, 1], x[:, 2], w.bite[:8])
    pn = Predictor(b, backend="numpy").predict_proba(x[:, 0], x[:, 1], x[:, 2], w.bite[:8])
    assert np.abs(po - pn).max() < 1e-5 and po.std() > 1e-4


def test_backend_choice_and_errors(onnx_bundles, tmp_path):
    _, with_graph = onnx_bundles["couplet-sonnet"]
    run, _ = onnx_bundles["couplet-sonnet"]
    plain = export_bundle(run, tmp_path / "plain")
    assert not load_bundle(plain).has_onnx
    assert Predictor(plain).backend == "numpy"  # auto without a graph
    with pytest.raises(BundleError, match="no ONNX graph.*--onnx"):
        Predictor(plain, backend="onnx")
    with pytest.raises(ValueError, match="backend must be one of"):
        Predictor(with_graph, backend="tensorrt")
    with pytest.raises(ValueError, match="threads"):
        Predictor(with_graph, backend="onnx", threads=0)
    assert Predictor(with_graph, dtype=np.float64).backend == "numpy"  # the graph is float32
    # the streaming predictor takes the backend too, and decides the same with both
    z = np.random.default_rng(0).normal(100, 30, (int(12 * 15) + 1, 173)).astype(np.float32)
    probs = {}
    for be in ("onnx", "numpy"):
        sp = StreamingPredictor(with_graph, start_time=0.0, backend=be)
        assert sp.predictor.backend == be
        probs[be] = [d.probability for k in range(z.shape[0]) for d in sp.push_frames(k / 15.0, z[k], z[k], z[k])]
    assert len(probs["onnx"]) == 3 and np.allclose(probs["onnx"], probs["numpy"], atol=1e-5)


def test_onnx_graph_is_checksummed(onnx_bundles, tmp_path):
    import shutil

    _, bdir = onnx_bundles["triplet-tcn"]
    bad = shutil.copytree(bdir, tmp_path / "bad")
    data = bytearray((bad / "model.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01
    (bad / "model.onnx").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="model.onnx: checksum mismatch"):
        load_bundle(bad)
