"""Winograd convolutions against lax.conv_general_dilated: the native kernels (conv_impl="winograd_native")
and the pure-XLA comparison of the benchmarks (benchmarks/xla_winograd.py): forward, input and kernel
gradients for every conv shape the models use, under vmap; the calibration "auto" reads and the
explicit step that writes it."""

import json
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from benchmarks import xla_winograd as W
from sonnet_jax.cli import env as E
from sonnet_jax.hostenv import cpu_flags
from sonnet_jax.models.registry import get_model, model_config
from sonnet_jax.ops import calibration as CAL
from sonnet_jax.ops import conv as C
from sonnet_jax.ops import onednn, tuning
from sonnet_jax.spec import FeatureSpec
from tests.marks import needs_native_winograd as needs_native
from tests.marks import needs_onednn

_NATIVE_OK, _NATIVE_WHY = onednn.winograd_native_support()

TOL = 2e-5  # max |error| / max |reference|: fp32 rounding of F(4x4) and F(6x6, 3x3)'s transforms (F(2x2) is ~1e-7)


def _ref(x, k, stride, padding, dilation):
    return lax.conv_general_dilated(
        x,
        k,
        stride,
        padding.upper(),
        rhs_dilation=dilation,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=lax.Precision.HIGHEST,
    )


def _close(got, ref, what):
    got, ref = np.asarray(got), np.asarray(ref)
    assert got.shape == ref.shape, what
    err = np.max(np.abs(got - ref)) / max(np.max(np.abs(ref)), 1e-30)
    assert err < TOL, f"{what}: relative error {err:.2e}"


def _xla_winograd(padding):
    return lambda x, k: W.conv3x3(x, k, padding, remat=False)


def _parity(x_shape, k_shape, stride=(1, 1), padding="same", dilation=(1, 1), seed=0, impl="winograd_native"):
    """``impl`` a conv impl name (through conv2d) or a function (x, k) -> y."""
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
    k = jnp.asarray(rng.normal(size=k_shape) / np.sqrt(np.prod(k_shape[:3])), jnp.float32)
    ref = _ref(x, k, stride, padding, dilation)
    g = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)

    def loss(f):
        return lambda x, k: jnp.vdot(f(x, k), g)

    ours = impl if callable(impl) else partial(C.conv2d, stride=stride, padding=padding, dilation=dilation, impl=impl)
    what = f"{x_shape} * {k_shape} stride {stride} {padding} dilation {dilation}"
    _close(ours(x, k), ref, "forward " + what)
    rx, rk = jax.grad(loss(lambda x, k: _ref(x, k, stride, padding, dilation)), (0, 1))(x, k)
    gx, gk = jax.jit(jax.grad(loss(ours), (0, 1)))(x, k)
    _close(gx, rx, "input gradient " + what)
    _close(gk, rk, "kernel gradient " + what)


@pytest.mark.parametrize("m", W.TILES)
def test_transforms_are_exact_in_1d(m):
    """A^T [(G g) * (B^T d)] is the correlation of d with g, in float64 (the matrices, not fp32 rounding)."""
    BT, G, AT = W.matrices(m)
    rng = np.random.default_rng(m)
    for _ in range(5):
        d, g = rng.normal(size=m + 2), rng.normal(size=3)
        want = np.array([d[i : i + 3] @ g for i in range(m)])
        np.testing.assert_allclose(AT @ ((G @ g) * (BT @ d)), want, rtol=1e-12, atol=1e-12)


def test_bad_inputs_are_refused():
    x = jnp.zeros((1, 5, 5, 2))
    with pytest.raises(ValueError, match="tile"):
        W.conv3x3(x, jnp.zeros((3, 3, 2, 2)), m=3)
    with pytest.raises(ValueError, match="channel"):
        W.conv3x3(x, jnp.zeros((3, 3, 4, 2)))
    with pytest.raises(ValueError, match="3x3"):
        W.conv3x3(x, jnp.zeros((5, 5, 2, 2)))


def _model_convs(name, preset, spec, **over):
    """Every conv the model calls, as (x shape, kernel shape, stride, padding, dilation), batch 2."""
    seen = []
    real = C.conv2d

    def spy(x, kernel, bias=None, *, stride=1, padding="same", dilation=1, impl="auto", precision="float32"):
        seen.append((x.shape, kernel.shape, C._pair(stride), padding, C._pair(dilation)))
        return real(x, kernel, bias, stride=stride, padding=padding, dilation=dilation, impl="lax")

    cfg = model_config(name, preset, **over)
    model = get_model(name)
    B = 2
    z = jnp.zeros((B, spec.frames, spec.width), jnp.float32)
    batch = {"target": z, "left": z, "right": z, "bite": jnp.zeros((B, 2), jnp.float32)}
    try:
        C.conv2d = spy
        v = jax.eval_shape(lambda: model.init(jax.random.PRNGKey(0), cfg, spec))
        seen.clear()
        jax.eval_shape(lambda v: model.apply(v, batch, cfg=cfg, spec=spec, train=False), v)
    finally:
        C.conv2d = real
    return sorted(set(seen), key=str)


PAPER = FeatureSpec()  # T = 90, F = 173
QUICK = FeatureSpec(groups=("body", "gaze", "headpose", "speaking"), fps=2.5)  # T = 15, F = 33
_SLOW = pytest.mark.slow
MODEL_CASES = [
    ("triplet-sonnet", "tiny", QUICK, {}),
    pytest.param("couplet-sonnet", "quick", QUICK, {}, marks=_SLOW),
    pytest.param("triplet-sonnet", "quick", QUICK, {"w": 1.0}, marks=_SLOW),  # 32 channels at the quick window
    # the small-input rules: F = 5 -> pool 1; F = 4 -> 1x1 kernels (not Winograd's: they fall back)
    pytest.param(
        "triplet-sonnet", "tiny", FeatureSpec(groups=("gaze", "headpose", "speaking"), fps=2.5), {}, marks=_SLOW
    ),
    pytest.param(
        "triplet-sonnet", "tiny", FeatureSpec(groups=("gaze", "headpose"), fps=2.5, use_bite=False), {}, marks=_SLOW
    ),
    pytest.param("triplet-tcn", "tiny", QUICK, {}, marks=_SLOW),  # k x 1 temporal convs: fall back
]


@pytest.mark.parametrize("name,preset,spec,over", MODEL_CASES, ids=lambda c: getattr(c, "width", c))
def test_every_model_conv_matches_lax(name, preset, spec, over):
    """Every conv of the model under the XLA Winograd where it applies (3x3 stride 1), and under
    conv_impl="winograd_native" (native where it fits, the fallback elsewhere) where it runs here."""
    convs = _model_convs(name, preset, spec, **over)
    assert convs, "no conv seen"
    if name.endswith("sonnet") and spec.width > 4:
        assert any(W.applicable(k, s, d) for _, k, s, _, d in convs)  # the case exercises Winograd itself
    for i, (xs, ks, s, p, d) in enumerate(convs):
        if W.applicable(ks, s, d):
            _parity(xs, ks, s, p, d, seed=i, impl=_xla_winograd(p))
        if _NATIVE_OK:
            _parity(xs, ks, s, p, d, seed=i)


@pytest.mark.parametrize("hw", [(1, 1), (2, 3), (3, 3), (7, 5), (9, 13)])
@pytest.mark.parametrize("padding", ["same", "valid"])
def test_edge_sizes_both_paddings(hw, padding):
    if padding == "valid" and min(hw) < 3:
        pytest.skip("empty output")
    _parity((2,) + hw + (3,), (3, 3, 3, 4), padding=padding, impl=_xla_winograd(padding))


@pytest.mark.slow
@pytest.mark.parametrize("m", W.TILES)
def test_both_tile_sizes_with_and_without_remat(m):
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 11, 14, 5)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 5, 6)), jnp.float32)
    _close(W.conv3x3(x, k, "same", m), _ref(x, k, (1, 1), "same", (1, 1)), f"F({m})")
    g = jax.grad(lambda x, k: jnp.sum(jnp.sin(W.conv3x3(x, k, "valid", m, remat=True))), (0, 1))(x, k)
    h = jax.grad(lambda x, k: jnp.sum(jnp.sin(W.conv3x3(x, k, "valid", m, remat=False))), (0, 1))(x, k)
    r = jax.grad(lambda x, k: jnp.sum(jnp.sin(_ref(x, k, (1, 1), "valid", (1, 1)))), (0, 1))(x, k)
    for a, b, c in zip(g, h, r):
        _close(a, c, "remat")
        _close(b, c, "no remat")


def _prims(fn, *args):
    """Names (and dot batch sizes) of the primitives in fn's jaxpr, sub-jaxprs included."""
    out = []

    def walk(jaxpr):
        for e in jaxpr.eqns:
            out.append(e.primitive.name)
            if e.primitive.name == "dot_general":
                (_, _), (lb, _) = e.params["dimension_numbers"]
                out.append(("dot_batch", tuple(e.invars[0].aval.shape[i] for i in lb)))
            for p in e.params.values():
                for sub in p if isinstance(p, (list, tuple)) else [p]:
                    if hasattr(sub, "jaxpr"):
                        walk(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)
                    elif hasattr(sub, "eqns"):
                        walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return out


@pytest.mark.slow
def test_vmap_over_folds_is_batched_gemms():
    """Per-fold kernels under vmap: each fold's result equals its own conv, and the program is GEMMs with
    the fold and the 36 transform points as batch dims (no grouped convolution)."""
    F = 3
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 4)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(F, 3, 3, 4, 5)), jnp.float32)
    g = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 5)), jnp.float32)

    def loss(impl):
        f = _xla_winograd("same") if impl == "winograd" else partial(C.conv2d, impl=impl)
        return lambda x, k, g: jnp.vdot(f(x, k), g)

    vy = jax.vmap(_xla_winograd("same"))(x, k)
    vg = jax.vmap(jax.grad(loss("winograd"), (0, 1)))(x, k, g)
    gv = jax.grad(lambda x, k: jnp.sum(jax.vmap(loss("winograd"))(x, k, g)), (0, 1))(x, k)
    for f in range(F):
        _close(vy[f], _ref(x[f], k[f], (1, 1), "same", (1, 1)), f"fold {f} forward")
        rx, rk = jax.grad(loss("lax"), (0, 1))(x[f], k[f], g[f])
        for got in (vg, gv):
            _close(got[0][f], rx, f"fold {f} input gradient")
            _close(got[1][f], rk, f"fold {f} kernel gradient")
    prims = _prims(jax.vmap(jax.grad(loss("winograd"), (0, 1))), x, k, g)
    assert "conv_general_dilated" not in prims
    assert ("dot_batch", (F, 36)) in prims or ("dot_batch", (36, F)) in prims
    # shared weights (only x batched) work too
    sy = jax.vmap(lambda x: _xla_winograd("same")(x, k[0]))(x)
    _close(sy[1], _ref(x[1], k[0], (1, 1), "same", (1, 1)), "shared kernel")


# ---------------------------------------------------------------------------------------------
# "auto" reads this machine's calibration; only an explicit step (env --calibrate, plan, loso) writes it


def _plant(tmp_path, monkeypatch, records, fp=None):
    path = tmp_path / "calib.json"
    path.write_text(json.dumps({fp or CAL.fingerprint(): records}))
    monkeypatch.setattr(CAL, "calibration_path", lambda: path)
    return path


GOOD = {"choice": "winograd_native", "baseline": "onednn", "times": {"onednn": 2.0, "winograd_native": 1.0}, "batch": 8}
BAD_RECORDS = {  # what a damaged or hand-edited calibration file may hold in place of a record
    "list": [1, 2],
    "string": "winograd_native",
    "times-list": {"choice": "winograd_native", "baseline": "onednn", "times": [1.0, 2.0], "batch": 8},
    "time-string": {
        "choice": "winograd_native",
        "baseline": "onednn",
        "times": {"onednn": "2.0", "winograd_native": 1.0},
        "batch": 8,
    },
}


@pytest.mark.parametrize("bad", sorted(BAD_RECORDS))
def test_bad_calibration_records_are_ignored_with_one_warning(tmp_path, monkeypatch, bad):
    """A record that does not fit the schema is skipped by `env` and by "auto" (the paper-size conv
    path) with one warning naming the file; the other records are still used."""
    key = CAL.shape_key((90, 173), 64, 64)
    monkeypatch.setattr(CAL, "_warned", set())
    path = _plant(tmp_path, monkeypatch, {key: BAD_RECORDS[bad], CAL.shape_key((90, 173), 32, 32): GOOD})
    with pytest.warns(UserWarning) as got:
        lines = E.winograd_lines()
        choice, why = C.auto_choice((3, 3, 64, 64), 1, "float32", (1, 90, 173, 64))
    msgs = [str(w.message) for w in got if "calibration" in str(w.message)]
    assert len(msgs) == 1 and str(path) in msgs[0] and "1 record(s) ignored" in msgs[0], msgs
    assert choice is None and "not calibrated" in why  # the bad record is as good as none
    assert any("90x173:32->32 -> winograd_native" in line for line in lines)  # the good one still counts
    assert CAL.load_calibration() == {CAL.shape_key((90, 173), 32, 32): GOOD}


def _within(seconds, fn):
    """fn()'s result, or AssertionError when it blocks longer than ``seconds`` (a daemon thread)."""
    import threading

    out = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"blocked for more than {seconds} s"
    return out[0]


def test_a_fifo_in_place_of_the_calibration_file_never_blocks(tmp_path, monkeypatch):
    import os

    monkeypatch.setattr(CAL, "_warned", set())
    path = tmp_path / "calib.json"
    os.mkfifo(path)
    monkeypatch.setattr(CAL, "calibration_path", lambda: path)
    with pytest.warns(UserWarning, match=f"{path}: not a regular file"):
        assert _within(10, CAL.load_calibration) == {}
        _within(10, E.winograd_lines)
    times = {"onednn": 2.0, "winograd_native": 1.0}
    rec = _within(10, lambda: CAL.store_calibration((6, 7), 32, 32, times, "onednn", 1))  # replaces it
    assert path.is_file() and CAL.load_calibration() == {CAL.shape_key((6, 7), 32, 32): rec}


def _no_timing(monkeypatch):
    """Record every subprocess start and every timing; returns the list."""
    import subprocess

    calls = []
    monkeypatch.setattr(subprocess, "run", lambda cmd, **kw: calls.append(("subprocess", cmd)))
    monkeypatch.setattr(subprocess, "Popen", lambda cmd, **kw: calls.append(("subprocess", cmd)))
    monkeypatch.setattr(tuning, "calibrate", lambda *a, **kw: calls.append(("calibrate", a)))
    return calls


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the calibrated choice is for CPU")
@pytest.mark.parametrize("mode", ["auto", "1"])
def test_tracing_a_paper_size_conv_without_a_record_times_nothing(tmp_path, monkeypatch, mode):
    """conv_impl="auto" at a paper-size 3x3 shape this machine has no calibration of: tracing (and the
    env report) reads the file, starts no subprocess and times nothing, whatever SONNET_JAX_CONV_CALIBRATE
    says; "auto" then uses the default."""
    _plant(tmp_path, monkeypatch, {})
    monkeypatch.setenv(tuning.CALIBRATE_ENV, mode)
    calls = _no_timing(monkeypatch)
    x, k = jnp.zeros((2, 90, 173, 64)), jnp.zeros((3, 3, 64, 64))
    jax.make_jaxpr(jax.grad(lambda x, k: jnp.sum(C.conv2d(x, k, impl="auto")), (0, 1)))(x, k)
    assert C.resolve_impl("auto", k.shape, 1, x_shape=x.shape) == C.resolve_impl("auto", k.shape, 1)
    lines = E.winograd_lines()
    assert calls == []
    assert sum("not calibrated on this machine" in line for line in lines) == 2


def test_which_shapes_the_explicit_step_calibrates(tmp_path, monkeypatch):
    """tuning.missing: the 3x3 stride-1 float32 convs with >= 32 channels in multiples of 16 that have
    no record; under SONNET_JAX_CONV_CALIBRATE=auto only the paper-size ones (>= 0.1 GFLOP per image),
    =1 every such shape, =0 none; nothing where the native Winograd kernels cannot run."""
    _plant(tmp_path, monkeypatch, {CAL.shape_key((90, 173), 32, 32): GOOD})
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (True, "test"))
    convs = [
        ((8, 90, 173, 64), (3, 3, 64, 64), (1, 1), (1, 1), "float32"),
        ((8, 90, 173, 64), (3, 3, 64, 64), (1, 1), (1, 1), "float32"),  # twice: once
        ((8, 90, 173, 32), (3, 3, 32, 32), (1, 1), (1, 1), "float32"),  # has a record
        ((8, 15, 33, 32), (3, 3, 32, 32), (1, 1), (1, 1), "float32"),  # small
        ((8, 90, 173, 64), (3, 3, 64, 64), (2, 2), (1, 1), "float32"),  # strided
        ((8, 90, 173, 64), (3, 3, 64, 64), (1, 1), (1, 1), "bfloat16"),
        ((8, 90, 173, 16), (3, 3, 16, 16), (1, 1), (1, 1), "float32"),  # narrow
        ((8, 90, 173, 40), (3, 3, 40, 40), (1, 1), (1, 1), "float32"),  # not multiples of 16
    ]
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "auto")
    assert tuning.missing(convs) == [((90, 173), 64, 64)]
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "1")
    assert tuning.missing(convs) == [((90, 173), 64, 64), ((15, 33), 32, 32)]
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "0")
    assert tuning.missing(convs) == []
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "sometimes")
    with pytest.raises(ValueError, match="choose auto, 1 or 0"):
        tuning.missing(convs)
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "1")
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (False, "test"))
    assert tuning.missing(convs) == []


def test_no_timing_starts_where_its_result_cannot_be_stored(tmp_path, monkeypatch):
    """A calibration folder that cannot be written (here: under a regular file) gives one warning
    naming it, and no timing (whose result would be lost, at every run)."""
    (tmp_path / "file").write_text("")
    path = tmp_path / "file" / "calib.json"
    monkeypatch.setattr(CAL, "calibration_path", lambda: path)
    monkeypatch.setattr(CAL, "_warned", set())
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (True, "test"))
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "1")
    calls = _no_timing(monkeypatch)
    with pytest.warns(UserWarning, match=f"{path}: its folder cannot be written"):
        assert tuning.calibrate_missing([((8, 15, 33, 32), (3, 3, 32, 32), (1, 1), (1, 1), "float32")]) == []
    assert calls == []


@needs_native
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the calibrated choice is for CPU")
def test_the_explicit_step_writes_the_record_once(tmp_path, monkeypatch):
    """ops.record.calibrate_run (what `plan` and `loso` run before anything is traced) times the
    model's wide 3x3 shapes that have no record, says so in one line each, and writes the records;
    a second call finds them and times nothing; "auto" then follows them."""
    from sonnet_jax.ops import record
    from sonnet_jax.presets import resolve

    path = _plant(tmp_path, monkeypatch, {})
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "1")  # the quick window's shapes too (not only paper-size ones)
    monkeypatch.setattr(tuning, "CALIBRATION_ROUNDS", 1)
    run, exe = resolve("quick", "triplet-sonnet", {"model.w": 1.0})
    said = []
    recs = record.calibrate_run(run, exe, log=said.append)
    stored = json.loads(path.read_text())[CAL.fingerprint()]
    assert recs and len(said) == len(recs) == len(stored), (said, stored)
    assert all("no conv calibration of" in line and "timing it now" in line for line in said)
    assert any(k.endswith(":32->32") for k in stored), stored
    assert all(set(r["times"]) == {"onednn", "winograd_native"} for r in stored.values())
    calls = _no_timing(monkeypatch)
    assert record.calibrate_run(run, exe, log=said.append) == [] and calls == []
    for shape, rec in stored.items():
        hw, ch = shape.split(":")
        h, w = (int(v) for v in hw.split("x"))
        c = int(ch.split("->")[0])
        assert C.resolve_impl("auto", (3, 3, c, c), 1, x_shape=(1, h, w, c)) == rec["choice"]
    monkeypatch.setenv(tuning.CALIBRATE_ENV, "0")
    path.write_text("{}")
    assert record.calibrate_run(run, exe) == []


def test_decide_needs_the_margin():
    assert CAL.decide({"onednn": 1.0, "winograd_native": 0.85}, "onednn") == "winograd_native"
    assert CAL.decide({"onednn": 1.0, "winograd_native": 0.95}, "onednn") == "onednn"
    assert CAL.decide({"onednn": 1.0}, "onednn") == "onednn"
    assert CAL.decide({"onednn": 1.0, "im2col": 0.1}, "onednn") == "onednn"  # only Winograd is chosen over it


@pytest.mark.slow
@needs_native
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the calibrated choice is for CPU")
def test_calibrate_records_and_env_reports(tmp_path, monkeypatch):
    path = _plant(tmp_path, monkeypatch, {})
    rec = tuning.calibrate((6, 7), 32, 32, batch=1, rounds=1)
    assert set(rec["times"]) == {rec["baseline"], "winograd_native"}
    assert rec["choice"] == CAL.decide(rec["times"], rec["baseline"])
    assert json.loads(path.read_text())[CAL.fingerprint()][CAL.shape_key((6, 7), 32, 32)] == rec
    text = E.describe()
    assert "6x7:32->32" in text and f"-> {rec['choice']}" in text


def test_suite_plan_and_report_section():
    """The CI plan runs the Winograd case right after the latency case (before the paper-size SoNNET cases,
    which then see its calibration); smoke has none; the report renders its rows and a skipped step."""
    from benchmarks import bench_winograd as BW
    from benchmarks.cases import LatencyCase, size_plan

    ci = BW.with_winograd(size_plan("ci")["order"], "ci")
    at = [i for i, c in enumerate(ci) if isinstance(c, BW.WinogradCase)]
    assert len(at) == 1 and isinstance(ci[at[0] - 1], LatencyCase)
    smoke = size_plan("smoke")["order"]
    assert BW.with_winograd(smoke, "smoke") == list(smoke)
    res = {
        "roofline_gflops": 100.0,
        "conv": [
            {"channels": 64, "impl": "winograd", "batch": 4, "s": 0.5, "eff_gflops": 150.0, "pct_roofline": 150.0},
            {"channels": 64, "impl": "onednn", "error": "unavailable: not built"},
        ],
        "step": [],
        "step_skipped": "would overrun the time budget",
    }
    text = BW.render(res)
    assert "| 64 | winograd | 4 | 0.500 | 150.0 | 150% |  |" in text and "unavailable: not built" in text
    assert "Training step not measured: would overrun" in text
    assert "fp32 FMA peak not measured (not recorded)" in text
    res["fma_peak"] = {"gflops": 200.0, "isa": "avx2", "threads": 2}  # the conv rows as shares of the peak
    text = BW.render(res)
    assert "| 64 | winograd | 4 | 0.500 | 150.0 | 150% | 75% |" in text and "FMA peak 200 GFLOP/s (avx2 x 2" in text


def test_timed_conv_work_keeps_the_forward():
    """What the calibration and bench_winograd time is a conv layer's training work: the forward
    as well as the input and kernel gradient (jax.grad alone lets XLA drop the forward as dead code)."""
    x, k, g = jnp.ones((1, 6, 7, 4)), jnp.ones((3, 3, 4, 4)), jnp.ones((1, 6, 7, 4))
    text = tuning.fwd_bwd("lax").lower(x, k, g).compile().as_text()
    assert text.count(" convolution(") == 3, text
    v, (dx, dk) = tuning.fwd_bwd("lax")(x, k, g)
    np.testing.assert_allclose(v, jnp.vdot(_ref(x, k, (1, 1), "same", (1, 1)), g), rtol=1e-5)
    assert dx.shape == x.shape and dk.shape == k.shape


@needs_onednn
def test_timed_onednn_conv_work_keeps_the_forward():
    x, k, g = jnp.ones((1, 6, 7, 4)), jnp.ones((3, 3, 4, 4)), jnp.ones((1, 6, 7, 4))
    text = tuning.fwd_bwd("onednn").lower(x, k, g).compile().as_text()
    for part in ("fwd", "bwd_data", "bwd_weights"):
        assert f'custom_call_target="sonnet_onednn_conv_{part}"' in text, part


# ---------------------------------------------------------------------------------------------
# Native Winograd F(6x6, 3x3), F(4x4, 3x3) and F(2x2, 3x3) (sonnet_jax/ops/_winograd.h,
# conv_impl="winograd_native"): the same parity with lax, the vmapped folds, what falls back, what is
# refused, the "auto" choice (its Keras parity check: tests/test_parity_keras.py)

TARGET = 'custom_call_target="sonnet_winograd_'


def _compiled(fn, *args) -> str:
    return jax.jit(fn).lower(*args).compile().as_text()


def _native_parts(fn, *args) -> set:
    text = _compiled(fn, *args)
    return {p for p in ("fwd", "bwd", "bwd_data", "bwd_weights") if f'{TARGET}{p}"' in text}


@needs_native
@pytest.mark.parametrize(
    "x_shape,cout,padding",
    [
        ((2, 9, 13, 16), 32, "same"),  # odd sizes: cropped tiles in both directions
        ((3, 10, 7, 32), 16, "valid"),
        ((2, 1, 1, 16), 16, "same"),  # one pixel: every tap but the centre reads padding
        ((2, 2, 3, 16), 16, "same"),
        ((1, 3, 3, 16), 48, "valid"),  # 1x1 output
        ((2, 15, 33, 32), 32, "same"),  # the quick window
    ],
)
def test_native_matches_lax_forward_and_both_gradients(x_shape, cout, padding):
    _parity(x_shape, (3, 3, x_shape[-1], cout), padding=padding, impl="winograd_native")


@needs_native
@pytest.mark.slow
@pytest.mark.parametrize("w", [2.0, 1.0])
def test_native_paper_shape_convs_match_lax(w):
    """Every conv of the paper-size Triplet-SoNNET (T = 90, F = 173) under winograd_native; the wide
    3x3 ones run natively."""
    convs = _model_convs("triplet-sonnet", "paper", PAPER, w=w)
    wide = [c for c in convs if onednn.winograd_native_fits(c[1], c[2], c[4])]
    assert any(k[2] == k[3] == int(32 * w) for _, k, _, _, _ in wide)
    for i, (xs, ks, s, p, d) in enumerate(convs):
        _parity((1,) + tuple(xs[1:]), ks, s, p, d, seed=i, impl="winograd_native")


@needs_native
def test_native_passes_are_reproducible_bit_for_bit():
    """The forward and the input gradient hand their tile blocks out dynamically (a thread slowed by other
    work takes fewer), the kernel gradient statically (its per-thread sums then cover the same blocks at
    every call): on two threads, all three are bitwise the same at every call."""
    from sonnet_jax.ops import native

    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=(4, 30, 41, 32)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 32, 32)) / 17, jnp.float32)
    g = jnp.asarray(rng.normal(size=(4, 30, 41, 32)), jnp.float32)
    f = jax.jit(lambda x, k: jax.vjp(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (30, 41)), x, k))
    lib = native.lib(onednn=False)
    try:
        lib.sonnet_native_set_threads(2)
        runs = []
        for _ in range(8):
            y, vjp = f(x, k)
            runs.append([np.asarray(a) for a in (y, *vjp(g))])
    finally:
        lib.sonnet_native_set_threads(0)
    for later in runs[1:]:
        for a, b in zip(runs[0], later):
            np.testing.assert_array_equal(a, b)


@needs_native
def test_native_runs_every_pass(monkeypatch):
    """The forward, and the backward as one call (default) or, with SONNET_JAX_WINOGRAD_FUSED_BWD=0 (read when
    traced), as one call per gradient; a value other than 0 or 1 fails the trace naming the setting."""
    x, k, g = jnp.ones((1, 6, 7, 16)), jnp.ones((3, 3, 16, 32)), jnp.ones((1, 6, 7, 32))
    monkeypatch.delenv(onednn.WINOGRAD_FUSED_BWD_ENV, raising=False)
    assert _native_parts(tuning.fwd_bwd("winograd_native"), x, k, g) == {"fwd", "bwd"}
    assert " convolution(" not in _compiled(tuning.fwd_bwd("winograd_native"), x, k, g)
    monkeypatch.setenv(onednn.WINOGRAD_FUSED_BWD_ENV, "0")
    assert _native_parts(tuning.fwd_bwd("winograd_native"), x, k, g) == {"fwd", "bwd_data", "bwd_weights"}
    monkeypatch.setenv(onednn.WINOGRAD_FUSED_BWD_ENV, "yes")
    with pytest.raises(ValueError, match="SONNET_JAX_WINOGRAD_FUSED_BWD must be 0 or 1; got 'yes'"):
        tuning.fwd_bwd("winograd_native")(x, k, g)


@needs_native
@pytest.mark.parametrize("tile", [2, 4, 6])
@pytest.mark.parametrize(
    "x_shape,cout,padding",
    [
        ((3, 17, 23, 32), 16, "same"),
        ((2, 13, 11, 16), 48, "valid"),
        ((2, 1, 2, 16), 16, "same"),
        ((0, 5, 5, 16), 16, "same"),
    ],
)
def test_fused_backward_equals_the_two_calls_bit_for_bit(monkeypatch, tile, x_shape, cout, padding):
    """The one-call backward (both gradients in one sweep over the tile blocks) gives the two calls' values
    exactly, on two threads, for cropped tiles, "valid" (tilings of different sizes), a batch of none and folds
    under vmap."""
    from sonnet_jax.ops import native

    monkeypatch.setenv(onednn.WINOGRAD_TILE_ENV, str(tile))
    rng = np.random.default_rng(tile)
    x = jnp.asarray(rng.normal(size=(2, *x_shape)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(2, 3, 3, x_shape[-1], cout)) / 12, jnp.float32)
    loss = lambda x, k, impl="winograd_native": jnp.sum(jnp.sin(C.conv2d(x, k, padding=padding, impl=impl)))  # noqa: E731
    grads = {}
    lib = native.lib(onednn=False)
    try:
        lib.sonnet_native_set_threads(2)
        for fused in ("1", "0"):
            monkeypatch.setenv(onednn.WINOGRAD_FUSED_BWD_ENV, fused)
            f = jax.jit(jax.vmap(jax.grad(loss, (0, 1))))
            parts = _native_parts(f, x, k) - {"fwd"}  # (a pass with an empty result is compiled away)
            assert parts == {"bwd"} if fused == "1" else "bwd" not in parts and "bwd_weights" in parts
            grads[fused] = [np.asarray(a) for a in f(x, k)]
    finally:
        lib.sonnet_native_set_threads(0)
    for a, b in zip(grads["1"], grads["0"]):
        np.testing.assert_array_equal(a, b)
    if x_shape[0]:
        want = jax.grad(partial(loss, impl="lax"), (0, 1))(x[1], k[1])
        _close(grads["1"][0][1], want[0], "input gradient")
        _close(grads["1"][1][1], want[1], "kernel gradient")
    else:
        assert not np.any(grads["1"][1])


@needs_native
def test_native_vmap_over_folds_gives_each_fold_its_own_conv():
    F = 3
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(F, 3, 3, 16, 32)) / 12, jnp.float32)
    g = jnp.asarray(rng.normal(size=(F, 2, 9, 17, 32)), jnp.float32)

    def loss(impl):
        return lambda x, k, g: jnp.vdot(C.conv2d(x, k, impl=impl), g)

    vy = jax.vmap(lambda x, k: C.conv2d(x, k, impl="winograd_native"))(x, k)
    vg = jax.jit(jax.vmap(jax.grad(loss("winograd_native"), (0, 1))))(x, k, g)
    for f in range(F):
        _close(vy[f], _ref(x[f], k[f], (1, 1), "same", (1, 1)), f"fold {f} forward")
        rx, rk = jax.grad(loss("lax"), (0, 1))(x[f], k[f], g[f])
        _close(vg[0][f], rx, f"fold {f} input gradient")
        _close(vg[1][f], rk, f"fold {f} kernel gradient")
    assert _native_parts(jax.vmap(jax.value_and_grad(loss("winograd_native"), (0, 1))), x, k, g) == {"fwd", "bwd"}
    sy = jax.vmap(lambda x: C.conv2d(x, k[0], impl="winograd_native"))(x)  # one kernel shared by the folds
    _close(sy[1], _ref(x[1], k[0], (1, 1), "same", (1, 1)), "shared kernel")


@needs_native
@pytest.mark.parametrize(
    "k_shape,stride,dilation",
    [
        ((3, 3, 8, 16), 1, 1),
        ((3, 3, 16, 24), 1, 1),
        ((3, 3, 16, 16), 2, 1),
        ((3, 3, 16, 16), 1, 2),
        ((1, 1, 16, 16), 1, 1),
    ],
)
def test_native_other_convs_fall_back(k_shape, stride, dilation):
    """Channels not in multiples of 16, strides, dilations and non-3x3 kernels go to another formulation."""
    x = jnp.ones((1, 9, 11, k_shape[2]))
    fn = lambda x, k: C.conv2d(x, k, stride=stride, dilation=dilation, impl="winograd_native")  # noqa: E731
    assert not _native_parts(fn, x, jnp.ones(k_shape))
    _parity((2, 9, 11, k_shape[2]), k_shape, (stride,) * 2, "same", (dilation,) * 2, impl="winograd_native")


@needs_native
def test_native_kernels_refuse_what_they_cannot_compute():
    """The FFI handlers check the geometry themselves (a caller that skips conv2d's checks gets an error,
    not a wrong result)."""
    x, k = jnp.ones((1, 5, 5, 8)), jnp.ones((3, 3, 8, 8))
    geom = ((1, 1), (1, 1), (1, 1), (1, 1), 0, onednn.NATIVE_TILE)
    with pytest.raises(Exception, match="channels are not multiples of 16"):
        jax.block_until_ready(onednn._conv(x, k, geom, (5, 5)))
    x, k = jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16))
    with pytest.raises(Exception, match="output size does not match"):
        jax.block_until_ready(onednn._conv(x, k, geom, (4, 5)))
    with pytest.raises(Exception, match="the tile is not 2, 4 or 6"):
        jax.block_until_ready(onednn._conv(x, k, geom[:-1] + (3,), (5, 5)))
    with pytest.raises(ValueError, match="pads 0..2"):
        onednn.winograd_conv(x, k, ((3, 0), (1, 1)), (6, 5))
    with pytest.raises(ValueError, match="tile must be 2, 4 or 6"):
        onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (5, 5), tile=3)


@needs_native
@pytest.mark.parametrize("tile", [2, 4, 6])
@pytest.mark.parametrize("hw,padding", [((9, 13), "same"), ((10, 7), "valid"), ((1, 1), "same"), ((6, 9), "same")])
def test_native_every_tile_matches_lax(tile, hw, padding):
    """F(2x2, 3x3), F(4x4, 3x3) and F(6x6, 3x3) (onednn.NATIVE_TILE is what conv_impl="winograd_native"
    runs), crops of each."""
    rng = np.random.default_rng(tile)
    x = jnp.asarray(rng.normal(size=(2, *hw, 16)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 16, 32)) / 12, jnp.float32)
    p = 1 if padding == "same" else 0
    out_hw = (hw[0] + 2 * p - 2, hw[1] + 2 * p - 2)
    ref = _ref(x, k, (1, 1), padding, (1, 1))
    g = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    ours = lambda x, k: onednn.winograd_conv(x, k, ((p, p), (p, p)), out_hw, tile=tile)  # noqa: E731
    _close(ours(x, k), ref, f"F({tile}) forward")
    got = jax.grad(lambda x, k: jnp.vdot(ours(x, k), g), (0, 1))(x, k)
    want = jax.grad(lambda x, k: jnp.vdot(_ref(x, k, (1, 1), padding, (1, 1)), g), (0, 1))(x, k)
    _close(got[0], want[0], f"F({tile}) input gradient")
    _close(got[1], want[1], f"F({tile}) kernel gradient")


@needs_native
def test_native_tile_setting_picks_the_compiled_tile(monkeypatch):
    """SONNET_JAX_WINOGRAD_TILE, read when a conv is traced, is the tile attribute of the compiled forward and
    backward (unset: onednn.NATIVE_TILE); a value outside 2, 4, 6 fails the trace naming the setting."""
    x, k, g = jnp.ones((1, 8, 9, 16)), jnp.ones((3, 3, 16, 32)), jnp.ones((1, 8, 9, 32))

    def tiles():
        text = _compiled(tuning.fwd_bwd("winograd_native"), x, k, g)
        lines = [ln for ln in text.splitlines() if TARGET in ln]
        assert len(lines) == 2
        return {int(ln.split("tile = ")[1].split(" ")[0]) for ln in lines}

    monkeypatch.delenv(onednn.WINOGRAD_TILE_ENV, raising=False)
    assert tiles() == {onednn.NATIVE_TILE}
    for tile in (2, 4, 6):
        monkeypatch.setenv(onednn.WINOGRAD_TILE_ENV, str(tile))
        assert tiles() == {tile}
    monkeypatch.setenv(onednn.WINOGRAD_TILE_ENV, "8")
    with pytest.raises(ValueError, match="SONNET_JAX_WINOGRAD_TILE must be one of 2, 4, 6; got '8'"):
        C.conv2d(x, k, impl="winograd_native")


def test_native_on_a_cpu_without_avx2_is_refused_by_name(tmp_path, monkeypatch):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Old CPU\nflags\t\t: fpu sse sse2 avx\n")
    ok, why = onednn.winograd_native_support(str(info))
    assert not ok and "AVX2" in why
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (False, why))
    with pytest.raises(ValueError, match="cannot run here: the CPU lacks AVX2"):
        C.conv2d(jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16)), impl="winograd_native")


@needs_native
def test_native_kernels_refuse_a_cpu_said_to_lack_avx2(monkeypatch):
    """The C++ handlers' own AVX2 + FMA check (what a caller skipping the Python check meets on such a
    CPU): told by SONNET_JAX_CPU_NO_AVX2 that the CPU lacks them, every pass returns an error that
    reaches Python as an exception naming it; the process lives on and the conv runs once it is unset."""
    x, k = jnp.ones((1, 5, 5, 16)), jnp.ones((3, 3, 16, 16))
    geom = ((1, 1), (1, 1), (1, 1), (1, 1), 0, onednn.NATIVE_TILE)
    g = jnp.ones((1, 5, 5, 16))
    fwd = jax.jit(lambda x, k: onednn._conv(x, k, geom, (5, 5)))
    bwd = jax.jit(jax.grad(lambda x, k: jnp.vdot(onednn._conv(x, k, geom, (5, 5)), g), (0, 1)))
    monkeypatch.setenv(onednn.NO_AVX2_ENV, "1")
    assert onednn.winograd_native_support() == (
        False,
        f"the CPU lacks AVX2 + FMA, which the native Winograd kernels use ({onednn.NO_AVX2_ENV} says so)",
    )
    for fn in (fwd, bwd):
        with pytest.raises(Exception, match="winograd conv: the CPU lacks AVX2 \\+ FMA"):
            jax.block_until_ready(fn(x, k))
    with pytest.raises(ValueError, match="cannot run here: the CPU lacks AVX2"):
        C.conv2d(x, k, impl="winograd_native")
    monkeypatch.setenv(onednn.NO_AVX2_ENV, "0")
    _close(fwd(x, k), _ref(x, k, (1, 1), "same", (1, 1)), "forward once the CPU is said to have AVX2")


@needs_native
@pytest.mark.skipif(jax.default_backend() != "cpu", reason="the calibrated choice is for CPU")
def test_auto_follows_a_calibration_that_chose_native(tmp_path, monkeypatch):
    x, k = jnp.zeros((2, 10, 12, 32)), jnp.zeros((3, 3, 32, 32))
    times = {"onednn": 2.0, "winograd_native": 1.0}
    rec = {"choice": CAL.decide(times, "onednn"), "baseline": "onednn", "times": times, "batch": 8}
    assert rec["choice"] == "winograd_native"
    key = CAL.shape_key((10, 12), 32, 32)
    _plant(tmp_path, monkeypatch, {key: rec})

    def auto(x, k):
        return C.conv2d(x, k, impl="auto")

    assert _native_parts(lambda x, k: auto(x, k), x, k) == {"fwd"}
    choice, why = C.auto_choice(k.shape, 1, "float32", x.shape)
    assert choice == "winograd_native" and "winograd_native 1.000 s" in why
    # other shapes, narrow channels, strides and bf16 are not Winograd's; nor is a conv of unknown input
    assert not _native_parts(lambda x, k: auto(x, k), jnp.zeros((2, 10, 13, 32)), k)
    assert C.resolve_impl("auto", (3, 3, 32, 32), 2, x_shape=x.shape) != "winograd_native"
    assert C.resolve_impl("auto", (3, 3, 32, 32), 1, "bfloat16", x_shape=x.shape) != "winograd_native"
    assert C.resolve_impl("auto", (3, 3, 32, 32), 1) != "winograd_native"
    _plant(tmp_path, monkeypatch, {CAL.shape_key((10, 12), 16, 16): rec})
    assert not _native_parts(lambda x, k: auto(x, k), jnp.zeros((2, 10, 12, 16)), jnp.zeros((3, 3, 16, 16)))
    # a record that chose the other formulation, or one from another machine, keeps the default
    _plant(tmp_path, monkeypatch, {key: {**rec, "choice": "onednn"}})
    assert not _native_parts(lambda x, k: auto(x, k), x, k)
    _plant(tmp_path, monkeypatch, {key: rec}, fp="another CPU|cpus=64")
    assert not _native_parts(lambda x, k: auto(x, k), x, k)
    assert "not calibrated" in C.auto_choice(k.shape, 1, "float32", x.shape)[1]
    _plant(tmp_path, monkeypatch, {key: rec})
    # where it cannot run, the record is not followed
    monkeypatch.setattr(onednn, "winograd_native_support", lambda: (False, "no AVX2"))
    choice, why = C.auto_choice(k.shape, 1, "float32", x.shape)
    assert choice is None and "cannot run here" in why
    assert not _native_parts(lambda x, k: C.conv2d(x, k, impl="auto"), x, k)  # a new function: traced anew


# The kernels' ISA (SONNET_JAX_WINOGRAD_ISA, read by the library at each call; "auto" takes AVX-512F
# where the CPU has it): AVX-512F where the CPU has it, AVX2 + FMA everywhere the native conv runs.
_FLAGS = cpu_flags() or set()
needs_native_avx512 = pytest.mark.skipif(
    not (_NATIVE_OK and "avx512f" in _FLAGS),
    reason=_NATIVE_WHY if not _NATIVE_OK else "the CPU lacks AVX-512F: the AVX-512 Winograd kernels cannot run here",
)


def _native_passes(x, k, g, tile):
    """Forward, input and kernel gradient of the native conv ("same", F(tile x tile, 3x3)), jitted once."""
    out_hw = x.shape[1:3]

    @jax.jit
    def run(x, k):
        y, vjp = jax.vjp(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), out_hw, tile=tile), x, k)
        return (y, *vjp(g))

    return run


@needs_native_avx512
@pytest.mark.parametrize("tile", [4, 2])
@pytest.mark.parametrize(
    "x_shape,cout",
    [
        ((2, 9, 13, 16), 16),  # one 16-lane vector of channels; the GEMM's 16-column strip
        ((2, 15, 33, 32), 48),  # two-vector strips and a 16-column tail; rows past the 12-row block
        ((1, 18, 35, 64), 64),  # the w = 2 paper conv's channels
    ],
)
def test_native_avx512_matches_lax_and_the_avx2_kernels(monkeypatch, tile, x_shape, cout):
    rng = np.random.default_rng(tile + cout)
    x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, x_shape[-1], cout)) / np.sqrt(9 * x_shape[-1]), jnp.float32)
    ref = _ref(x, k, (1, 1), "same", (1, 1))
    g = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    want = (ref, *jax.grad(lambda x, k: jnp.vdot(_ref(x, k, (1, 1), "same", (1, 1)), g), (0, 1))(x, k))
    run = _native_passes(x, k, g, tile)
    got = {}
    for isa in ("avx512", "avx2"):
        monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, isa)
        before = onednn.winograd_isa_calls()
        got[isa] = [np.asarray(a) for a in run(x, k)]
        after = onednn.winograd_isa_calls()
        other = "avx2" if isa == "avx512" else "avx512"
        # the forward and the backward (one call: onednn.WINOGRAD_FUSED_BWD_ENV)
        assert after[isa] - before[isa] == 2 and after[other] == before[other], (isa, before, after)
    for i, what in enumerate(("forward", "input gradient", "kernel gradient")):
        _close(got["avx512"][i], want[i], f"AVX-512 F({tile}) {what} {x_shape} -> {cout}")
        _close(got["avx512"][i], got["avx2"][i], f"AVX-512 vs AVX2 F({tile}) {what}")


@needs_native_avx512
def test_native_auto_runs_avx512_where_the_cpu_has_it(monkeypatch):
    monkeypatch.delenv(onednn.WINOGRAD_ISA_ENV, raising=False)
    assert onednn.winograd_native_isa()[0] == "avx512"
    x = jnp.ones((1, 6, 6, 16))
    before = onednn.winograd_isa_calls()
    jax.block_until_ready(C.conv2d(x, jnp.ones((3, 3, 16, 16)), impl="winograd_native"))
    after = onednn.winograd_isa_calls()
    assert (after["avx512"] - before["avx512"], after["avx2"] - before["avx2"]) == (1, 0)


@needs_native
def test_native_isa_setting_is_checked_by_the_library(monkeypatch):
    x, k = jnp.ones((1, 6, 6, 16)), jnp.ones((3, 3, 16, 16))
    fn = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (6, 6)))
    fn(x, k)  # traced and compiled: the library reads the setting at each call, past Python's own check
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, "sse")
    with pytest.raises(Exception, match="SONNET_JAX_WINOGRAD_ISA is not one of"):
        jax.block_until_ready(fn(x, k))
    with pytest.raises(ValueError, match="SONNET_JAX_WINOGRAD_ISA='sse'"):
        onednn.winograd_native_support()


def test_native_isa_follows_the_cpu_flags_and_the_setting(tmp_path, monkeypatch):
    def isa(flags, mode=None):
        info = tmp_path / "cpuinfo"
        info.write_text(f"processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu sse2 {flags}\n")
        if mode is None:
            monkeypatch.delenv(onednn.WINOGRAD_ISA_ENV, raising=False)
        else:
            monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, mode)
        return onednn.winograd_native_isa(str(info))

    assert isa("avx2 fma avx512f avx512bw")[0] == "avx512"
    assert isa("avx2 fma")[0] == "avx2"
    assert isa("avx2 fma avx512f", "avx2")[0] == "avx2"
    got, why = isa("avx2 fma", "avx512")
    assert got is None and "lacks AVX-512F" in why
    assert isa("avx", "avx2")[0] is None


# Tiles per block (wino::choose_tb, SONNET_JAX_WINOGRAD_TB read by the library at each call): every block
# the setting allows keeps the parity; the default follows the ISA and the channels; what is not a
# multiple of the ISA's register block is refused; the scratch is sized from the block.
TILE_BLOCKS = [("avx512", tb) for tb in (12, 24, 36, 48, 240)] + [("avx2", tb) for tb in (6, 18, 24, 36)]


def _native_isa_ok(isa):
    return _NATIVE_OK and (isa == "avx2" or "avx512f" in _FLAGS)


@needs_native
@pytest.mark.parametrize("tile", [6, 4, 2])
@pytest.mark.parametrize("isa,tb", TILE_BLOCKS, ids=lambda v: str(v))
def test_native_every_tile_block_matches_lax(monkeypatch, isa, tb, tile):
    """(2, 18, 35) at F(6x6) is 36 tiles, at F(4x4) 90, at F(2x2) 324: a last block cut short by most
    block sizes, and one block of 240 that is not full."""
    if not _native_isa_ok(isa):
        pytest.skip(f"the CPU lacks AVX-512F: the {isa} kernels cannot run here")
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, isa)
    monkeypatch.setenv(onednn.WINOGRAD_TB_ENV, str(tb))
    rng = np.random.default_rng(tb)
    x = jnp.asarray(rng.normal(size=(2, 18, 35, 64)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 64, 32)) / 24, jnp.float32)
    ref = _ref(x, k, (1, 1), "same", (1, 1))
    g = jnp.asarray(rng.normal(size=ref.shape), jnp.float32)
    want = (ref, *jax.grad(lambda x, k: jnp.vdot(_ref(x, k, (1, 1), "same", (1, 1)), g), (0, 1))(x, k))
    got = _native_passes(x, k, g, tile)(x, k)
    assert onednn.winograd_last_tile_block() == tb
    for i, what in enumerate(("forward", "input gradient", "kernel gradient")):
        _close(got[i], want[i], f"{isa} F({tile}) {tb} tiles per block: {what}")


@needs_native
def test_native_default_tile_block_follows_the_isa_and_the_channels(monkeypatch):
    monkeypatch.delenv(onednn.WINOGRAD_TB_ENV, raising=False)

    def block(isa, cin, cout, tile=4):  # F(4x4): its block depends on the channels
        monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, isa)
        x, k = jnp.ones((1, 8, 8, cin)), jnp.ones((3, 3, cin, cout))
        jax.block_until_ready(onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (8, 8), tile=tile))
        return onednn.winograd_last_tile_block()

    assert block("avx2", 64, 64) == 24
    assert block("avx2", 32, 32) == 24
    assert block("avx2", 64, 64, tile=2) == 36
    assert block("avx2", 64, 64, tile=6) == 36
    assert block("avx2", 16, 48, tile=6) == 36
    if "avx512f" in _FLAGS:
        assert block("avx512", 64, 64) == 36  # measured on a Zen 5 EPYC (wino::choose_tb)
        assert block("avx512", 32, 32) == 36
        assert block("avx512", 48, 48) == 24
        assert block("avx512", 16, 64) == 24
        assert block("avx512", 32, 32, tile=2) == 36
        assert block("avx512", 64, 64, tile=6) == 36
        assert block("avx512", 16, 64, tile=6) == 36


@needs_native
@pytest.mark.parametrize("bad", ["25", "0", "-12", "252", "12x", "many"])
def test_native_tile_block_setting_is_refused_by_the_library(monkeypatch, bad):
    x, k = jnp.ones((1, 6, 6, 16)), jnp.ones((3, 3, 16, 16))
    fn = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (6, 6)))
    fn(x, k)  # compiled once: the library reads the setting at each call
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, "avx2")
    monkeypatch.setenv(onednn.WINOGRAD_TB_ENV, bad)
    with pytest.raises(Exception, match=f"SONNET_JAX_WINOGRAD_TB is not a multiple of 6.*got '{bad}'"):
        jax.block_until_ready(fn(x, k))


@needs_native_avx512
def test_native_avx512_tile_block_is_a_multiple_of_its_register_block(monkeypatch):
    x, k = jnp.ones((1, 6, 6, 16)), jnp.ones((3, 3, 16, 16))
    fn = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (6, 6)))
    monkeypatch.setenv(onednn.WINOGRAD_TB_ENV, "18")  # 3 register blocks of the AVX2 kernels, 1.5 of AVX-512's
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, "avx2")
    jax.block_until_ready(fn(x, k))
    assert onednn.winograd_last_tile_block() == 18
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, "avx512")
    with pytest.raises(Exception, match="SONNET_JAX_WINOGRAD_TB is not a multiple of 12.*got '18'"):
        jax.block_until_ready(fn(x, k))


@needs_native
def test_native_scratch_is_sized_from_the_tile_block(monkeypatch):
    """16 tiles of 64 -> 64 channels under a 3 MB scratch cap: blocks of 12 take the kernel's 0.6 MB and
    two threads' 0.2 MB of V and M, one block of 240 takes 4.4 MB and is refused."""
    x, k = jnp.ones((1, 16, 16, 64)), jnp.ones((3, 3, 64, 64))
    fn = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (16, 16), tile=4))
    monkeypatch.setenv(onednn.WINOGRAD_ISA_ENV, "avx2")
    monkeypatch.setenv("SONNET_JAX_NATIVE_SCRATCH_MB", "3")
    monkeypatch.setenv(onednn.WINOGRAD_TB_ENV, "12")
    jax.block_until_ready(fn(x, k))
    monkeypatch.setenv(onednn.WINOGRAD_TB_ENV, "240")
    with pytest.raises(Exception, match="out of memory for its scratch"):
        jax.block_until_ready(fn(x, k))


# Software prefetch of the next tile's input (wino::choose_prefetch, SONNET_JAX_WINOGRAD_PREFETCH read by the
# library at each call): only the timing may change, so on and off give the same bits, and the library reports
# which one the last pass ran.
@needs_native
@pytest.mark.parametrize("tile", [6, 4, 2])
def test_native_prefetch_changes_no_result(monkeypatch, tile):
    """(2, 18, 35) cuts the last tile column short at every tile (the prefetch's window is clipped to the image);
    the block's last tile and each row's last prefetch nothing."""
    rng = np.random.default_rng(tile)
    x = jnp.asarray(rng.normal(size=(2, 18, 35, 32)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 32, 16)) / 17, jnp.float32)
    g = jnp.asarray(rng.normal(size=(2, 18, 35, 16)), jnp.float32)
    run = _native_passes(x, k, g, tile)
    got = {}
    for pf in ("0", "1"):
        monkeypatch.setenv(onednn.WINOGRAD_PREFETCH_ENV, pf)
        got[pf] = [np.asarray(a) for a in jax.block_until_ready(run(x, k))]
        assert onednn.winograd_last_prefetch() is (pf == "1")
    monkeypatch.delenv(onednn.WINOGRAD_PREFETCH_ENV)
    jax.block_until_ready(run(x, k))
    assert onednn.winograd_last_prefetch() is True  # on by default
    for what, a, b in zip(("forward", "input gradient", "kernel gradient"), got["0"], got["1"]):
        np.testing.assert_array_equal(a, b, err_msg=what)


@needs_native
def test_native_prefetch_of_summed_addends_changes_no_result(monkeypatch):
    """The fused conv + batch norm reading its input as (xb + x) + x2 (x prefetched, forward and backward)."""
    from sonnet_jax.ops import bnrelu

    rng = np.random.default_rng(7)
    x, x2 = (jnp.asarray(rng.normal(size=(2, 13, 29, 16)), jnp.float32) for _ in range(2))
    xb = jnp.asarray(rng.normal(size=(2, 13, 29, 1)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, 16, 16)) / 12, jnp.float32)
    h, gamma, beta = (jnp.asarray(rng.normal(size=16), jnp.float32) for _ in range(3))
    ct = jnp.asarray(rng.normal(size=(2, 13, 29, 16)), jnp.float32)

    def loss(x, x2, xb, k):
        out, mean, var = bnrelu.conv_bn_relu(x, k, h, gamma, beta, 1e-3, ((1, 1), (1, 1)), (13, 29), x2=x2, xb=xb)
        return jnp.vdot(out, ct) + jnp.sum(var)

    fn = jax.jit(jax.value_and_grad(loss, (0, 1, 2, 3)))
    got = {}
    for pf in ("0", "1"):
        monkeypatch.setenv(onednn.WINOGRAD_PREFETCH_ENV, pf)
        got[pf] = jax.tree_util.tree_leaves(jax.block_until_ready(fn(x, x2, xb, k)))
        assert onednn.winograd_last_prefetch() is (pf == "1")
    for a, b in zip(got["0"], got["1"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@needs_native
@pytest.mark.parametrize("bad", ["2", "on", "yes", "-1"])
def test_native_prefetch_setting_is_refused_by_the_library(monkeypatch, bad):
    x, k = jnp.ones((1, 6, 6, 16)), jnp.ones((3, 3, 16, 16))
    fn = jax.jit(lambda x, k: onednn.winograd_conv(x, k, ((1, 1), (1, 1)), (6, 6)))
    fn(x, k)  # compiled once: the library reads the setting at each call
    monkeypatch.setenv(onednn.WINOGRAD_PREFETCH_ENV, bad)
    with pytest.raises(Exception, match=f"SONNET_JAX_WINOGRAD_PREFETCH is not 0 or 1.*got '{bad}'"):
        jax.block_until_ready(fn(x, k))


@needs_native
def test_bench_label_nopf_runs_the_transforms_without_prefetch(monkeypatch):
    """bench_winograd's step suffix ``-nopf``: the passes run under the row's environment prefetch nothing, the row
    without it prefetches."""
    from benchmarks import bench_winograd as BW

    monkeypatch.delenv(onednn.WINOGRAD_PREFETCH_ENV, raising=False)
    x, k = jnp.ones((1, 12, 12, 16)), jnp.ones((3, 3, 16, 16))
    run = _native_passes(x, k, jnp.ones((1, 12, 12, 16)), 6)
    ran = {}
    for label in ("winograd_native", "winograd_native-nopf", "winograd_native-avx2-nopf"):
        impl, env = BW._impl_of(label)
        assert impl == "winograd_native"
        BW._with_env(lambda: jax.block_until_ready(run(x, k)), env)()
        ran[label] = onednn.winograd_last_prefetch()
    assert ran == {"winograd_native": True, "winograd_native-nopf": False, "winograd_native-avx2-nopf": False}
