"""Streaming and batch inputs a robot can get wrong: non-finite values, clocks, settings; feed duration."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import shutil
import signal
import warnings

import numpy as np
import pytest

from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.runtime import (
    MAX_CATCHUP_TICKS,
    AlwaysFeedPolicy,
    BundleError,
    FixedIntervalPolicy,
    MouthOpenPolicy,
    Predictor,
    StreamingPredictor,
    clean_frames,
    load_bundle,
)
from sonnet_jax.runtime import stream as stream_mod
from sonnet_jax.runtime.manifest import manifest_digest
from sonnet_jax.runtime.stream import MAX_CATCHUP_LIMIT, MIN_SAMPLE_EVERY_S, STREAM_HORIZON_S
from sonnet_jax.spec import FEATURE_GROUPS
from tests.run_fixtures import make_run


@pytest.fixture(scope="module")
def bundle(tiny_data, tmp_path_factory):  # noqa: F811
    _, cache = tiny_data
    root = tmp_path_factory.mktemp("stream")
    return export_bundle(make_run(root / "run", cache, "couplet-sonnet"), root / "bundle")


def _frames(seconds: float, fps: float = 15.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(round(seconds * fps)) + 1
    f = rng.normal(150.0, 40.0, (3, n, 173)).astype(np.float32)
    f[:, :, 168:172] = rng.normal(0.0, 0.3, (3, n, 4))
    f[:, :, 172] = rng.random((3, n)) < 0.3
    return f


def _push(sp, f, fps=15.0, t0=0.0):
    out = []
    for k in range(f.shape[1]):
        out += sp.push_frames(t0 + k / fps, f[0, k], f[1, k], f[2, k])
    return out


# ----------------------------------------------------------------------------------------- non-finite


def test_predictor_refuses_non_finite_windows_and_bites(bundle):
    pr = Predictor(bundle, backend="numpy")
    z = np.zeros((3, 30, 173), np.float32)
    ok = np.zeros((3, 2), np.float32)
    for bad in (np.nan, np.inf, -np.inf):
        w = z.copy()
        w[1, 4, 170] = bad
        for pos in range(3):
            args = [z, z, z]
            args[pos] = w
            with pytest.raises(ValueError, match=r"hold \d NaN and \d infinite value\(s\) \(window\(s\) \[1\]\)") as e:
                pr.predict_proba(*args, ok)
            assert repr(("target", "left", "right")[pos]) in str(e.value)
    for bad in (np.nan, np.inf):
        b = ok.copy()
        b[2, 0] = bad
        with pytest.raises(ValueError, match=r"'bite' features hold .* \(window\(s\) \[2\]\).*must be finite"):
            pr.predict_proba(z, z, z, b)
    with pytest.raises(ValueError, match="must be >= 0"):
        pr.predict_proba(z, z, z, [[-1.0, 0.0]] * 3)
    with pytest.raises(ValueError, match=r"bite must be \(B, 2\)"):
        pr.predict_proba(z, z, z, np.zeros((3, 3)))
    assert np.isfinite(pr.predict_proba(z, z, z, ok)).all()


def test_clean_frames_treats_inf_as_missing():
    rng = np.random.default_rng(1)
    f = rng.normal(100, 30, (2, 40, 173)).astype(np.float32)
    g = f.copy()
    f[0, 5, 10], g[0, 5, 10] = np.inf, np.nan  # OpenPose: 0
    f[1, 7:9, 168], g[1, 7:9, 168] = -np.inf, np.nan  # RT-GENE: interpolated
    np.testing.assert_array_equal(clean_frames(f, FEATURE_GROUPS), clean_frames(g, FEATURE_GROUPS))
    f64, g2 = f.astype(np.float64), g.copy()
    f64[0, 6, 11], g2[0, 6, 11] = 1e39, np.nan  # overflows float32: infinite, so missing
    np.testing.assert_array_equal(clean_frames(f64, FEATURE_GROUPS), clean_frames(g2, FEATURE_GROUPS))
    assert clean_frames(f, FEATURE_GROUPS)[0, 5, 10] == 0.0


def test_stream_inf_value_is_a_missing_detection(bundle):
    """One Inf value made the robot feed with p = 1 (cleaned to 3.4e38); now it counts as missing."""
    f = _frames(9.0)
    k, col = 81, 60  # a face x value of the left co-diner at 5.4 s (sampled)
    with_inf, with_nan, with_max = f.copy(), f.copy(), f.copy()
    with_inf[1, k, col], with_nan[1, k, col] = np.inf, np.nan
    with_max[1, k, col] = np.finfo(np.float32).max  # what the old cleaning turned Inf into
    sp = StreamingPredictor(bundle, start_time=0.0, backend="numpy")
    with pytest.warns(RuntimeWarning, match="infinite values .* treated as missing"):
        d_inf = _push(sp, with_inf)
    assert sp.nonfinite_values == 1
    d_nan = _push(StreamingPredictor(bundle, start_time=0.0, backend="numpy"), with_nan)
    d_max = _push(StreamingPredictor(bundle, start_time=0.0, backend="numpy"), with_max)
    assert [d.time for d in d_inf] == [6.0, 9.0]
    assert [d.probability for d in d_inf] == [d.probability for d in d_nan]
    assert all(math.isfinite(d.probability) for d in d_inf)
    assert d_max[0].probability != d_inf[0].probability  # the value does reach the model: the test can fail


# ----------------------------------------------------------------------------------------- clock


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan, "soon", None])
def test_advance_refuses_non_finite_clock(bundle, bad):
    sp = StreamingPredictor(bundle, backend="numpy")
    with pytest.raises(ValueError, match="stream time must be"):
        sp.advance(bad)
    # a refused call changes nothing: the predictor is not silenced
    assert sp.start_time is None
    f = _frames(6.0)
    assert [d.time for d in _push(sp, f)] == [6.0]
    for pol in (AlwaysFeedPolicy(), FixedIntervalPolicy()):
        with pytest.raises(ValueError, match="stream time must be"):
            pol.advance(bad)


def test_clock_going_back_is_refused(bundle):
    sp = StreamingPredictor(bundle, start_time=0.0, backend="numpy")
    assert [d.time for d in sp.advance(12.0)] == [6.0, 9.0, 12.0]
    with pytest.raises(ValueError, match="the clock went back: 11.000 s after 12.000 s"):
        sp.advance(11.0)
    assert sp.advance(12.0) == []  # the same time again is fine
    pol = AlwaysFeedPolicy(start_time=0.0)
    pol.advance(30.0)
    with pytest.raises(ValueError, match="clock went back"):
        pol.advance(29.0)
    with pytest.raises(ValueError, match="clock went back"):
        pol.push_frames(20.0)
    z = np.zeros(173, np.float32)
    sp2 = StreamingPredictor(bundle, start_time=0.0, backend="numpy")
    sp2.push_frames(5.0, z, z, z)
    with pytest.raises(ValueError, match="must not go back"):
        sp2.push_frames(4.0, z, None, None)


def test_clock_jump_is_capped(bundle):
    sp = StreamingPredictor(bundle, start_time=0.0, backend="numpy")
    with pytest.warns(RuntimeWarning, match=r"1189 decision\(s\) from 6.000 s to 3570.000 s skipped"):
        out = sp.advance(3600.0)
    assert len(out) == MAX_CATCHUP_TICKS == 10
    assert [d.time for d in out] == pytest.approx([3573.0 + 3 * i for i in range(10)])
    assert sp.skipped_ticks == 1189 and all(d.missing == 1.0 for d in out)
    assert [d.time for d in sp.advance(3603.0)] == [pytest.approx(3603.0)]  # the grid goes on
    pol = FixedIntervalPolicy(start_time=0.0, max_catchup_ticks=2)
    with pytest.warns(RuntimeWarning, match="skipped"):
        out = pol.advance(600.0)
    assert [d.time for d in out] == [597.0, 600.0] and out[0].feed  # 597 - 0 >= 44.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(AlwaysFeedPolicy(start_time=0.0).advance(6.0 + 3 * 9)) == 10  # exactly the cap: no warning


BAD_SETTINGS = [
    ("max_frame_age_s", math.nan),
    ("max_frame_age_s", -0.5),
    ("max_frame_age_s", 0.0),
    ("max_frame_age_s", math.inf),
    ("max_frame_age_s", "x"),
    ("sample_every_s", math.nan),
    ("sample_every_s", 0.0),
    ("start_time", math.inf),
    ("first_decision_at", math.nan),
    ("feed_duration_s", -1.0),
    ("feed_duration_s", math.nan),
    ("max_catchup_ticks", 0),
    ("max_catchup_ticks", 1.5),
    ("tslb_factor", math.nan),
    ("tslb_factor", -0.2),
    ("context_s", -1.0),
    ("context_s", math.inf),
    # huge finite values (each hung the ticker or grew its memory without bound)
    ("sample_every_s", 1e-300),
    ("sample_every_s", 1e-4),
    ("sample_every_s", 1e9),
    ("first_decision_at", -1e300),
    ("first_decision_at", 1e22),
    ("start_time", 1e22),
    ("start_time", -1.7e18),
    ("feed_duration_s", 1e300),
    ("max_catchup_ticks", 10**12),
    ("max_frame_age_s", 1e300),
    ("tslb_factor", 1e300),  # finite, but time since the last bite x 1e300 is not in float32
    ("tslb_factor", 0.0),
]


@pytest.mark.parametrize("name,value", BAD_SETTINGS, ids=[f"{n}={v}" for n, v in BAD_SETTINGS])
def test_settings_are_validated(bundle, name, value):
    with pytest.raises(ValueError, match=name):
        StreamingPredictor(bundle, backend="numpy", **{name: value})
    if name in ("sample_every_s", "start_time", "first_decision_at", "feed_duration_s", "max_catchup_ticks"):
        with pytest.raises(ValueError, match=name):
            AlwaysFeedPolicy(**{name: value})
        with pytest.raises(ValueError, match=name):
            FixedIntervalPolicy(**{name: value})
    if name in ("start_time", "first_decision_at", "feed_duration_s", "max_frame_age_s"):
        with pytest.raises(ValueError, match=name):
            MouthOpenPolicy(**{name: value})
    with pytest.raises(ValueError, match="interval_s"):
        FixedIntervalPolicy(interval_s=math.nan)


# ----------------------------------------------------------------------------------------- feed duration


def test_feed_duration_blocks_new_feeds():
    always = AlwaysFeedPolicy(start_time=0.0, feed_duration_s=14.0, max_catchup_ticks=1000)
    ds = always.advance(60.0)
    assert [d.time for d in ds if d.feed] == [6.0, 21.0, 36.0, 51.0]
    assert all(d.busy and not d.feed for d in ds if d.time in (9.0, 12.0, 15.0, 18.0))
    fixed = FixedIntervalPolicy(start_time=0.0, feed_duration_s=14.0)
    feeds = []
    for k in range(int(250 / 3)):  # one tick at a time, pushing each feed back as a bite, as the robot does
        for d in fixed.advance(3.0 * k):
            if d.feed:
                feeds.append(d.time)
                fixed.push_bite(d.time)
    # 44.5 s from the start, then 44.5 s after the robot is back (feed + 14 s): 45, then >= 103.5 -> 105, ...
    assert feeds == [45.0, 105.0, 165.0, 225.0]
    assert [d.time for d in FixedIntervalPolicy(start_time=0.0, max_catchup_ticks=99).advance(100.0) if d.feed] == [
        45.0,
        90.0,
    ]  # without a feed duration: every 44.5 s on the 3 s grid


def test_learned_policy_respects_feed_duration(bundle, tmp_path):
    # a (legal) threshold of 0.1: the model wants to feed at nearly every tick, so the busy time shows
    low = shutil.copytree(bundle, tmp_path / "low")
    m = json.loads((low / "manifest.json").read_text())
    m["decision"]["threshold"] = 0.1
    m["manifest_sha256"] = manifest_digest(m)
    (low / "manifest.json").write_text(json.dumps(m))
    b = load_bundle(low)
    f = _frames(60.0)
    sp = StreamingPredictor(b, start_time=0.0, feed_duration_s=14.0, backend="numpy")
    ds = _push(sp, f)
    feeds = [d.time for d in ds if d.feed]
    assert len(feeds) >= 3 and np.all(np.diff(feeds) >= 14.0)
    last = None
    for d in ds:
        busy = last is not None and d.time < last + 14.0
        assert d.busy == busy and d.feed == (d.probability >= 0.1 and not busy)
        if d.feed:
            last = d.time
    assert any(d.busy and d.probability >= 0.1 for d in ds)  # a feed the busy time really held back


# ----------------------------------------------------------------------------------------- clock bounds


@contextlib.contextmanager
def finishes_within(seconds: float):
    """Fail (TimeoutError) instead of hanging when the body runs longer than ``seconds``."""

    def on_alarm(signum, frame):
        raise TimeoutError(f"did not finish within {seconds} s (a clock value made a loop run away)")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _policies(bundle):
    return [
        StreamingPredictor(bundle, start_time=0.0, backend="numpy"),
        AlwaysFeedPolicy(start_time=0.0),
        FixedIntervalPolicy(start_time=0.0),
        MouthOpenPolicy(start_time=0.0),
    ]


@pytest.mark.parametrize("value", [1e22, -1e22, 1.7e18, STREAM_HORIZON_S * 1.5])
def test_clock_beyond_the_horizon_is_refused(bundle, value):
    z = np.zeros(173, np.float32)
    with finishes_within(10):
        for pol in _policies(bundle):
            with pytest.raises(ValueError, match=r"advance\(now\): stream time .* beyond the clock horizon") as e:
                pol.advance(value)
            assert "\n" not in str(e.value) and "nanosecond" in str(e.value)
            with pytest.raises(ValueError, match=r"push_frames: stream time .* beyond the clock horizon"):
                pol.push_frames(value, z, z, z)
            with pytest.raises(ValueError, match=r"push_bite: stream time .* beyond the clock horizon"):
                pol.push_bite(value)
            assert pol.decisions == [] and pol.bites == []  # nothing was half-done
            if not isinstance(pol, MouthOpenPolicy):
                assert [d.time for d in pol.advance(9.0)] == [6.0, 9.0]  # still usable


def test_tiny_sample_period_is_refused_also_from_a_resigned_manifest(bundle, tmp_path):
    with finishes_within(10):
        for make in (
            lambda: StreamingPredictor(bundle, sample_every_s=1e-300, backend="numpy"),
            lambda: AlwaysFeedPolicy(sample_every_s=1e-300),
            lambda: FixedIntervalPolicy(sample_every_s=1e-300),
        ):
            with pytest.raises(ValueError, match=r"sample_every_s must be >= 0.001"):
                make()
        bad = shutil.copytree(bundle, tmp_path / "fast")
        m = json.loads((bad / "manifest.json").read_text())
        m["robot"]["sample_every_s"] = 1e-300
        m["manifest_sha256"] = manifest_digest(m)
        (bad / "manifest.json").write_text(json.dumps(m))
        with pytest.raises(BundleError, match=r"'robot.sample_every_s' must be a finite number in \[0.001, 600\]"):
            load_bundle(bad)
        # a Bundle object edited in memory (no loader) is refused by the streaming predictor itself
        b = load_bundle(bundle)
        b2 = dataclasses.replace(b, manifest={**b.manifest, "robot": {**b.manifest["robot"], "sample_every_s": 1e-300}})
        with pytest.raises(ValueError, match="sample_every_s"):
            StreamingPredictor(b2, backend="numpy")


def test_catch_up_over_the_whole_horizon_is_o1(bundle):
    """The largest legal jump (2 x horizon / 1 ms = 8.6e12 ticks) decides max_catchup_ticks ticks at once."""
    with finishes_within(20):
        for pol in (
            AlwaysFeedPolicy(first_decision_at=-STREAM_HORIZON_S, sample_every_s=MIN_SAMPLE_EVERY_S),
            StreamingPredictor(
                bundle, first_decision_at=-STREAM_HORIZON_S, sample_every_s=MIN_SAMPLE_EVERY_S, backend="numpy"
            ),
        ):
            with pytest.warns(RuntimeWarning, match="skipped"):
                out = pol.advance(STREAM_HORIZON_S)
            assert len(out) == MAX_CATCHUP_TICKS
            assert pol.skipped_ticks == pytest.approx(2 * STREAM_HORIZON_S / MIN_SAMPLE_EVERY_S + 1 - 10, rel=1e-9)
            t = np.array([d.time for d in out])
            assert t[-1] == pytest.approx(STREAM_HORIZON_S, abs=1e-3) and np.allclose(np.diff(t), 1e-3, atol=1e-5)
        # a raised catch-up limit costs O(limit) and is exact; beyond MAX_CATCHUP_LIMIT it is refused
        pol = AlwaysFeedPolicy(start_time=0.0, max_catchup_ticks=5000)
        with pytest.warns(RuntimeWarning, match="skipped"):
            assert len(pol.advance(1e9)) == 5000
        with pytest.raises(ValueError, match=rf"max_catchup_ticks must be an integer in \[1, {MAX_CATCHUP_LIMIT}\]"):
            AlwaysFeedPolicy(max_catchup_ticks=MAX_CATCHUP_LIMIT + 1)


def test_catch_up_limit_limits_even_without_float_resolution(monkeypatch):
    """Nanosecond timestamps (refused by the horizon) once gave ~93 decisions per push: with the horizon
    lifted, where float64 no longer resolves the 3 s grid, a push still decides at most the limit."""
    monkeypatch.setattr(stream_mod, "STREAM_HORIZON_S", 1e30)
    t0 = 1.7e18
    with finishes_within(10):
        for pol in (AlwaysFeedPolicy(start_time=t0), FixedIntervalPolicy(start_time=t0, max_catchup_ticks=3)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                counts = [len(pol.push_frames(t0 + k * 66_666_667.0)) for k in range(1, 40)]
            assert max(counts) <= pol.max_catchup_ticks and sum(counts) > 0


def test_unix_epoch_seconds_keep_the_cadence(bundle):
    """Seconds since the epoch (1.7e9) are well inside the horizon: the 3 s grid and the cap hold."""
    t0 = 1.7e9
    f = _frames(12.0)
    sp = StreamingPredictor(bundle, backend="numpy")
    ts = [d.time - t0 for d in _push(sp, f, t0=t0)]
    assert ts == pytest.approx([6.0, 9.0, 12.0], abs=1e-6)
    with pytest.warns(RuntimeWarning, match="skipped"):
        out = sp.advance(t0 + 3600.0)
    assert len(out) == MAX_CATCHUP_TICKS and out[-1].time - t0 == pytest.approx(3600.0, abs=1e-6)
    with pytest.raises(ValueError, match="nanosecond"):
        sp.push_frames(t0 * 1e9 + 3700e9, f[0, 0], f[1, 0], f[2, 0])


# ----------------------------------------------------------------------------------------- input types
@pytest.mark.parametrize(
    "frame", [["abc"] * 173, np.array(["1.0"] * 172 + ["x"]), [object()] * 173], ids=["str", "numpy-str", "object"]
)
def test_frames_that_are_not_numbers_are_refused_naming_the_diner(bundle, frame):
    sp = StreamingPredictor(bundle, backend="numpy")
    with pytest.raises(ValueError, match=r"'left' frames must hold numbers \(features as floats"):
        sp.push_frames(0.0, _frames(0.0)[0, 0], frame, None)
    assert sp.push_frames(0.0, _frames(0.0)[0, 0], None, None) == []  # nothing of the refused push was kept


@pytest.mark.parametrize("t", [object(), "noon", [1.0, object()], {"t": 1.0}], ids=["object", "str", "list", "dict"])
def test_a_timestamp_that_is_not_a_number_is_refused(bundle, t):
    f = _frames(0.0)[:, 0]
    for policy in (StreamingPredictor(bundle, backend="numpy"), AlwaysFeedPolicy(), FixedIntervalPolicy()):
        with pytest.raises(
            ValueError, match=r"frame timestamps must be numbers of seconds .*\((object|str|list|dict)\)"
        ):
            policy.push_frames(t, *f)


def test_tslb_factor_has_a_bound():
    from sonnet_jax.runtime.stream import MAX_TSLB_FACTOR

    assert MAX_TSLB_FACTOR * STREAM_HORIZON_S < np.finfo(np.float32).max  # a bite feature stays finite
