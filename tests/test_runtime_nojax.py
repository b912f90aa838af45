"""The robot runtime: importable and usable without JAX; streaming decisions; baseline policies."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sonnet_jax.runtime import (
    AlwaysFeedPolicy,
    BundleError,
    FixedIntervalPolicy,
    Predictor,
    StreamingPredictor,
    clean_frames,
    load_bundle,
)
from sonnet_jax.spec import FEATURE_GROUPS, codiners

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax",
    "pandas",
    "scipy",
    "sklearn",
    "matplotlib",
    "safetensors",
    "tensorflow",
    "keras",
    "onnx",
    "jax2onnx",
)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A tiny synthetic sessions dir, its cache, and a Couplet-SoNNET bundle (exported with JAX here)."""
    from sonnet_jax.data.synth import write_synth
    from sonnet_jax.data.synth_config import SynthConfig
    from sonnet_jax.data.windows import build_windows
    from sonnet_jax.deploy.export import export_bundle
    from tests.run_fixtures import make_run

    root = tmp_path_factory.mktemp("rt")
    sess = write_synth(root / "sessions", SynthConfig.preset("tiny", seed=4))
    cache = build_windows(sess, root / "cache", fps=5.0)
    bundle = export_bundle(make_run(root / "run", cache, "couplet-sonnet"), root / "bundle")
    return {"root": root, "sessions": sess, "cache": cache, "bundle": bundle}


def _session(env, sid="01"):
    from sonnet_jax.data.session import load_session

    return load_session(env["sessions"], sid)


def _push_all(sp, feats, fps, pos, *, t_max=None, skip=None, feed_back=False):
    l, r = codiners(pos)
    out = []
    for k in range(feats.shape[1]):
        t = k / fps
        if t_max is not None and t > t_max + 1e-9:
            break
        if skip is not None and skip(t):
            continue
        for d in sp.push_frames(t, feats[pos - 1, k], feats[l - 1, k], feats[r - 1, k]):
            out.append(d)
            if feed_back and d.feed:
                sp.push_bite(d.time)
    return out


# ---------------------------------------------------------------------------------------------- no JAX

NOJAX_SCRIPT = r"""
import importlib.abc, json, sys
BLOCKED = set(sys.argv[3].split(","))
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked import of {name} (the runtime must not need it)")
        return None
sys.meta_path.insert(0, Block())
for m in BLOCKED:
    sys.modules.pop(m, None)
import numpy as np
from sonnet_jax.runtime import load_bundle, Predictor, StreamingPredictor, BundleError
b = load_bundle(sys.argv[1], expected_spec=[("body", 28), ("face", 140), ("gaze", 2), ("headpose", 2), ("speaking", 1)])
d = np.load(sys.argv[2])
p = Predictor(b).predict_proba(d["target"], d["left"], d["right"], d["bite"])
sp = StreamingPredictor(b, start_time=0.0)
dec = []
for k in range(d["frames"].shape[1]):
    for x in sp.push_frames(k / 15.0, d["frames"][0, k], d["frames"][1, k], d["frames"][2, k]):
        dec.append([x.time, x.probability, bool(x.feed)])
ort = None
if len(sys.argv) > 4:  # a bundle with an ONNX graph: the onnxruntime backend needs no JAX (nor the onnx package)
    pr = Predictor(sys.argv[4], backend="onnx", threads=1)
    ort = {"backend": pr.backend, "p": pr.predict_proba(d["target"], d["left"], d["right"], d["bite"]).tolist()}
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
print(json.dumps({"p": p.tolist(), "decisions": dec, "leaked": leaked, "onnx": ort}))
"""


@pytest.mark.slow
def test_runtime_runs_without_jax(env, tmp_path):
    from sonnet_jax.data.cache import load_windows

    w, _ = load_windows(env["cache"])
    x = np.asarray(w.x[:6])
    feats = _session(env).features[:, : 15 * 20]  # 20 s, raw (with NaN gaps)
    l, r = codiners(1)  # the script pushes rows 0, 1, 2 as target, left, right of the diner at seat 1
    np.savez(
        tmp_path / "in.npz",
        target=x[:, 0],
        left=x[:, 1],
        right=x[:, 2],
        bite=w.bite[:6],
        frames=feats[[0, l - 1, r - 1]],
    )
    extra = []
    have_onnx = all(importlib.util.find_spec(m) for m in ("onnxruntime", "jax2onnx", "onnx"))
    if have_onnx:
        from sonnet_jax.deploy.export import export_bundle
        from tests.run_fixtures import make_run

        extra = [
            str(
                export_bundle(
                    make_run(tmp_path / "run", env["cache"], "couplet-sonnet"), tmp_path / "b-onnx", onnx=True
                )
            )
        ]
    r = subprocess.run(
        [sys.executable, "-c", NOJAX_SCRIPT, str(env["bundle"]), str(tmp_path / "in.npz"), ",".join(BLOCKED)] + extra,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["leaked"] == []
    if have_onnx:
        assert out["onnx"]["backend"] == "onnx"
        ref = Predictor(extra[0], backend="numpy").predict_proba(x[:, 0], x[:, 1], x[:, 2], w.bite[:6])
        np.testing.assert_allclose(out["onnx"]["p"], ref, atol=1e-5)
    # same numbers as in this (JAX-importing) process
    np.testing.assert_allclose(
        out["p"], Predictor(env["bundle"]).predict_proba(x[:, 0], x[:, 1], x[:, 2], w.bite[:6]), atol=1e-7
    )
    sp = StreamingPredictor(env["bundle"], start_time=0.0)
    ref = [[d.time, d.probability, d.feed] for d in _push_all(sp, feats, 15.0, 1)]
    assert len(out["decisions"]) == len(ref) == 5  # ticks at 6, 9, 12, 15, 18 s
    np.testing.assert_allclose(np.array(out["decisions"], float), np.array(ref, float), atol=1e-7)
    # the finder really blocks: importing jax in that environment fails
    r2 = subprocess.run(
        [sys.executable, "-c", NOJAX_SCRIPT.replace("import numpy as np", "import jax"), "x", "y", ",".join(BLOCKED)],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        cwd=tmp_path,
    )
    assert r2.returncode != 0 and "blocked import of jax" in r2.stderr


# ---------------------------------------------------------------------------------------------- streaming


def _cache_row(env, diner="01_1"):
    from sonnet_jax.data.cache import load_windows

    w, _ = load_windows(env["cache"])
    rows = np.nonzero(w.diner == diner)[0]
    return w, rows[len(rows) // 2]


def test_stream_cadence_and_equals_cache_window(env):
    """Pushing a session's frames at 15 fps reproduces the cache's 5 fps window at the same time,
    and the decision equals a batch prediction on it (with the robot-scaled bite features)."""
    from sonnet_jax.data.windows import clean_features

    w, i = _cache_row(env)
    s = _session(env)
    start_src = int(round(w.start_frame[i] * s.fps / 30.0))
    tau = (start_src + 87) / s.fps  # time of the window's last 5 fps sample
    first = tau - 3.0 * np.floor((tau - 6.0) / 3.0)
    sp = StreamingPredictor(env["bundle"], start_time=0.0, first_decision_at=first)
    assert sp.tslb_factor == pytest.approx(0.2) and sp.sample_every_s == 3.0
    sp.push_bite(tau - 20.0)
    sp.push_bite(tau - 10.0)
    feats = clean_features(s.features)  # cleaned on the whole session, as the cache is
    dec = _push_all(sp, feats, s.fps, 1)
    times = np.array([d.time for d in dec])
    t_last = (feats.shape[1] - 1) / s.fps
    assert len(dec) == int(np.floor((t_last - first) / 3.0 + 1e-9)) + 1
    np.testing.assert_allclose(np.diff(times), 3.0, atol=1e-9)
    assert times[0] == pytest.approx(first)
    j = int(np.argmin(np.abs(times - tau)))
    assert abs(times[j] - tau) < 1e-9
    d = dec[j]
    assert d.num_bites == 2 and d.time_since_last_bite == pytest.approx(10.0)
    assert d.model_bite == pytest.approx((2.0, 2.0)) and d.missing == 0.0
    x = np.asarray(w.x[i])
    p = Predictor(env["bundle"]).predict_proba(x[0], x[1], x[2], [[10.0 * 0.2, 2.0]])[0]
    assert d.probability == pytest.approx(p, abs=1e-6)
    assert d.feed == (p >= 0.5)
    # the window itself is the cache's (stream up to tau only, then compare the last window)
    sp2 = StreamingPredictor(env["bundle"], start_time=0.0, first_decision_at=first)
    _push_all(sp2, feats, s.fps, 1, t_max=tau)
    for k, name in enumerate(("target", "left", "right")):
        np.testing.assert_array_equal(sp2.last_window[name], x[k])


def test_stream_missing_frames_are_filled_and_cleaned(env):
    s = _session(env, "02")
    raw = s.features.copy()
    raw[1, :, 168:170] = np.where(np.arange(raw.shape[1])[:, None] % 7 == 0, np.nan, raw[1, :, 168:170])  # RT-GENE gaps
    tau, fps = 30.0, s.fps
    gap = (tau - 2.5, tau - 1.0)
    drop = lambda t: gap[0] <= t < gap[1]
    # only exact frames count (max age below one source frame): a dropped frame is a NaN row, cleaned
    sp = StreamingPredictor(env["bundle"], start_time=0.0, max_frame_age_s=0.5 / fps)
    dec = _push_all(sp, raw, fps, 2, t_max=tau, skip=drop)
    assert [round(d.time, 6) for d in dec] == [6.0 + 3 * k for k in range(9)]  # cadence kept through the gap
    n = sp.frames + sp.context
    grid = tau - (n - 1 - np.arange(n)) / sp.fps
    l, r = codiners(2)
    exp = np.full((3, n, 173), np.nan, np.float32)
    for d_, p in enumerate((2, l, r)):
        for g, t in enumerate(grid):
            if t >= 0 and not drop(t):
                exp[d_, g] = raw[p - 1, int(round(t * fps))]
    exp = clean_frames(exp, FEATURE_GROUPS)[:, sp.context :]
    for k, name in enumerate(("target", "left", "right")):
        np.testing.assert_array_equal(sp.last_window[name], exp[k])
    assert not np.isnan(sp.last_window["left"]).any()
    missing = np.array([drop(t) for t in grid[sp.context :]]).mean()
    assert dec[-1].missing == pytest.approx(missing) and dec[-1].missing > 0
    p = Predictor(env["bundle"]).predict_proba(exp[0], exp[1], exp[2], [[tau * 0.2, 0]])[0]
    assert dec[-1].probability == pytest.approx(p, abs=1e-6)
    # default: a short dropout (one frame) holds the previous frame
    sp = StreamingPredictor(env["bundle"], start_time=0.0)
    hole = tau - 1.0
    _push_all(sp, raw, fps, 2, t_max=tau, skip=lambda t: abs(t - hole) < 1e-6)
    row = sp.last_window["left"][sp.frames - 1 - int(round((tau - hole) * sp.fps))]
    prev = raw[l - 1, int(round(hole * fps)) - 1]  # the frame 1/15 s before the hole
    assert not np.array_equal(prev[:168], raw[l - 1, int(round(hole * fps))][:168])
    np.testing.assert_array_equal(row[:168], np.nan_to_num(prev[:168]))  # OpenPose part (RT-GENE is interpolated)
    # a diner whose frames never arrive: zeros, decisions still come
    sp = StreamingPredictor(env["bundle"], start_time=0.0)
    out = []
    for k in range(int(12 * fps) + 1):
        out += sp.push_frames(k / fps, raw[0, k], raw[1, k], None)
    assert [d.time for d in out] == [6.0, 9.0, 12.0]
    assert (sp.last_window["right"] == 0).all() and out[-1].missing == pytest.approx(0.5)
    # advance() decides on time alone when no frame comes at all
    assert [d.time for d in sp.advance(18.0)] == [15.0, 18.0]


def test_stream_errors(env, tmp_path):
    sp = StreamingPredictor(env["bundle"])
    z = np.zeros(173, np.float32)
    with pytest.raises(ValueError, match=r"170 features wide; the bundle .* expects 173"):
        sp.push_frames(0.0, z, z[:170], z)
    with pytest.raises(ValueError, match="must be"):
        sp.push_frames([0.0, 0.1], z, z, z)
    sp.push_frames(1.0, z, z, z)
    with pytest.raises(ValueError, match="must not go back"):
        sp.push_frames(0.5, z, z, z)
    # an untrusted bundle is refused before any prediction
    import shutil

    bad = shutil.copytree(env["bundle"], tmp_path / "bad")
    data = bytearray((bad / "weights.safetensors").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="checksum mismatch"):
        StreamingPredictor(bad)
    with pytest.raises(BundleError, match="'face' is 140 wide"):
        StreamingPredictor(
            env["bundle"], expected_spec=[("body", 28), ("face", 141), ("gaze", 2), ("headpose", 2), ("speaking", 1)]
        )


def test_stream_accepts_full_frames_for_a_reduced_bundle(env):
    from sonnet_jax.deploy.export import export_bundle
    from tests.run_fixtures import make_run

    out = export_bundle(
        make_run(env["root"] / "run-ns", env["cache"], "couplet-tcn", drop=("speaking",)), env["root"] / "bundle-ns"
    )
    b = load_bundle(out)
    assert b.inputs.width == 172 and b.inputs.full_frame_columns() == list(range(172))
    s = _session(env)
    a, c = StreamingPredictor(b, start_time=0.0), StreamingPredictor(b, start_time=0.0)
    for k in range(int(9 * s.fps) + 1):
        da = a.push_frames(k / s.fps, s.features[0, k], s.features[1, k], s.features[2, k])  # 173 wide
        dc = c.push_frames(k / s.fps, s.features[0, k, :172], s.features[1, k, :172], s.features[2, k, :172])
        assert [d.probability for d in da] == [d.probability for d in dc]
    assert len(a.decisions) == 2


def test_baselines_share_the_interface():
    fixed, always = FixedIntervalPolicy(start_time=0.0), AlwaysFeedPolicy(start_time=0.0)
    z = np.zeros(173, np.float32)
    feeds_f, ticks_a = [], []
    for k in range(int(200 * 15) + 1):
        t = k / 15.0
        if abs(t - 100.0) < 1e-9:
            fixed.push_bite(100.0)  # a bite pushed by the robot restarts the interval
        for d in fixed.push_frames(t, z, z, z):
            if d.feed:
                feeds_f.append(d.time)
                assert d.probability == 1.0 and d.policy == "fixed-interval"
        ticks_a += [d for d in always.push_frames(t, z, z, z)]
    assert np.allclose(feeds_f, [45.0, 90.0, 147.0, 192.0])
    assert all(d.feed and d.probability == 1.0 for d in ticks_a)
    assert np.allclose([d.time for d in ticks_a], np.arange(6.0, 200.0 + 1e-9, 3.0))
    assert len(fixed.decisions) == len(ticks_a)
    with pytest.raises(ValueError, match="interval_s"):
        FixedIntervalPolicy(interval_s=0)
