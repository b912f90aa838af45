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
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from .bundle import Bundle
from .clean import clean_frames
from .predictor import Predictor

DINERS = ("target", "left", "right")
FIXED_INTERVAL_S = 44.5
_EPS = 1e-6


@dataclass
class Decision:
    time: float                   # stream time of the tick (s)
    feed: bool
    probability: float            # P(feed now); 1/0 for the baselines
    policy: str
    time_since_last_bite: float   # raw seconds since the last pushed bite (or the stream's start)
    num_bites: int
    model_bite: tuple = ()        # the bite features that entered the model (after the factor)
    missing: float = 0.0          # share of (diner, frame) samples of the window that had no frame


class _Ticker:
    """Tick clock and bite log shared by every policy."""

    policy = "base"

    def __init__(self, *, sample_every_s: float = 3.0, window_seconds: float = 6.0, start_time: float | None = None,
                 first_decision_at: float | None = None):
        if not sample_every_s > 0:
            raise ValueError(f"sample_every_s must be > 0, got {sample_every_s}")
        self.sample_every_s = float(sample_every_s)
        self.window_seconds = float(window_seconds)
        self.start_time = None if start_time is None else float(start_time)
        self._first = None if first_decision_at is None else float(first_decision_at)
        self._next: float | None = None
        self._k = 0
        self.bites: list[float] = []
        self.decisions: list[Decision] = []

    # clock ---------------------------------------------------------------------------------
    def _ensure_clock(self, t: float) -> None:
        if self.start_time is None:
            self.start_time = float(t)
        if self._next is None:
            self._first = self._first if self._first is not None else self.start_time + self.window_seconds
            self._next = self._first

    @property
    def next_decision_at(self) -> float | None:
        return self._next

    def advance(self, now: float) -> list[Decision]:
        """Evaluate every tick at or before ``now`` (stream time); returns the new decisions."""
        self._ensure_clock(now)
        out = []
        while self._next <= now + _EPS:
            d = self._decide(self._next)
            self.decisions.append(d)
            out.append(d)
            self._k += 1
            self._next = self._first + self._k * self.sample_every_s
        return out

    # bites ---------------------------------------------------------------------------------
    def push_bite(self, t: float) -> None:
        """The robot fed (or the diner took a bite) at stream time ``t``."""
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"bite time must be finite, got {t}")
        self.bites.append(t)
        self.bites.sort()

    def bite_state(self, tau: float) -> tuple[float, int]:
        """(seconds since the last bite strictly before tau, or since the start; number of such bites)."""
        n = int(np.searchsorted(np.asarray(self.bites, np.float64), tau - _EPS, side="right")) if self.bites else 0
        last = self.bites[n - 1] if n > 0 else (self.start_time if self.start_time is not None else tau)
        return float(tau - last), n

    # frames (baselines ignore their content) -----------------------------------------------
    def push_frames(self, t, target=None, left=None, right=None) -> list[Decision]:
        t = np.atleast_1d(np.asarray(t, np.float64))
        if t.size == 0:
            return []
        self._ensure_clock(float(t[0]))
        return self.advance(float(t.max()))

    def _decide(self, tau: float) -> Decision:
        raise NotImplementedError


class AlwaysFeedPolicy(_Ticker):
    """Feeds at every tick (the paper's Always Feed baseline)."""

    policy = "always-feed"

    def _decide(self, tau: float) -> Decision:
        s, n = self.bite_state(tau)
        return Decision(tau, True, 1.0, self.policy, s, n)


class FixedIntervalPolicy(_Ticker):
    """Feeds at the first tick at least ``interval_s`` (44.5 s, the paper's user-study baseline)
    after its previous feed or pushed bite (or the stream's start)."""

    policy = "fixed-interval"

    def __init__(self, interval_s: float = FIXED_INTERVAL_S, **kw):
        super().__init__(**kw)
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.interval_s = float(interval_s)
        self._last_feed: float | None = None

    def _decide(self, tau: float) -> Decision:
        s, n = self.bite_state(tau)
        ref = max(v for v in (self._last_feed, self.bites[n - 1] if n else None, self.start_time) if v is not None)
        feed = tau - ref >= self.interval_s - _EPS
        if feed:
            self._last_feed = tau
        return Decision(tau, bool(feed), 1.0 if feed else 0.0, self.policy, s, n)


class StreamingPredictor(_Ticker):
    """The learned policy: a bundle's model sampled every 3 s on the last 6 s (module doc)."""

    policy = "learned"

    def __init__(self, bundle: Bundle | Predictor | str | os.PathLike, *, expected_spec=None,
                 sample_every_s: float | None = None, tslb_factor: float | None = None,
                 start_time: float | None = None, first_decision_at: float | None = None,
                 max_frame_age_s: float = 0.5, context_s: float | None = None):
        self.predictor = bundle if isinstance(bundle, Predictor) else Predictor(bundle, expected_spec=expected_spec)
        b = self.bundle = self.predictor.bundle
        super().__init__(sample_every_s=b.sample_every_s if sample_every_s is None else sample_every_s,
                         window_seconds=b.window_seconds, start_time=start_time, first_decision_at=first_decision_at)
        self.tslb_factor = b.tslb_factor if tslb_factor is None else float(tslb_factor)
        self.fps, self.frames, self.width = b.fps, b.frames, b.width
        self.max_frame_age_s = float(max_frame_age_s)
        self.context = int(round((b.window_seconds if context_s is None else context_s) * b.fps))
        self._full_cols = np.asarray(b.full_frame_columns()) if b.full_frame_groups else None
        self._full_width = sum(w for _, w in b.full_frame_groups)
        self._t = {d: [] for d in DINERS}      # per diner: chunks of timestamps (n,)
        self._x = {d: [] for d in DINERS}      # ... and frames (n, W)
        self._last_t = {d: -math.inf for d in DINERS}
        self.last_window = None

    # frames --------------------------------------------------------------------------------
    def _rows(self, name: str, rows, n: int) -> np.ndarray:
        a = np.asarray(rows, np.float32)
        if a.ndim == 1:
            a = a[None]
        if a.ndim != 2 or a.shape[0] != n:
            raise ValueError(f"{name!r} frames must be (W,) for one timestamp or (n, W) for n timestamps; got "
                             f"{tuple(np.shape(rows))} for {n} timestamp(s)")
        if a.shape[1] != self.width:
            if a.shape[1] == self._full_width and self._full_cols is not None and self._full_width != self.width:
                return a[:, self._full_cols]
            raise ValueError(f"{name!r} frames are {a.shape[1]} features wide; the bundle ({self.bundle.path}) expects "
                             f"{self.width} per diner: {self.bundle.groups}"
                             + (f" (or a full {self._full_width}-wide extractor frame)"
                                if self._full_width != self.width else ""))
        return a

    def push_frames(self, t, target=None, left=None, right=None) -> list[Decision]:
        """Frames at stream time(s) ``t`` (s): each diner (W,) or (n, W), NaN where a detector
        found nothing, ``None`` for a diner whose frame did not come. Returns the decisions of
        every tick this completes."""
        t = np.atleast_1d(np.asarray(t, np.float64))
        if t.ndim != 1 or t.size == 0 or not np.isfinite(t).all():
            raise ValueError(f"frame timestamps must be a finite scalar or 1-D array, got {t!r}")
        if (np.diff(t) < 0).any():
            raise ValueError("frame timestamps must not decrease within one push")
        self._ensure_clock(float(t[0]))
        for name, rows in zip(DINERS, (target, left, right)):
            if rows is None:
                continue
            a = self._rows(name, rows, t.size)
            if t[0] < self._last_t[name] - _EPS:
                raise ValueError(f"{name!r} frame at t={t[0]:.3f} s arrived after one at t={self._last_t[name]:.3f} s: "
                                 "timestamps must not go back")
            self._t[name].append(t.copy())
            self._x[name].append(a)
            self._last_t[name] = float(t[-1])
        return self.advance(float(t[-1]))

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
            idx = np.searchsorted(t, grid + _EPS, side="right") - 1
            ok = (idx >= 0) & (grid - t[np.maximum(idx, 0)] <= self.max_frame_age_s + _EPS)
            raw[d, ok] = x[idx[ok]]
            got[d] = ok
        clean = clean_frames(raw, self.bundle.groups)[:, self.context:]
        return dict(zip(DINERS, clean)), ~got[:, self.context:]

    def _decide(self, tau: float) -> Decision:
        win, missing = self.window_at(tau)
        s, n = self.bite_state(tau)
        bite = np.array([[s * self.tslb_factor, n]], np.float32)
        p = float(self.predictor.predict_proba(win["target"], win["left"], win["right"], bite)[0])
        self.last_window = win
        used = slice(0, 3) if self.predictor.triplet else slice(1, 3)
        return Decision(tau, p >= self.predictor.threshold, p, self.policy, s, n,
                        (float(bite[0, 0]), float(bite[0, 1])), float(missing[used].mean()))
