"""ONNX export: the graph in ONNX Runtime equals the JAX model and the numpy runtime; backends; no custom ops."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("jax2onnx")
onnx = pytest.importorskip("onnx")
pytestmark = pytest.mark.slow  # the module's fixture exports four models (about 20 s on 2 cores)

from sonnet_jax.data.cache import load_windows
from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.models.registry import MODEL_NAMES
from sonnet_jax.runtime import BundleError, Predictor, StreamingPredictor, load_bundle
from sonnet_jax.runtime.manifest import ONNX_INPUTS as ONNX_IN
from sonnet_jax.spec import FeatureSpec
from tests.run_fixtures import jax_proba, make_run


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


def test_frame_column_scaler_exports_and_runs(tiny_data, tmp_path):  # noqa: F811
    """The reference TCN's per-(frame, column) scaler (train.scaler_granularity=frame-column) goes
    into the bundle as (3, T, W) and both runtimes apply it per frame, as the trainer did."""
    from sonnet_jax.runtime.codec import parse_safetensors
    from sonnet_jax.runtime.manifest import check_tensors

    _, cache = tiny_data
    run = make_run(tmp_path / "run", cache, "triplet-tcn", scaler="frame-column")
    bdir = export_bundle(run, tmp_path / "b", onnx=True)
    w, spec = load_windows(cache, FeatureSpec(fps=5.0))
    b = load_bundle(bdir, expected_spec=spec)
    m = json.loads((bdir / "manifest.json").read_text())
    assert m["scaler"]["granularity"] == "frame-column" and b.scaled
    assert b.scaler_lo.shape == (3, spec.frames, spec.width) == b.scaler_hi.shape
    assert (np.ptp(b.scaler_lo, axis=1) > 0).any(), "per-frame minima all equal: the test would be vacuous"
    x = np.asarray(w.x[:12])
    bite = np.asarray(w.bite[:12])
    pj = jax_proba(run, x, bite)
    pn = Predictor(b, backend="numpy").predict_proba(x[:, 0], x[:, 1], x[:, 2], bite)
    po = Predictor(b, backend="onnx").predict_proba(x[:, 0], x[:, 1], x[:, 2], bite)
    assert np.abs(pn - pj).max() < 1e-5 and np.abs(po - pj).max() < 1e-5 and pj.std() > 1e-4
    # the same weights with the scaler collapsed per column give other probabilities
    b.scaler_lo, b.scaler_hi = b.scaler_lo.min(axis=1), b.scaler_hi.max(axis=1)
    assert np.abs(Predictor(b, backend="numpy").predict_proba(x[:, 0], x[:, 1], x[:, 2], bite) - pn).max() > 1e-4
    # a manifest that says "column" does not fit (3, T, W) scaler tensors
    flat, _ = parse_safetensors((bdir / "weights.safetensors").read_bytes(), bdir / "weights.safetensors")
    m["scaler"]["granularity"] = "column"
    with pytest.raises(BundleError, match=r"scaler/lo is \(3, \d+, \d+\), the model config implies \(3, \d+\)"):
        check_tensors(flat, m, b.config, bdir / "weights.safetensors")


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


# ----------------------------------------------------------------------------------------- graph integrity


def _resigned(src, dst, graph: bytes):
    """A copy of bundle ``src`` with ``graph`` as its model.onnx and the manifest re-signed (sha256,
    size, digest recomputed: what anyone can do)."""
    import shutil

    from sonnet_jax.runtime.manifest import file_sha256, manifest_digest

    shutil.copytree(src, dst)
    (dst / "model.onnx").write_bytes(graph)
    m = json.loads((dst / "manifest.json").read_text())
    m["files"]["model.onnx"] = {"sha256": file_sha256(dst / "model.onnx"), "bytes": len(graph)}
    m["manifest_sha256"] = manifest_digest(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _constant_feed_graph(frames: int, width: int) -> bytes:
    """The bundle's interface, but logit = 10 (p = 0.99995: always "feed") whatever the inputs."""
    from onnx import TensorProto, helper, numpy_helper

    diners = ("target", "left", "right")
    ins = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["B", frames, width]) for n in diners]
    ins.append(helper.make_tensor_value_info("bite", TensorProto.FLOAT, ["B", 2]))
    out = helper.make_tensor_value_info("logit", TensorProto.FLOAT, ["B"])
    nodes = [
        helper.make_node("MatMul", ["bite", "zeros"], ["z0"]),
        helper.make_node("Add", ["z0", "ten"], ["logit"]),
    ]
    inits = [numpy_helper.from_array(np.zeros(2, np.float32), "zeros")]
    inits.append(numpy_helper.from_array(np.float32(10.0), "ten"))
    g = helper.make_graph(nodes, "feed", ins, [out], inits)
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def _with_nonfinite(graph: bytes, value: float, *, constant: bool = False) -> bytes:
    from onnx import helper, numpy_helper

    proto = onnx.load_from_string(graph)
    if constant:  # a NaN hidden in a Constant node feeding an Add with 0 * it (not an initialiser)
        t = numpy_helper.from_array(np.array([value], np.float32), "c")
        proto.graph.node.insert(0, helper.make_node("Constant", [], ["hidden_c"], value=t))
        return proto.SerializeToString()
    init = max(proto.graph.initializer, key=lambda t: int(np.prod(t.dims)))  # the largest weight tensor
    a = numpy_helper.to_array(init).copy()
    a.flat[a.size // 2] = value
    init.CopyFrom(numpy_helper.from_array(a, init.name))
    return proto.SerializeToString()


def _one_line_refusal(bdir, match, backend="onnx"):
    with pytest.raises(BundleError, match=match) as e:
        Predictor(bdir, backend=backend)
    msg = str(e.value)
    assert "\n" not in msg and str(bdir) in msg, msg
    return msg


def test_good_graph_passes_the_load_check(onnx_bundles):
    from sonnet_jax.runtime.graph import CHECK_TOL, CHECK_WINDOWS, check_windows, graph_tensor_problem

    for _, bdir in onnx_bundles.values():
        b = load_bundle(bdir)
        assert graph_tensor_problem(b.onnx_bytes) is None
        po, pn = Predictor(b, backend="onnx"), Predictor(b, backend="numpy")
        # inside the load check's floor on every window it draws (fresh random ones each load, and
        # windows beyond the features' range, where float32 rounding grows: about 1e-5 relative here)
        assert po.graph_check_error < CHECK_TOL
        x = check_windows(b)
        zn = pn.logits(*x)
        # the manifest carries the numpy forward's logits on the check windows, and the graph matches them
        rec = np.asarray(b.manifest["onnx"]["check_logits"])
        assert rec.shape == (CHECK_WINDOWS,) and np.allclose(rec, zn, rtol=1e-5, atol=1e-5)
        assert np.allclose(po.logits(*x), zn, rtol=1e-5, atol=1e-5) and zn.std() > 1e-3  # windows that tell apart


def test_load_check_tolerance_follows_the_models_float32_rounding(onnx_bundles, monkeypatch):
    """The graph is compared with the float64 numpy forward; it may differ from it by CHECK_TOL, or
    by CHECK_MARGIN times the float32 numpy forward's own difference where that is larger (a deep
    untrained model on pixel-scale inputs rounds that much). Simulated: the float32 forward rounds
    by a relative ``noise`` and the graph's logits are off by ``off``."""
    import sonnet_jax.runtime.predictor as P
    from sonnet_jax.runtime.graph import CHECK_MARGIN, CHECK_TOL

    b = load_bundle(onnx_bundles["couplet-sonnet"][1])
    true_forward, true_run = P.forward, P.Predictor._run_onnx

    def check(noise, off):
        def forward(params, stats, batch, cfg, spec, dtype=np.float32):
            z = np.asarray(true_forward(params, stats, batch, cfg, spec, dtype), np.float64)
            return z + noise * (1 + np.abs(z)) if np.dtype(dtype) == np.float32 else z

        monkeypatch.setattr(P, "forward", forward)
        monkeypatch.setattr(P.Predictor, "_run_onnx", lambda self, x: (z := true_run(self, x)) + off * (1 + np.abs(z)))
        try:
            return Predictor(b, backend="onnx").graph_check_error
        except BundleError as e:
            assert "does not compute the bundle's model" in str(e)
            return None

    assert check(0.0, 0.3 * CHECK_TOL) is not None
    assert check(0.0, 3 * CHECK_TOL) is None  # an exact float32 forward leaves the graph CHECK_TOL
    noise = 5 * CHECK_TOL
    assert check(noise, 0.5 * CHECK_MARGIN * noise) is not None  # a float32 forward that rounds this much
    assert check(noise, 2 * CHECK_MARGIN * noise) is None


def test_swapped_graph_is_refused(onnx_bundles, tiny_data, tmp_path):  # noqa: F811
    _, cache = tiny_data
    _, target = onnx_bundles["couplet-sonnet"]
    # another model's graph (same interface), and the same model from another seed's export
    other_model = load_bundle(onnx_bundles["couplet-tcn"][1]).onnx_bytes
    run2 = make_run(tmp_path / "run-seed1", cache, "couplet-sonnet", seed=1)
    other_seed = load_bundle(export_bundle(run2, tmp_path / "seed1", onnx=True)).onnx_bytes
    for name, graph in (("model", other_model), ("seed", other_seed)):
        bad = _resigned(target, tmp_path / f"swap-{name}", graph)
        assert load_bundle(bad).has_onnx  # checksums agree: only running it tells
        for backend in ("onnx", "auto"):
            _one_line_refusal(bad, "model.onnx: the ONNX graph does not compute the bundle's model", backend)
        assert Predictor(bad, backend="numpy").backend == "numpy"  # the weights themselves are fine
        with pytest.raises(BundleError, match="does not compute"):
            StreamingPredictor(bad, backend="onnx")


def _feeds_above(graph: bytes, level: float, shift: float = 30.0) -> bytes:
    """The bundle's own graph plus ``shift * [max(target) > level]`` on its logit: the same model
    wherever every frame value stays below ``level``, feeding beyond it."""
    from onnx import helper, numpy_helper

    proto = onnx.load_from_string(graph)
    for node in proto.graph.node:
        node.output[:] = ["logit_raw" if o == "logit" else o for o in node.output]
    proto.graph.initializer.extend(
        [
            numpy_helper.from_array(np.float32(level), "trigger_level"),
            numpy_helper.from_array(np.float32(shift), "shift"),
        ]
    )
    proto.graph.node.extend(
        [
            helper.make_node("ReduceMax", ["target"], ["target_max"], axes=[1, 2], keepdims=0),
            helper.make_node("Greater", ["target_max", "trigger_level"], ["above"]),
            helper.make_node("Cast", ["above"], ["above_f"], to=onnx.TensorProto.FLOAT),
            helper.make_node("Mul", ["above_f", "shift"], ["bump"]),
            helper.make_node("Add", ["logit_raw", "bump"], ["logit"]),
        ]
    )
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


@pytest.mark.parametrize("model,level", [("triplet-sonnet", 1500.0), ("triplet-tcn", 1500.0), ("triplet-sonnet", 4e4)])
def test_graph_that_changes_beyond_the_feature_range_is_refused(onnx_bundles, tmp_path, model, level):
    """A re-signed graph equal to the model on every input within the features' range (the fixed check
    windows) but adding 30 to the logit where a target frame value exceeds ``level`` is refused at
    load: the range windows reach beyond the range."""
    import dataclasses

    from sonnet_jax.runtime.graph import check_windows

    _, target = onnx_bundles[model]
    b = load_bundle(target)
    graph = _feeds_above(b.onnx_bytes, level)
    fixed = check_windows(b)
    assert fixed[0].max() < level  # the windows in the range do not set it off: the old check passed it
    raw = Predictor.__new__(Predictor)  # the edited graph is the model where values stay below the level
    raw.bundle = dataclasses.replace(b, onnx_bytes=graph)
    raw.dtype = np.dtype(np.float32)
    sess = raw._onnx_session(None)
    feeds = dict(zip(ONNX_IN, fixed))
    z_edit = sess.run(None, feeds)[0]
    z_good = Predictor(b, backend="onnx").logits(*fixed)
    assert np.allclose(z_edit, z_good, atol=1e-5)
    feeds["target"] = feeds["target"] + np.float32(level)
    assert np.all(sess.run(None, feeds)[0] > Predictor(b, backend="numpy").logits(*feeds.values()) + 29)
    bad = _resigned(target, tmp_path / "feeds-above", graph)
    _one_line_refusal(bad, "does not compute the bundle's model")


def test_range_windows_cover_the_feature_range_and_beyond(onnx_bundles, tiny_data, tmp_path):  # noqa: F811
    """Per slot and column, the range windows reach from below the scaler's min to far above its max
    (unscaled bundles: the pixel range 0..200 and beyond), bite features included."""
    from sonnet_jax.runtime.graph import CHECK_REACH, check_windows, range_windows

    _, cache = tiny_data
    run = make_run(tmp_path / "loso", cache, "couplet-tcn", folds=("01",))
    scaled = load_bundle(export_bundle(run, tmp_path / "b", fold="01", onnx=True))
    unscaled = load_bundle(onnx_bundles["triplet-sonnet"][1])
    assert scaled.scaled and not unscaled.scaled
    for b in (scaled, unscaled):
        lo = np.asarray(b.scaler_lo, np.float64) if b.scaled else np.zeros((3, b.inputs.width))
        hi = np.asarray(b.scaler_hi, np.float64) if b.scaled else np.full((3, b.inputs.width), 200.0)
        span = np.maximum(hi - lo, 1.0)
        *xs, bite = range_windows(b)
        assert bite.shape == (len(CHECK_REACH), 2) and bite[:, 0].max() > 120 * CHECK_REACH[-1] / 2
        for d, x in enumerate(xs):
            assert x.shape == (len(CHECK_REACH), b.inputs.frames, b.inputs.width)
            top = x.max(axis=(1, 2)) - hi[d].max()
            assert np.all(np.diff(top) > 0) and top[0] > 0  # every window beyond the range, each further
            far = 0.5 * CHECK_REACH[-1] * span[d]  # the last window: every column far above and far below
            assert np.all(x[-1].max(axis=0) > hi[d] + far) and np.all(x[-1].min(axis=0) < lo[d] - far)
        *ys, _ = check_windows(b)
        for d, y in enumerate(ys):
            assert np.all(y >= lo[d] - 1e-3) and np.all(y <= hi[d] + np.maximum(1.0, hi[d] - lo[d]) + 1e-3)


def test_constant_feed_graph_is_refused(onnx_bundles, tmp_path):
    _, target = onnx_bundles["triplet-sonnet"]
    b = load_bundle(target)
    graph = _constant_feed_graph(b.inputs.frames, b.inputs.width)
    bad = _resigned(target, tmp_path / "feed", graph)
    import dataclasses

    raw = Predictor.__new__(Predictor)  # what the graph alone would do: feed on every window
    raw.bundle = dataclasses.replace(b, onnx_bytes=graph)
    raw.dtype = np.dtype(np.float32)
    sess = raw._onnx_session(None)
    shape = (3, b.inputs.frames, b.inputs.width)
    z = sess.run(None, {k: np.zeros(shape if k != "bite" else (3, 2), np.float32) for k in ONNX_IN})
    assert np.allclose(z[0], 10.0)
    _one_line_refusal(bad, "does not compute the bundle's model")


def test_non_finite_graph_tensors_are_refused(onnx_bundles, tmp_path):
    _, target = onnx_bundles["couplet-tcn"]
    graph = load_bundle(target).onnx_bytes
    for i, (value, constant) in enumerate(((np.nan, False), (np.inf, False), (np.nan, True))):
        bad = _resigned(target, tmp_path / f"nan{i}", _with_nonfinite(graph, value, constant=constant))
        with pytest.raises(BundleError, match=r"model.onnx: the ONNX graph is refused: .*non-finite") as e:
            load_bundle(bad)  # refused at load, whatever the backend
        assert "\n" not in str(e.value) and str(bad) in str(e.value)
        assert ("Constant node" in str(e.value)) == constant


def test_graph_tensor_scan(onnx_bundles):
    """The scan (no onnx package) reads the tensors onnx itself reads; external data and junk are refused."""
    from onnx import numpy_helper

    from sonnet_jax.runtime.graph import graph_tensor_problem

    graph = load_bundle(onnx_bundles["triplet-tcn"][1]).onnx_bytes
    proto = onnx.load_from_string(graph)
    assert len(proto.graph.initializer) > 5
    for half in (np.float16, np.float64):  # other float types, stored as raw bytes or typed fields
        p2 = onnx.load_from_string(graph)
        p2.graph.initializer.append(numpy_helper.from_array(np.array([1.0, np.inf], half), "extra"))
        assert "'extra'" in graph_tensor_problem(p2.SerializeToString())
        p2.graph.initializer[-1].CopyFrom(numpy_helper.from_array(np.array([1.0, 2.0], half), "extra"))
        assert graph_tensor_problem(p2.SerializeToString()) is None
    p3 = onnx.load_from_string(graph)
    t = p3.graph.initializer[0]
    t.data_location = onnx.TensorProto.EXTERNAL
    t.ClearField("raw_data")
    e = t.external_data.add()
    e.key, e.value = "location", "../../etc/passwd"
    assert "external data" in graph_tensor_problem(p3.SerializeToString())
    assert graph_tensor_problem(b"\xff" * 40).startswith("not an ONNX model")
