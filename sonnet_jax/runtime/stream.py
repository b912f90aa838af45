"""Streaming bite-timing decisions for the robot, and baseline policies with the same interface.

The robot pushes per-frame features of the three diners as they arrive (``push_frames``) and a
bite event whenever it feeds (``push_bite``). Every ``sample_every_s`` (3 s) of stream time a
policy returns a :class:`Decision`. The learned policy (:class:`StreamingPredictor`) builds the
window it decides on like this, at tick time ``tau``:

- sample times ``tau - (T - 1 - i) / fps`` for ``i = 0 .. T - 1`` (the bundle's fps and T frames:
  the last 6 s, ending with the newest frame), plus ``context_s`` of earlier samples so that
  RT-GENE gaps crossing the window's start are interpolated from both sides;
- each sample takes, per diner, the newest pushed frame at or before it (zero-order hold: this is
  the resampling from any incoming frame rate); none within ``max_frame_age_s`` means the frame
  is missing and the whole row is NaN;
- the samples are cleaned as the training windows were (``clean_frames``: RT-GENE interpolated,
  other gaps 0). Gaps at the newest end hold the last value (the future is unknown);
- bite features at ``tau``: time since the last pushed bite strictly before ``tau`` (since the
  stream's start when there is none), multiplied by the bundle's time-since-last-bite factor
  (1/5: the robot feeds 5x slower than a person eats), and the number of bites pushed so far.

Policies never look at frames after ``tau``. A tick is evaluated as soon as a frame at or after
it arrives, or when ``advance(now)`` passes it (frames that never come count as missing).

Inputs a robot can get wrong, and what happens:

- a NaN in a pushed frame is a detector gap (cleaned as above); an infinite value is treated the
  same way (a detector that wrote ``Infinity`` delivered no value; cleaning it to +-3.4e38 made
  the model feed with p = 1): it is counted in ``nonfinite_values`` and warned about once;
- non-finite timestamps, clock values or bite times raise ``ValueError``; so does a clock going
  back (``advance(now)`` earlier than a time already seen, or one diner's frames out of order);
- the clock horizon: every stream time (timestamps, ``advance(now)``, bite times, ``start_time``,
  ``first_decision_at``) must lie within +-``STREAM_HORIZON_S`` = 2^32 s (about 136 years:
  seconds since the stream's start or the Unix epoch both fit, with float64 still resolving 1 us);
  beyond it (nanosecond timestamps, 1e22) a ``ValueError`` says so. ``sample_every_s`` lies in
  [1 ms, 1 h], ``max_frame_age_s``, ``context_s`` and the window in (0, 1 h], ``feed_duration_s``
  within the horizon;
- a clock jump over more than ``max_catchup_ticks`` ticks (default ``MAX_CATCHUP_TICKS`` = 10,
  30 s; at most ``MAX_CATCHUP_LIMIT``) decides only the newest ``max_catchup_ticks`` ticks and
  warns (``RuntimeWarning``) how many were skipped: decisions for moments long past are of no use
  to the robot. The skipped ticks are counted, not visited: one call costs O(max_catchup_ticks)
  whatever the jump, and never decides more than ``max_catchup_ticks`` ticks;
- every setting is checked at construction (finite; positive where a duration or period; in the
  ranges above).

``feed_duration_s`` (default 0): after a feed the robot is busy this long (picking food and
approaching, about 14 s in the paper's user study); ticks inside it return ``feed=False``,
``busy=True``. The fixed interval counts from the end of the busy time (the paper's 44.5 s is the
wait at the robot's waiting position).
"""

from __future__ import annotations

import bisect
import math
import os
import reprlib
import warnings
from dataclasses import dataclass

import numpy as np

from .bundle import Bundle
from .clean import clean_frames
from .predictor import Predictor

DINERS = ("target", "left", "right")
FIXED_INTERVAL_S = 44.5
MAX_CATCHUP_TICKS = 10
MAX_CATCHUP_LIMIT = 100_000  # the largest max_catchup_ticks accepted (each tick is one decision)
STREAM_HORIZON_S = float(2**32)  # |stream time| limit: float64 still resolves 1 us there (~136 years)
MIN_SAMPLE_EVERY_S = 1e-3  # decision period bounds (s)
MAX_SAMPLE_EVERY_S = 3600.0
MAX_WINDOW_S = 3600.0  # window length and frame-age bounds (s)
# time-since-last-bite factor bound: the robot 5x slower than a human gives 1/5; 1000 leaves room for
# any robot while a bite feature (<= 2^32 s x factor) stays far inside float32
MAX_TSLB_FACTOR = 1000.0
CLOCK_EPS = 1e-6


def _horizon_error(what: str, value) -> ValueError:
    return ValueError(
        f"{what}: stream time {value!r} s is beyond the clock horizon of +-{STREAM_HORIZON_S:.0f} s (2^32 s, about "
        "136 years; seconds since the stream's start or the Unix epoch: divide nanosecond or microsecond "
        "timestamps by 1e9 or 1e6)"
    )


def check_time(name: str, value) -> float:
    """A stream time setting: a finite number of seconds within +-STREAM_HORIZON_S."""
    v = check_setting(name, value, minimum=None)
    if abs(v) > STREAM_HORIZON_S:
        raise _horizon_error(name, value)
    return v


def check_timestamps(t) -> np.ndarray:
    """Frame timestamps as a non-empty 1-D float64 array: finite, within the horizon, not decreasing."""
    try:
        t = np.atleast_1d(np.asarray(t, np.float64))
    except (TypeError, ValueError):
        raise ValueError(
            f"frame timestamps must be numbers of seconds (a float or a 1-D array of floats), got "
            f"{reprlib.repr(t)} ({type(t).__name__})"
        ) from None
    if t.ndim != 1 or t.size == 0 or not np.isfinite(t).all():
        raise ValueError(f"frame timestamps must be a finite scalar or 1-D array, got {t!r}")
    if np.abs(t).max() > STREAM_HORIZON_S:
        raise _horizon_error("push_frames", float(t[np.argmax(np.abs(t))]))
    if (np.diff(t) < 0).any():
        raise ValueError("frame timestamps must not decrease within one push")
    return t


def check_setting(
    name: str, value, *, minimum: float | None = 0.0, strict: bool = True, maximum: float | None = None
) -> float:
    """``value`` as a float; ValueError unless finite, > minimum (>= when not strict), <= maximum."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if minimum is not None and (v <= minimum if strict else v < minimum):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum:g}, got {value!r}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name} must be <= {maximum:g}, got {value!r}")
    return v


@dataclass
class Decision:
    time: float  # stream time of the tick (s)
    feed: bool
    probability: float  # P(feed now); 1/0 for the baselines
    policy: str
    time_since_last_bite: float  # raw seconds since the last pushed bite (or the stream's start)
    num_bites: int
    model_bite: tuple = ()  # the bite features that entered the model (after the factor)
    missing: float = 0.0  # share of (diner, frame) samples of the window that had no frame
    busy: bool = False  # inside the feed duration of an earlier feed: no feed possible
    mouth_opening: float | None = None  # Mouth-Open policy: the measure that triggered the feed


class Clock:
    """Stream clock (finite, never backwards), bite log and busy time shared by every policy."""

    policy = "base"

    def __init__(self, *, start_time: float | None = None, feed_duration_s: float = 0.0):
        self.start_time = None if start_time is None else check_time("start_time", start_time)
        self.feed_duration_s = check_setting("feed_duration_s", feed_duration_s, strict=False, maximum=STREAM_HORIZON_S)
        self._now: float | None = None
        self._busy_until: float | None = None
        self.bites: list[float] = []
        self.decisions: list[Decision] = []

    def _clock(self, now, what: str = "advance(now)") -> float:
        try:
            now = float(now)
        except (TypeError, ValueError):
            raise ValueError(f"{what}: stream time must be a number of seconds, got {now!r}") from None
        if not math.isfinite(now):
            raise ValueError(f"{what}: stream time must be finite, got {now}")
        if abs(now) > STREAM_HORIZON_S:
            raise _horizon_error(what, now)
        if self._now is not None and now < self._now - CLOCK_EPS:
            raise ValueError(
                f"{what}: the clock went back: {now:.3f} s after {self._now:.3f} s (stream times must not decrease)"
            )
        if self.start_time is None:
            self.start_time = now
        self._now = now if self._now is None else max(self._now, now)
        return now

    def busy_at(self, t: float) -> bool:
        """Inside the feed duration of the last feed."""
        return self._busy_until is not None and t < self._busy_until - CLOCK_EPS

    def _fed(self, t: float) -> None:
        if self.feed_duration_s > 0:
            self._busy_until = t + self.feed_duration_s

    def push_bite(self, t: float) -> None:
        """The robot fed (or the diner took a bite) at stream time ``t``."""
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"bite time must be a number of seconds, got {t!r}") from None
        if not math.isfinite(t):
            raise ValueError(f"bite time must be finite, got {t}")
        if abs(t) > STREAM_HORIZON_S:
            raise _horizon_error("push_bite", t)
        bisect.insort(self.bites, t)

    def bite_state(self, tau: float) -> tuple[float, int]:
        """(seconds since the last bite strictly before tau, or since the start; number of such bites)."""
        n = int(np.searchsorted(np.asarray(self.bites, np.float64), tau - CLOCK_EPS, side="right")) if self.bites else 0
        last = self.bites[n - 1] if n > 0 else (self.start_time if self.start_time is not None else tau)
        return max(0.0, float(tau - last)), n  # 0 for a tick before the stream's start (first_decision_at)


class _Ticker(Clock):
    """A decision every ``sample_every_s`` from ``first_decision_at`` (default start + window)."""

    def __init__(
        self,
        *,
        sample_every_s: float = 3.0,
        window_seconds: float = 6.0,
        start_time: float | None = None,
        first_decision_at: float | None = None,
        feed_duration_s: float = 0.0,
        max_catchup_ticks: int = MAX_CATCHUP_TICKS,
    ):
        super().__init__(start_time=start_time, feed_duration_s=feed_duration_s)
        self.sample_every_s = check_setting(
            "sample_every_s", sample_every_s, minimum=MIN_SAMPLE_EVERY_S, strict=False, maximum=MAX_SAMPLE_EVERY_S
        )
        self.window_seconds = check_setting("window_seconds", window_seconds, maximum=MAX_WINDOW_S)
        self._first = None if first_decision_at is None else check_time("first_decision_at", first_decision_at)
        if (
            isinstance(max_catchup_ticks, bool)
            or not isinstance(max_catchup_ticks, int)
            or not 1 <= max_catchup_ticks <= MAX_CATCHUP_LIMIT
        ):
            raise ValueError(
                f"max_catchup_ticks must be an integer in [1, {MAX_CATCHUP_LIMIT}], got {max_catchup_ticks!r}"
            )
        self.max_catchup_ticks = max_catchup_ticks
        self._next: float | None = None
        self._k = 0
        self.skipped_ticks = 0

    def _ensure_ticks(self) -> None:
        if self._next is None:
            self._first = self._first if self._first is not None else self.start_time + self.window_seconds
            self._next = self._first

    @property
    def next_decision_at(self) -> float | None:
        return self._next

    def advance(self, now: float) -> list[Decision]:
        """Evaluate every tick at or before ``now`` (stream time); returns the new decisions."""
        now = self._clock(now)
        return self._run_ticks(now)

    def _run_ticks(self, now: float) -> list[Decision]:
        """Ticks ``first + k * period`` at or before ``now``: the count is computed (O(1)), the newest
        ``max_catchup_ticks`` of them are decided (O(limit)); the loop never runs more often."""
        self._ensure_ticks()
        if now + CLOCK_EPS < self._next:
            return []
        due = math.floor((now + CLOCK_EPS - self._next) / self.sample_every_s) + 1
        if due > self.max_catchup_ticks:
            skip = due - self.max_catchup_ticks
            t0 = self._next
            self._k += skip
            self._next = self._first + self._k * self.sample_every_s
            self.skipped_ticks += skip
            warnings.warn(
                f"{self.policy}: the clock jumped to {now:.3f} s; {skip} decision(s) from {t0:.3f} s to "
                f"{self._next - self.sample_every_s:.3f} s skipped, only the newest {self.max_catchup_ticks} "
                "are decided (max_catchup_ticks)",
                RuntimeWarning,
                stacklevel=3,
            )
        out = []
        for _ in range(self.max_catchup_ticks):
            if self._next > now + CLOCK_EPS:
                break
            tau = self._next
            d = self._decide(tau, self.busy_at(tau))
            if d.feed:
                self._fed(tau)
            self.decisions.append(d)
            out.append(d)
            self._k += 1
            self._next = self._first + self._k * self.sample_every_s
        return out

    # frames (baselines ignore their content) -----------------------------------------------
    def push_frames(self, t, target=None, left=None, right=None) -> list[Decision]:
        if np.size(t) == 0:
            return []
        t = check_timestamps(t)
        self._clock(float(t.max()), "push_frames")
        return self._run_ticks(self._now)

    def _decide(self, tau: float, busy: bool) -> Decision:
        raise NotImplementedError


class AlwaysFeedPolicy(_Ticker):
    """Feeds at every tick (the paper's Always Feed baseline), except while busy feeding."""

    policy = "always-feed"

    def _decide(self, tau: float, busy: bool) -> Decision:
        s, n = self.bite_state(tau)
        return Decision(tau, not busy, 0.0 if busy else 1.0, self.policy, s, n, busy=busy)


class FixedIntervalPolicy(_Ticker):
    """Feeds at the first tick at least ``interval_s`` (44.5 s, the paper's user-study baseline)
    after the end of its previous feed (feed time + ``feed_duration_s``), its last pushed bite,
    or the stream's start."""

    policy = "fixed-interval"

    def __init__(self, interval_s: float = FIXED_INTERVAL_S, **kw):
        super().__init__(**kw)
        self.interval_s = check_setting("interval_s", interval_s)
        self._last_feed: float | None = None

    def _decide(self, tau: float, busy: bool) -> Decision:
        s, n = self.bite_state(tau)
        refs = [
            self.start_time,
            self.bites[n - 1] if n else None,
            None if self._last_feed is None else self._last_feed + self.feed_duration_s,
        ]
        ref = max(v for v in refs if v is not None)
        feed = not busy and tau - ref >= self.interval_s - CLOCK_EPS
        if feed:
            self._last_feed = tau
        return Decision(tau, bool(feed), 1.0 if feed else 0.0, self.policy, s, n, busy=busy)


class StreamingPredictor(_Ticker):
    """The learned policy: a bundle's model sampled every 3 s on the last 6 s (module doc).

    ``backend`` / ``threads``: as :class:`Predictor` ("auto": ONNX Runtime when the bundle has a
    graph and onnxruntime is installed, else numpy)."""

    policy = "learned"

    def __init__(
        self,
        bundle: Bundle | Predictor | str | os.PathLike,
        *,
        expected_spec=None,
        sample_every_s: float | None = None,
        tslb_factor: float | None = None,
        start_time: float | None = None,
        first_decision_at: float | None = None,
        max_frame_age_s: float = 0.5,
        context_s: float | None = None,
        feed_duration_s: float = 0.0,
        max_catchup_ticks: int = MAX_CATCHUP_TICKS,
        backend: str = "auto",
        threads: int | None = None,
    ):
        max_frame_age_s = check_setting("max_frame_age_s", max_frame_age_s, maximum=MAX_WINDOW_S)
        if context_s is not None:
            context_s = check_setting("context_s", context_s, strict=False, maximum=MAX_WINDOW_S)
        if tslb_factor is not None:
            tslb_factor = check_setting("tslb_factor", tslb_factor, maximum=MAX_TSLB_FACTOR)
        self.predictor = (
            bundle
            if isinstance(bundle, Predictor)
            else Predictor(bundle, expected_spec=expected_spec, backend=backend, threads=threads)
        )
        b = self.bundle = self.predictor.bundle
        super().__init__(
            sample_every_s=b.sample_every_s if sample_every_s is None else sample_every_s,
            window_seconds=b.inputs.window_seconds,
            start_time=start_time,
            first_decision_at=first_decision_at,
            feed_duration_s=feed_duration_s,
            max_catchup_ticks=max_catchup_ticks,
        )
        self.tslb_factor = b.tslb_factor if tslb_factor is None else tslb_factor
        self.fps, self.frames, self.width = b.inputs.fps, b.inputs.frames, b.inputs.width
        self.max_frame_age_s = max_frame_age_s
        self.context = round((b.inputs.window_seconds if context_s is None else context_s) * b.inputs.fps)
        self._full_cols = np.asarray(b.inputs.full_frame_columns()) if b.inputs.full_frame_groups else None
        self._full_width = sum(w for _, w in b.inputs.full_frame_groups)
        self._t = {d: [] for d in DINERS}  # per diner: chunks of timestamps (n,)
        self._x = {d: [] for d in DINERS}  # ... and frames (n, W)
        self._last_t = {d: -math.inf for d in DINERS}
        self.nonfinite_values = 0
        self.last_window = None

    # frames --------------------------------------------------------------------------------
    def _rows(self, name: str, rows, n: int) -> np.ndarray:
        try:
            a = np.asarray(rows, np.float32)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"{name!r} frames must hold numbers (features as floats, NaN where a detector found nothing), "
                f"got {reprlib.repr(rows)}: {str(e)[:80]}"
            ) from None
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[0] != n:
            raise ValueError(
                f"{name!r} frames must be (W,) for one timestamp or (n, W) for n timestamps; got "
                f"{tuple(np.shape(rows))} for {n} timestamp(s)"
            )
        if a.shape[1] != self.width:
            if a.shape[1] == self._full_width and self._full_cols is not None and self._full_width != self.width:
                a = a[:, self._full_cols]
            else:
                raise ValueError(
                    f"{name!r} frames are {a.shape[1]} features wide; the bundle ({self.bundle.path}) "
                    f"expects {self.width} per diner: {self.bundle.inputs.groups}"
                    + (
                        f" (or a full {self._full_width}-wide extractor frame)"
                        if self._full_width != self.width
                        else ""
                    )
                )
        inf = np.isinf(a)
        if inf.any():
            if self.nonfinite_values == 0:
                cols = sorted(set(np.nonzero(inf)[1].tolist()))
                warnings.warn(
                    f"{name!r} frame(s) hold infinite values (columns {cols[:6]}): treated as missing "
                    "detections and cleaned like NaN; counted in nonfinite_values",
                    RuntimeWarning,
                    stacklevel=3,
                )
            self.nonfinite_values += int(inf.sum())
            a = np.where(inf, np.float32(np.nan), a)
        return a

    def push_frames(self, t, target=None, left=None, right=None) -> list[Decision]:
        """Frames at stream time(s) ``t`` (s): each diner (W,) or (n, W), NaN where a detector
        found nothing, ``None`` for a diner whose frame did not come. Returns the decisions of
        every tick this completes."""
        t = check_timestamps(t)
        rows = {}
        for name, r in zip(DINERS, (target, left, right)):
            if r is None:
                continue
            rows[name] = self._rows(name, r, t.size)
            if t[0] < self._last_t[name] - CLOCK_EPS:
                raise ValueError(
                    f"{name!r} frame at t={t[0]:.3f} s arrived after one at t={self._last_t[name]:.3f} s: "
                    "timestamps must not go back"
                )
        if self.start_time is None:
            self.start_time = float(t[0])
        if self._now is None or t[-1] > self._now:
            self._clock(float(t[-1]), "push_frames")
        for name, a in rows.items():
            self._t[name].append(t.copy())
            self._x[name].append(a)
            self._last_t[name] = float(t[-1])
        return self._run_ticks(self._now)

    def _compact(self, name: str, keep_from: float) -> tuple[np.ndarray, np.ndarray]:
        if not self._t[name]:
            return np.zeros(0), np.zeros((0, self.width), np.float32)
        t = np.concatenate(self._t[name]) if len(self._t[name]) > 1 else self._t[name][0]
        x = np.concatenate(self._x[name]) if len(self._x[name]) > 1 else self._x[name][0]
        i = max(0, int(np.searchsorted(t, keep_from, side="left")) - 1)  # keep one frame before for the hold
        t, x = t[i:], x[i:]
        self._t[name], self._x[name] = [t], [x]
        return t, x

    def window_at(self, tau: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """({diner: (T, W) cleaned window}, missing (3, T) bool) ending at ``tau``."""
        n = self.frames + self.context
        grid = tau - (n - 1 - np.arange(n)) / self.fps
        raw = np.full((3, n, self.width), np.nan, np.float32)
        got = np.zeros((3, n), bool)
        for d, name in enumerate(DINERS):
            t, x = self._compact(name, grid[0] - self.max_frame_age_s)
            if t.size == 0:
                continue
            idx = np.searchsorted(t, grid + CLOCK_EPS, side="right") - 1
            ok = (idx >= 0) & (grid - t[np.maximum(idx, 0)] <= self.max_frame_age_s + CLOCK_EPS)
            raw[d, ok] = x[idx[ok]]
            got[d] = ok
        clean = clean_frames(raw, self.bundle.inputs.groups)[:, self.context :]
        return dict(zip(DINERS, clean)), ~got[:, self.context :]

    def _decide(self, tau: float, busy: bool) -> Decision:
        win, missing = self.window_at(tau)
        s, n = self.bite_state(tau)
        bite = np.array([[s * self.tslb_factor, n]], np.float32)
        p = float(self.predictor.predict_proba(win["target"], win["left"], win["right"], bite)[0])
        self.last_window = win
        used = slice(0, 3) if self.predictor.triplet else slice(1, 3)
        return Decision(
            tau,
            p >= self.predictor.threshold and not busy,
            p,
            self.policy,
            s,
            n,
            (float(bite[0, 0]), float(bite[0, 1])),
            float(missing[used].mean()),
            busy=busy,
        )
