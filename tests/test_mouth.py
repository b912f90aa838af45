"""Mouth-Open timing on hand-made face keypoints: the measure, hysteresis, prompt-to-feed delay, busy time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sonnet_jax.runtime import MouthOpenPolicy, mouth_opening
from sonnet_jax.runtime.mouth import face_columns
from sonnet_jax.spec import FEATURE_GROUPS

FPS = 15.0
FACE0 = 28  # face group starts after the 28 body columns: x of point p at 28 + p, y at 98 + p


def face_frame(opening: float, *, eyes=90.0, angle=0.0, scale=1.0, origin=(300.0, 200.0)) -> np.ndarray:
    """One 173-wide frame whose face has outer eye corners `eyes` px apart and inner lips 62/66
    `opening * eyes` apart, rotated by `angle` and scaled by `scale` about `origin`."""
    f = np.zeros(173, np.float32)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-40, 40, (70, 2))  # the other points: anywhere on the face
    pts[36], pts[45] = (-eyes / 2, -30.0), (eyes / 2, -30.0)
    pts[62], pts[66] = (2.0, 40.0), (2.0, 40.0 + opening * eyes)
    c, s = math.cos(angle), math.sin(angle)
    pts = scale * pts @ np.array([[c, s], [-s, c]]) + np.asarray(origin)
    f[FACE0 : FACE0 + 70], f[FACE0 + 70 : FACE0 + 140] = pts[:, 0], pts[:, 1]
    f[:FACE0] = 123.0
    return f


def test_measure_by_hand():
    assert face_columns()["x62"] == FACE0 + 62 and face_columns()["y66"] == FACE0 + 70 + 66
    for op in (0.0, 0.1, 0.3):
        base = mouth_opening(face_frame(op))
        assert base == pytest.approx(op, abs=1e-6)
        # the same for a tilted, a nearer (bigger) and a farther face
        assert mouth_opening(face_frame(op, angle=0.5)) == pytest.approx(op, abs=1e-5)
        assert mouth_opening(face_frame(op, scale=2.5)) == pytest.approx(op, abs=1e-6)
        assert mouth_opening(face_frame(op, scale=0.4)) == pytest.approx(op, abs=1e-5)
    frames = np.stack([face_frame(0.05), face_frame(0.3)])
    np.testing.assert_allclose(mouth_opening(frames), [0.05, 0.3], atol=1e-6)
    np.testing.assert_allclose(mouth_opening(frames[None]), [[0.05, 0.3]], atol=1e-6)  # any leading axes


def test_measure_missing_points():
    for p, c in ((62, 0), (66, 70), (36, 0), (45, 70)):
        f = face_frame(0.3)
        f[FACE0 + c + p] = np.nan
        assert np.isnan(mouth_opening(f))
        g = face_frame(0.3)
        g[FACE0 + p] = g[FACE0 + 70 + p] = 0.0  # OpenPose's "not found" (and the cleaning's)
        assert np.isnan(mouth_opening(g))
        h = face_frame(0.3)
        h[FACE0 + c + p] = np.inf
        assert np.isnan(mouth_opening(h))
    assert np.isnan(mouth_opening(face_frame(0.3, eyes=0.5)))  # a face under 1 px
    # other layouts: the face group found by name; none -> a clear error
    sub = [("face", 140), ("gaze", 2), ("headpose", 2), ("speaking", 1)]
    assert mouth_opening(face_frame(0.2)[FACE0:], sub) == pytest.approx(0.2, abs=1e-6)
    with pytest.raises(ValueError, match="no 'face' group"):
        mouth_opening(np.zeros(5), [("gaze", 2), ("headpose", 2), ("speaking", 1)])
    with pytest.raises(ValueError, match=r"\(\.\.\., 173\)"):
        mouth_opening(np.zeros(170))


def run(policy, openings, t0=0.0):
    """Push one frame per value (None = no face: NaN frame) at 15 fps; returns the feed times."""
    out = []
    for k, op in enumerate(openings):
        f = face_frame(op) if op is not None else np.full(173, np.nan, np.float32)
        for d in policy.push_frames(t0 + k / FPS, f):
            assert d.feed and d.policy == "mouth-open" and d.probability == 1.0
            out.append(round(d.time, 6))
    return out


def seq(*parts):
    """[(seconds, opening), ...] -> one value per 15 fps frame."""
    return [op for secs, op in parts for _ in range(int(round(secs * FPS)))]


def test_feeds_after_the_prompt_to_feed_delay():
    pol = MouthOpenPolicy(start_time=0.0)
    feeds = run(pol, seq((2, 0.05), (0.6, 0.3), (2, 0.05)))
    # opens at frame 30 (2.0 s); fed once it has stayed open 0.2 s: frame 33
    assert feeds == [round(33 / FPS, 6)]
    assert pol.decisions[0].mouth_opening == pytest.approx(0.3, abs=1e-6)
    # a longer delay: later; a delay longer than the opening: no feed
    assert run(MouthOpenPolicy(start_time=0.0, prompt_to_feed_s=0.4), seq((2, 0.05), (0.6, 0.3))) == [
        round(36 / FPS, 6)
    ]
    assert run(MouthOpenPolicy(start_time=0.0, prompt_to_feed_s=1.0), seq((2, 0.05), (0.6, 0.3), (1, 0.05))) == []


def test_hysteresis_and_noise():
    # one noisy frame above the open threshold: no feed (it falls below "closed" before the delay)
    assert run(MouthOpenPolicy(start_time=0.0), seq((2, 0.05), (1 / FPS, 0.3), (2, 0.05))) == []
    # between the thresholds the mouth stays open: 0.3 for 1 frame then 0.18 (< open 0.22, >= closed 0.16)
    assert run(MouthOpenPolicy(start_time=0.0), seq((2, 0.05), (1 / FPS, 0.3), (0.5, 0.18))) == [round(33 / FPS, 6)]
    # ... but 0.18 alone never opens it
    assert run(MouthOpenPolicy(start_time=0.0), seq((2, 0.05), (2, 0.18))) == []
    # dropping below the close threshold cancels an opening in progress
    assert (
        run(MouthOpenPolicy(start_time=0.0), seq((2, 0.05), (2 / FPS, 0.3), (1 / FPS, 0.1), (2 / FPS, 0.3), (1, 0.05)))
        == []
    )


def test_needs_a_closed_mouth_after_the_prompt_and_after_each_feed():
    # open from the first frame (never seen closed): nothing until it closes and opens again
    pol = MouthOpenPolicy(start_time=0.0)
    feeds = run(pol, seq((2, 0.3), (1, 0.05), (1, 0.3)))
    assert feeds == [round(45 / FPS + 0.2, 6)]
    # one long opening feeds once, not every 0.2 s
    assert len(run(MouthOpenPolicy(start_time=0.0), seq((1, 0.05), (5, 0.3)))) == 1


def test_busy_time_ignores_openings():
    pol = MouthOpenPolicy(start_time=0.0, feed_duration_s=5.0)
    frames = (
        [0.05] * 15
        + [0.3] * 9  # frames 0-23: opens at 15 (1.0 s), fed at 18 (1.2 s): busy to 6.2 s
        + [0.05] * 21
        + [0.3] * 9  # 24-53: an opening at 45 (3.0 s), while busy: ignored
        + [0.05] * 30
        + [0.3] * 21  # 54-104: opens at 84 (5.6 s), still open when the busy time ends
        + [0.05] * 9
        + [0.3] * 9  # 105-122: closed, then an opening at 114 (7.6 s): fed at 117
        + [0.05] * 15
    )
    assert run(pol, frames) == [round(18 / FPS, 6), round(117 / FPS, 6)]


def test_detection_gaps_and_first_decision():
    # a short face dropout (2 frames) inside an opening does not cancel it
    assert run(MouthOpenPolicy(start_time=0.0), seq((1, 0.05), (2 / FPS, 0.3), (2 / FPS, None), (1, 0.3))) != []
    # a gap longer than max_frame_age_s cancels it: the frames after the gap are a new opening (fed 0.2 s later)
    pol = MouthOpenPolicy(start_time=0.0, max_frame_age_s=0.1)
    feeds = run(pol, seq((1, 0.05), (2 / FPS, 0.3), (1, None), (0.5, 0.3)))
    assert feeds == [round((15 + 2 + 15 + 3) / FPS, 6)]
    # no feed before first_decision_at; an opening pending at that time feeds then
    pol = MouthOpenPolicy(start_time=0.0, first_decision_at=3.0)
    assert run(pol, seq((1, 0.05), (3, 0.3))) == [3.0]


def test_interface_and_validation():
    pol = MouthOpenPolicy(start_time=0.0)
    pol.push_bite(0.5)
    run(pol, seq((1, 0.05), (0.5, 0.3)))
    d = pol.decisions[-1]
    assert d.num_bites == 1 and d.time_since_last_bite == pytest.approx(d.time - 0.5)
    assert pol.advance(10.0) == []
    with pytest.raises(ValueError, match="clock went back"):
        pol.advance(9.0)
    with pytest.raises(ValueError, match="must not go back"):
        pol.push_frames(1.0, face_frame(0.1))
    with pytest.raises(ValueError, match="stream time must be finite"):
        pol.advance(math.nan)
    with pytest.raises(ValueError, match=r"\(173,\) or \(n, 173\)"):
        pol.push_frames(11.0, np.zeros(170))
    assert pol.push_frames(11.0, None, np.zeros(173), np.zeros(173)) == []  # no target frame: nothing
    for kw in (
        {"open_threshold": 0.1, "close_threshold": 0.2},
        {"open_threshold": math.nan},
        {"close_threshold": -1},
        {"prompt_to_feed_s": math.inf},
        {"feed_duration_s": -2},
        {"max_frame_age_s": 0},
    ):
        with pytest.raises(ValueError):
            MouthOpenPolicy(**kw)
    with pytest.raises(ValueError, match="no 'face' group"):
        MouthOpenPolicy(groups=[("gaze", 2)])
    # frames in batches give the same feeds as one at a time
    vals = seq((1, 0.05), (0.5, 0.3), (1, 0.05), (0.5, 0.3))
    frames = np.stack([face_frame(v) for v in vals])
    a = MouthOpenPolicy(start_time=0.0)
    batched = [round(x.time, 6) for x in a.push_frames(np.arange(len(vals)) / FPS, frames)]
    assert batched == run(MouthOpenPolicy(start_time=0.0), vals) and len(batched) == 2
    assert FEATURE_GROUPS[1] == ("face", 140)
