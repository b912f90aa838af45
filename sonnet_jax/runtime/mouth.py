"""Mouth-Open timing: feed when the target opens their mouth (the paper's partially autonomous baseline).

In the paper's user study the robot, holding a bite at its waiting position, says "When ready,
look at me and open your mouth" and feeds when the user's mouth opens. Here the mouth opening is
measured from the target's OpenPose face keypoints, as the reference pipeline's annotator does
(empriselab/social-dining, src/auto_annotator.py: the gap between face points 62 and 66):

    opening = |p66 - p62| / |p45 - p36|

- p62 and p66: the middle of the upper and of the lower inner lip (OpenPose's 70-point face
  model, the 68 dlib points plus 2 pupils); the reference uses their vertical pixel gap, here it
  is the Euclidean distance (the same for an upright head, robust to a tilted one);
- the face size p36 to p45 is the distance between the outer eye corners: it does not change
  when the mouth opens or the jaw drops, and it scales with the face's distance to the camera,
  so the measure is the same for a near and a far diner. An adult's outer eye corners are about
  9 cm apart and a mouth opened for a bite 2-4 cm, so an open mouth measures about 0.2-0.45,
  a closed one below 0.1; talking and chewing stay lower than a bite. The default thresholds
  sit between the synthetic generator's levels (sonnet_jax/data/synth_render.py: closed about 0.11,
  chewing and talking up to about 0.16, a bite's mouth_open about 0.25-0.33) and are
  settings: tune them on the robot's camera;
- a point OpenPose did not find is NaN or (x, y) = (0, 0) (OpenPose writes zeros with
  confidence 0; the cleaning also writes 0): the measure is then NaN (unknown), as it is when
  the eye corners are less than 1 px apart.

The policy (:class:`MouthOpenPolicy`) is a state machine on the target's frames, with
hysteresis: the mouth counts as open from ``open_threshold`` (0.22) up and as closed below
``close_threshold`` (0.16); it must have been seen closed after the robot became ready (the
prompt) before an opening counts, so a mouth already open, or still open from the last bite,
does not trigger a feed; and the mouth must stay open (not below the close threshold) for
``prompt_to_feed_s`` (0.2 s, three frames at 15 fps) after it crosses the open threshold: the
delay from the user's prompt to the feed, which also ignores a single noisy frame. While busy
(``feed_duration_s`` after a feed) openings are ignored and the policy disarms. A gap in the face
detection longer than ``max_frame_age_s`` cancels an opening in progress. With
``first_decision_at`` no feed comes before that time (frames before it still arm the policy).

Decisions come only when it feeds (a :class:`Decision` at the frame's time, ``probability`` 1,
``mouth_opening`` the measure); ``push_frames``, ``advance``, ``push_bite`` and ``decisions``
are the interface of the other policies.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from sonnet_jax.spec import FEATURE_GROUPS

from .stream import CLOCK_EPS, MAX_WINDOW_S, Clock, Decision, check_setting, check_time, check_timestamps

MOUTH_POINTS = (62, 66)  # inner lips: upper middle, lower middle (OpenPose face points)
EYE_CORNERS = (36, 45)  # outer eye corners (right, left): the face size
N_FACE = 70
OPEN_THRESHOLD = 0.22
CLOSE_THRESHOLD = 0.16
PROMPT_TO_FEED_S = 0.2
DEFAULT_LAYOUT = FEATURE_GROUPS  # the extractor's full 173-wide frame


def face_columns(groups_widths=DEFAULT_LAYOUT) -> dict[str, int]:
    """Columns of x and y of the mouth and eye-corner points in a frame laid out as ``[(group, width)]``
    (the face group holds the 70 x, then the 70 y)."""
    start = 0
    for name, width in groups_widths:
        if name == "face":
            if int(width) != 2 * N_FACE:
                raise ValueError(f"the face group must be {2 * N_FACE} wide (70 x, then 70 y), got {width}")
            return {
                f"{c}{p}": start + p + (N_FACE if c == "y" else 0)
                for p in MOUTH_POINTS + EYE_CORNERS
                for c in ("x", "y")
            }
        start += int(width)
    raise ValueError(
        f"the Mouth-Open measure needs the face keypoints; the frame layout {list(groups_widths)} has no 'face' group"
    )


def mouth_opening(frames, groups_widths=DEFAULT_LAYOUT) -> np.ndarray:
    """(..., W) frames -> (...,) mouth opening |p66 - p62| / |p45 - p36| (module doc); NaN where
    a point is missing (NaN, infinite or OpenPose's (0, 0)) or the face is under 1 px wide."""
    f = np.asarray(frames, np.float64)
    cols = face_columns(groups_widths)
    width = sum(int(w) for _, w in groups_widths)
    if f.shape[-1] != width:
        raise ValueError(f"frames must be (..., {width}) for the layout {list(groups_widths)}, got {f.shape}")

    def pt(p):
        x, y = f[..., cols[f"x{p}"]], f[..., cols[f"y{p}"]]
        bad = ~np.isfinite(x) | ~np.isfinite(y) | ((x == 0) & (y == 0))
        return np.where(bad, np.nan, x), np.where(bad, np.nan, y)

    (x62, y62), (x66, y66) = pt(62), pt(66)
    (x36, y36), (x45, y45) = pt(36), pt(45)
    face = np.hypot(x45 - x36, y45 - y36)
    face = np.where(face >= 1.0, face, np.nan)
    return np.hypot(x66 - x62, y66 - y62) / face


class MouthOpenPolicy(Clock):
    """Feeds when the target's mouth opens (module doc). Only the target's frames are read;
    full 173-wide extractor frames by default (``groups``: another layout with a face group)."""

    policy = "mouth-open"

    def __init__(
        self,
        *,
        open_threshold: float = OPEN_THRESHOLD,
        close_threshold: float = CLOSE_THRESHOLD,
        prompt_to_feed_s: float = PROMPT_TO_FEED_S,
        feed_duration_s: float = 0.0,
        max_frame_age_s: float = 0.5,
        groups=DEFAULT_LAYOUT,
        start_time: float | None = None,
        first_decision_at: float | None = None,
    ):
        super().__init__(start_time=start_time, feed_duration_s=feed_duration_s)
        self.first_decision_at = (
            None if first_decision_at is None else check_time("first_decision_at", first_decision_at)
        )
        self.open_threshold = check_setting("open_threshold", open_threshold, maximum=10.0)
        self.close_threshold = check_setting("close_threshold", close_threshold, strict=False, maximum=10.0)
        if not self.close_threshold < self.open_threshold:
            raise ValueError(
                f"close_threshold ({close_threshold}) must be below open_threshold ({open_threshold}) (hysteresis)"
            )
        self.prompt_to_feed_s = check_setting("prompt_to_feed_s", prompt_to_feed_s, strict=False, maximum=60.0)
        self.max_frame_age_s = check_setting("max_frame_age_s", max_frame_age_s, maximum=MAX_WINDOW_S)
        self.groups = tuple((str(n), int(w)) for n, w in groups)
        self.width = sum(w for _, w in self.groups)
        face_columns(self.groups)
        self.armed = False  # the mouth was seen closed since the robot became ready
        self.opening_since: float | None = None
        self.last_opening = float("nan")
        self._last_seen: float | None = None  # time of the last frame with a measurable mouth
        self._last_t = -np.inf
        self.nonfinite_values = 0

    def advance(self, now: float) -> list[Decision]:
        """Moves the clock (validated); a Mouth-Open feed needs a frame, so this returns []."""
        now = self._clock(now)
        if (
            self.opening_since is not None
            and self._last_seen is not None
            and now - self._last_seen > self.max_frame_age_s + CLOCK_EPS
        ):
            self.opening_since = None
        return []

    def push_frames(self, t, target=None, left=None, right=None) -> list[Decision]:
        """The target's frame(s) at time(s) ``t``: (W,) or (n, W), NaN where the detector found
        nothing; ``left``/``right`` are accepted and ignored."""
        t = check_timestamps(t)
        if target is None:
            return self.advance(max(float(t[-1]), self._now if self._now is not None else -np.inf))
        a = np.asarray(target, np.float64)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape != (t.size, self.width):
            raise ValueError(
                f"'target' frames must be ({self.width},) or (n, {self.width}) for the layout "
                f"{list(self.groups)}; got {tuple(np.shape(target))} for {t.size} timestamp(s)"
            )
        if t[0] < self._last_t - CLOCK_EPS:
            raise ValueError(
                f"'target' frame at t={t[0]:.3f} s arrived after one at t={self._last_t:.3f} s: "
                "timestamps must not go back"
            )
        if np.isinf(a).any():
            if self.nonfinite_values == 0:
                warnings.warn(
                    "'target' frame(s) hold infinite values: treated as missing detections",
                    RuntimeWarning,
                    stacklevel=2,
                )
            self.nonfinite_values += int(np.isinf(a).sum())
        if self._now is None or t[-1] > self._now:
            self._clock(float(t[-1]), "push_frames")
        self._last_t = float(t[-1])
        out = []
        for tk, m in zip(t.tolist(), mouth_opening(a, self.groups).tolist()):
            d = self._step(tk, m)
            if d is not None:
                self.decisions.append(d)
                out.append(d)
        return out

    def _step(self, t: float, m: float) -> Decision | None:
        self.last_opening = m
        if self.busy_at(t):
            self.armed, self.opening_since = False, None
            return None
        if math.isnan(m):  # the mouth is not visible
            if (
                self.opening_since is not None
                and self._last_seen is not None
                and t - self._last_seen > self.max_frame_age_s + CLOCK_EPS
            ):
                self.opening_since = None
            return None
        self._last_seen = t
        if m < self.close_threshold:
            self.armed, self.opening_since = True, None
            return None
        if self.opening_since is None:
            if self.armed and m >= self.open_threshold:
                self.opening_since = t
            else:
                return None
        if t - self.opening_since < self.prompt_to_feed_s - CLOCK_EPS:
            return None
        if self.first_decision_at is not None and t < self.first_decision_at - CLOCK_EPS:
            return None  # not deciding yet: the opening stays pending
        s, n = self.bite_state(t)
        self.armed, self.opening_since = False, None
        self._fed(t)
        return Decision(t, True, 1.0, self.policy, s, n, mouth_opening=float(m))
