"""Synthetic HHCD-like sessions: three diners, a conversation, bites, and the per-frame features.

`generate(cfg)` returns `(sessions, events)`; `write_synth(out, cfg)` writes a sessions directory
(see `sonnet_jax.data.session`) with `labels.csv` derived from its events by `labels.derive_labels`,
the path real annotations take (the reference rule by default; `cfg.negatives`). `docs/synthetic.md`
describes the model, every parameter and what it plants. Statistics of the output (timing
statistics compared against HHCD, feature ranges) are in `sonnet_jax.data.synth_stats`.

How a session is made (all times in seconds):

1. Length: truncated normal (HHCD: 21-55 min, mean 37, sd 9) times `duration_scale`.
2. Conversation: a semi-Markov chain over who holds the turn (lognormal turns, exponential
   pauses, sometimes a long lull), plus short backchannels of listeners.
3. Bites, on a 0.1 s grid: each diner has an "eating clock" that runs at
   speed r(t) * social(t) * sync(t); a food_lifted happens when the clock has run a drawn amount
   (gamma bulk + lognormal tail); a per-diner factor makes fast and slow eaters. r(t) is the meal
   curve (rising to `eating_peak_min`, then falling, zero after the diner's last bite); social(t)
   slows the clock while the diner speaks and speeds it while a co-diner speaks; sync(t) speeds it
   shortly after a co-diner's food_lifted. `social_strength` scales every one of those couplings
   (at 0 the clock runs at r(t): a diner's bites are then independent of the conversation and of
   the co-diners).
4. Annotations around each food_lifted: food_entered, one food_to_mouth (before the next lift),
   mouth_open just before it, and drink_*.
5. Rendering at `cfg.fps`: body/face keypoints (seat template + sway + jitter + head motion +
   a reach of the dominant wrist/elbow before each food_lifted, the hand to the mouth and back,
   speech gestures, unannotated decoy reaches, mouth opening/chewing/speech), gaze (fixations,
   looking at the current speaker, at the plate around own bites), head pose (gaze, lagged and
   noisy), speaking status (NaN in session 09), detector gaps (NaN runs) and detector errors
   (keypoint glitches, head-pose flips: the real ranges' extremes).

Determinism: one `SeedSequence(seed, spawn_key=(session_index,))` per session, split into
independent streams (length, conversation, bites, annotations, rendering, gaps), so a session
does not depend on how many sessions are generated, and the events do not depend on `fps`.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import lfilter

from sonnet_jax.data.events import EVENT_COLUMNS, check_events
from sonnet_jax.data.labels import NEGATIVES, derive_labels
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.spec import (
    FRAME_WIDTH,
    NO_SPEAKING_SESSIONS,
    POSITIONS,
    SOURCE_FPS,
    codiners,
    diner_id,
    group_slices,
)

DT = 0.1  # seconds per step of the bite / conversation simulation grid

UTENSILS = ("fork", "knife", "spoon", "chopsticks", "hand", "empty")
_MAIN_UTENSIL_P = {"fork": 0.45, "chopsticks": 0.25, "spoon": 0.15, "hand": 0.15}
_OTHER_UTENSIL_P = {"fork": 0.3, "knife": 0.25, "spoon": 0.15, "chopsticks": 0.05, "hand": 0.15, "empty": 0.10}


@dataclass(frozen=True)
class SynthConfig:
    """Every knob of the generator. Defaults are the "paper" preset (HHCD's size); see docs/synthetic.md."""

    # --- size
    sessions: int = 30
    seed: int = 0
    fps: float = 30.0  # frame rate of the features (labels are always 30 fps)
    duration_min: tuple[float, float] = (21.0, 55.0)  # session length bounds (min)
    duration_mean_min: float = 37.0
    duration_sd_min: float = 9.0
    duration_scale: float = 1.0  # multiplies session length (and the meal curve's time axis)
    # --- labels.csv: the negative windows (labels.derive_labels): "reference" (the reference pipeline's
    # rule, as for real data) or "random" (same counts, seeded random places; docs/synthetic.md)
    negatives: str = "reference"
    # --- couplings between a diner's bites and the others' signals: all scaled by this (0..1)
    social_strength: float = 1.0
    speak_suppression: float = 2.0  # log-speed of the eating clock lost while the diner speaks
    listen_boost: float = 0.9  # log-speed gained while a co-diner speaks
    bite_sync: float = 1.5  # relative speed-up after a co-diner's food_lifted
    bite_sync_window_s: tuple[float, float] = (1.0, 5.0)  # ... from/to this long after it
    # --- bite timing (eating-clock seconds) and the meal curve
    gap_bulk_mean_s: float = 6.25  # usual clock amount between two food_lifted
    gap_bulk_shape: float = 3.0  # gamma shape of that bulk
    gap_long_prob: float = 0.10  # fraction of long pauses between bites
    gap_long_median_s: float = 45.0  # their lognormal median
    gap_long_sigma: float = 0.6  # and log-sd (heavy tail)
    eating_peak_min: float = 3.5  # the clock speed rises until here (min, scaled) ...
    eating_start_rate: float = 0.35  # ... from this clock speed at the start ...
    eating_end_rate: float = 0.45  # ... and falls to this at the diner's last bite
    diner_rate_sigma: float = 0.75  # log-sd of a per-diner eating speed (mean 1): fast and slow eaters
    meal_end_fraction: float = 0.15  # mean fraction of the session after a diner's last bite
    lift_to_mouth_mean_s: float = 1.8  # food_lifted -> food_to_mouth (HHCD 1.8 +- 4.0)
    lift_to_mouth_sd_s: float = 4.0
    mouth_open_lead_mean_s: float = 0.3  # mouth_open -> food_to_mouth (HHCD 0.3 +- 0.2)
    mouth_open_lead_sd_s: float = 0.2
    entered_prob: float = 0.88  # share of food_lifted with a food_entered (HHCD 6000/6830)
    entered_beta: tuple[float, float] = (0.55, 0.62)  # food_entered sits this Beta fraction back in the gap
    drink_gap_mean_s: float = 144.0  # mean time between drink_lifted of a diner
    # --- conversation (turn-taking)
    turn_mean_s: float = 3.5  # mean turn length (lognormal, log-sd 0.7)
    pause_mean_s: float = 0.9  # mean pause between turns (exponential)
    lull_prob: float = 0.1  # share of pauses that are long lulls ...
    lull_mean_s: float = 8.0  # ... of this mean length
    same_speaker_prob: float = 0.3  # after a pause the same diner goes on
    backchannel_prob: float = 0.25  # per listener and turn: a 0.3-0.8 s "mm-hm"
    # --- own-signal cues (not scaled by social_strength)
    gaze_to_speaker: float = 0.75  # per turn: a listener looks at the speaker
    plate_gaze_prob: float = 0.5  # per bite: the diner looks at the plate from the reach on
    headpose_lag_s: float = 0.3  # head pose follows gaze this much later ...
    headpose_gain: float = 0.7  # ... with this gain ...
    headpose_noise: float = 0.05  # ... plus AR(1) noise (rad)
    reach_amplitude_px: float = 30.0  # wrist displacement toward the plate before food_lifted
    reach_s: tuple[float, float] = (1.0, 3.0)  # reach duration (uniform)
    reach_hidden_prob: float = 0.35  # share of reaches that are small (hand already near the plate)
    decoy_rate_per_min: float = 2.0  # unannotated reach-like hand movements
    gesture_px: float = 12.0  # wrist gesturing while speaking (sd, px)
    mouth_open_px: float = 18.0  # lower lip drop during mouth_open (lips 62-66 then ~25 px apart)
    # --- detector gaps
    openpose_miss_per_min: float = 1.0  # runs with no OpenPose person (body+face NaN)
    openpose_miss_mean_s: float = 0.6
    rtgene_miss_per_min: float = 2.0  # extra runs with no RT-GENE output (gaze+headpose NaN)
    rtgene_miss_mean_s: float = 0.8
    # --- detector errors (the real ranges' extremes): a keypoint put somewhere else in the image for a
    # few frames, and RT-GENE head-pose fits that flip (first angle + pi, second to about +-pi/2)
    keypoint_glitch_per_min: float = 2.0  # runs of one misplaced OpenPose point, per diner-minute
    keypoint_glitch_mean_s: float = 0.15
    headpose_flip_per_min: float = 0.5  # runs of a flipped head pose, per diner-minute
    headpose_flip_mean_s: float = 0.5

    def __post_init__(self):
        if not (isinstance(self.sessions, int) and 1 <= self.sessions <= 99):
            raise ValueError(f"sessions must be an int in 1..99, got {self.sessions!r}")
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if not 0.0 <= self.social_strength <= 1.0:
            raise ValueError(f"social_strength must be in [0, 1], got {self.social_strength}")
        lo, hi = self.duration_min
        if not 0 < lo <= hi:
            raise ValueError(f"duration_min must be (low, high) minutes with 0 < low <= high, got {self.duration_min}")
        if self.negatives not in NEGATIVES:
            raise ValueError(f"negatives must be one of {NEGATIVES}, got {self.negatives!r}")
        if not self.diner_rate_sigma >= 0:
            raise ValueError(f"diner_rate_sigma must be >= 0, got {self.diner_rate_sigma}")
        for name in (
            "keypoint_glitch_per_min",
            "keypoint_glitch_mean_s",
            "headpose_flip_per_min",
            "headpose_flip_mean_s",
            "mouth_open_px",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.duration_scale > 0:
            raise ValueError(f"duration_scale must be > 0, got {self.duration_scale}")
        for name in (
            "gaze_to_speaker",
            "plate_gaze_prob",
            "gap_long_prob",
            "entered_prob",
            "lull_prob",
            "same_speaker_prob",
            "backchannel_prob",
            "reach_hidden_prob",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        a, b = self.reach_s
        if not 0 < a <= b:
            raise ValueError(f"reach_s must be (low, high) seconds with 0 < low <= high, got {self.reach_s}")
        a, b = self.bite_sync_window_s
        if not 0 < a < b:
            raise ValueError(f"bite_sync_window_s must be (from, to) with 0 < from < to, got {self.bite_sync_window_s}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "SynthConfig":
        """ "tiny" (unit tests), "quick" (the demo), "paper" (the default, HHCD's size) plus overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown synthetic preset {name!r}; choose from {sorted(PRESETS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(f"unknown SynthConfig field(s) {unknown}")
        return cls(**{**PRESETS[name], **overrides})

    @classmethod
    def from_params(cls, params: dict) -> "SynthConfig":
        """Inverse of `dataclasses.asdict` after a JSON round trip (lists back to tuples)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(params) - set(fields))
        if unknown:
            raise ValueError(f"unknown SynthConfig field(s) {unknown}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})


PRESETS: dict[str, dict] = {
    "tiny": {"sessions": 4, "fps": 15.0, "duration_scale": 1.5 / 37.0},
    "quick": {"sessions": 30, "fps": 15.0, "duration_scale": 3.5 / 37.0},
    "paper": {},  # HHCD's size
}


# ============================================================================ random streams

_STREAMS = ("length", "conversation", "bites", "annotations", "render", "gaps")


def _rngs(cfg: SynthConfig, idx: int) -> dict[str, np.random.Generator]:
    ss = np.random.SeedSequence(entropy=int(cfg.seed), spawn_key=(int(idx),))
    return {k: np.random.default_rng(c) for k, c in zip(_STREAMS, ss.spawn(len(_STREAMS)))}


def _lognormal_ms(rng, mean, sd, size=None):
    """Lognormal with the given mean and sd."""
    s2 = math.log(1.0 + (sd / mean) ** 2)
    return rng.lognormal(math.log(mean) - s2 / 2, math.sqrt(s2), size)


def _gamma_ms(rng, mean, sd, size=None):
    k = (mean / sd) ** 2
    return rng.gamma(k, mean / k, size)


# ============================================================================ simulation (events)


@dataclass
class _Plan:
    """Everything about one session except the rendered frames."""

    session: str
    duration: float  # seconds (whole seconds)
    turns: np.ndarray  # (k, 3): speaker index 0-2, start, end
    speech: list  # per diner: (m, 2) speaking intervals (turns + backchannels)
    bites: list  # per diner: dict of arrays lift, mouth, reach, amp, hidden, open_start ...
    drinks: list  # per diner: (m, 3): entered, lifted, to_mouth
    decoys: list  # per diner: (m, 6): start, at plate, leave, back, amplitude, angle
    rows: list  # event table rows


def _duration(cfg: SynthConfig, rng) -> float:
    lo, hi = cfg.duration_min
    for _ in range(10000):
        d = rng.normal(cfg.duration_mean_min, cfg.duration_sd_min)
        if lo <= d <= hi:
            break
    else:
        d = min(max(cfg.duration_mean_min, lo), hi)
    return float(max(30.0, round(d * 60.0 * cfg.duration_scale)))


def _conversation(cfg: SynthConfig, rng, duration: float):
    talk = rng.dirichlet([5.0, 5.0, 5.0])
    turns = []
    t, prev = float(rng.uniform(0.0, 3.0)), -1
    s2 = math.log(1.0 + 0.7**2)
    mu = math.log(cfg.turn_mean_s) - s2 / 2
    while t < duration:
        if prev >= 0 and rng.random() < cfg.same_speaker_prob:
            spk = prev
        else:
            w = talk.copy()
            if prev >= 0:
                w[prev] = 0.0
            spk = int(rng.choice(3, p=w / w.sum()))
        dur = float(rng.lognormal(mu, math.sqrt(s2)))
        turns.append((spk, t, min(t + dur, duration)))
        t += dur
        pause = rng.exponential(cfg.lull_mean_s) if rng.random() < cfg.lull_prob else rng.exponential(cfg.pause_mean_s)
        t += 0.15 + pause
        prev = spk
    turns = np.array(turns, dtype=np.float64).reshape(-1, 3)
    speech = [[] for _ in range(3)]
    for spk, a, b in turns:
        speech[int(spk)].append((a, b))
        for lis in range(3):
            if lis != spk and b - a > 1.5 and rng.random() < cfg.backchannel_prob:
                s = rng.uniform(a + 0.3, b - 1.0)
                speech[lis].append((s, min(s + rng.uniform(0.3, 0.8), duration)))
    speech = [np.array(sorted(s), dtype=np.float64).reshape(-1, 2) for s in speech]
    return turns, speech


def _raster(intervals: np.ndarray, n: int, step: float) -> np.ndarray:
    """bool (n,): sample k (time k*step) lies in some [start, end)."""
    d = np.zeros(n + 1, dtype=np.int32)
    if len(intervals):
        a = np.clip(np.ceil(intervals[:, 0] / step - 1e-9).astype(np.int64), 0, n)
        b = np.clip(np.ceil(intervals[:, 1] / step - 1e-9).astype(np.int64), 0, n)
        np.add.at(d, a, 1)
        np.add.at(d, b, -1)
    return np.cumsum(d[:n]) > 0


def _gap_draw(cfg: SynthConfig, rng) -> float:
    if rng.random() < cfg.gap_long_prob:
        return float(rng.lognormal(math.log(cfg.gap_long_median_s), cfg.gap_long_sigma))
    return float(rng.gamma(cfg.gap_bulk_shape, cfg.gap_bulk_mean_s / cfg.gap_bulk_shape))


def _meal_curve(cfg: SynthConfig, t: np.ndarray, t_end: float) -> np.ndarray:
    peak = cfg.eating_peak_min * 60.0 * cfg.duration_scale
    r0, r1 = cfg.eating_start_rate, cfg.eating_end_rate
    rise = r0 + (1.0 - r0) * np.clip(t / peak, 0.0, 1.0)
    fall = r1 + (1.0 - r1) * np.exp(-3.0 * np.clip((t - peak) / max(t_end - peak, 1e-6), 0.0, 1.0))
    r = np.where(t < peak, rise, fall)
    r[t >= t_end] = 0.0
    return r


def _bites(cfg: SynthConfig, rng, duration: float, speech: list) -> list[dict]:
    """Event-driven simulation of the three eating clocks on the DT grid."""
    n = int(math.ceil(duration / DT))
    t = (np.arange(n) + 0.5) * DT
    s = cfg.social_strength
    spk = np.stack([_raster(speech[i], n, DT) for i in range(3)])
    mf = cfg.meal_end_fraction
    after = rng.beta(1.5, 1.5 * (1 - mf) / mf, 3) if mf > 0 else np.zeros(3)
    t_end = duration * (1.0 - np.minimum(0.6, after))
    w0, w1 = cfg.bite_sync_window_s
    sync_frac = 2.0 * (w1 - w0) / 23.6  # expected share of time a diner's clock is boosted by a co-diner
    sg = cfg.diner_rate_sigma
    rate = rng.lognormal(-sg * sg / 2.0, sg, 3) if sg > 0 else np.ones(3)
    speed = np.empty((3, n))
    for i in range(3):
        other = spk[[j for j in range(3) if j != i]].any(0)
        m = np.exp(s * (-cfg.speak_suppression * spk[i] + cfg.listen_boost * other))
        on = t < t_end[i]
        m /= m[on].mean() if on.any() else 1.0
        speed[i] = DT * rate[i] * _meal_curve(cfg, t, t_end[i]) * m / (1.0 + s * cfg.bite_sync * sync_frac)
    lifts, mouth, mouth_end, back = ([[] for _ in range(3)] for _ in range(4))
    start = np.array([int(rng.uniform(3.0, 25.0) * cfg.duration_scale**0.5 / DT) for _ in range(3)])
    theta = np.array([_gap_draw(cfg, rng) * 0.5 for _ in range(3)])
    acc = np.zeros(3)
    now = 0
    boost = 1.0 + s * cfg.bite_sync
    a_steps, b_steps = int(round(w0 / DT)), int(round(w1 / DT))

    def candidate(i: int) -> float:
        p = max(now, int(start[i]))
        need = theta[i] - acc[i]
        while p < n:
            q = min(n, p + 4096)
            cs = np.cumsum(speed[i, p:q])
            k = int(np.searchsorted(cs, need, side="left"))
            if k < len(cs):
                return p + k
            need -= cs[-1] if len(cs) else 0.0
            p = q
        return math.inf

    cand = [candidate(i) for i in range(3)]
    while True:
        i = int(np.argmin(cand))
        c = cand[i]
        if not np.isfinite(c):
            break
        c = int(c)
        for j in range(3):
            if j != i:
                p = max(now, int(start[j]))
                if c > p:
                    acc[j] += speed[j, p:c].sum()
        now = c
        tl = (c + rng.random()) * DT
        m = min(
            float(_lognormal_ms(rng, max(cfg.lift_to_mouth_mean_s - 0.45, 0.05), cfg.lift_to_mouth_sd_s)) + 0.45, 60.0
        )
        hold, ret = float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.6, 1.5))
        lifts[i].append(tl)
        mouth[i].append(tl + m)
        mouth_end[i].append(tl + m + hold)
        back[i].append(tl + m + hold + ret)
        acc[i] = 0.0
        theta[i] = _gap_draw(cfg, rng)
        start[i] = int(math.ceil((tl + m + hold + ret + 0.2) / DT))  # the clock restarts once the hand is back
        if s > 0 and cfg.bite_sync > 0:
            for j in range(3):
                if j != i:
                    speed[j, min(n, c + a_steps) : min(n, c + b_steps)] *= boost
        cand = [candidate(j) for j in range(3)]
    out = []
    for i in range(3):
        out.append(
            {
                "lift": np.array(lifts[i]),
                "mouth": np.array(mouth[i]),
                "mouth_end": np.array(mouth_end[i]),
                "back": np.array(back[i]),
                "t_end": float(t_end[i]),
            }
        )
    return out


def _annotate(cfg: SynthConfig, rng, session: str, duration: float, bites: list):
    """Event rows, bite details for rendering, drinks and decoys (per diner)."""
    rows = []
    drinks, decoys = [], []
    for i, pos in enumerate(POSITIONS):
        d = diner_id(session, pos)
        b = bites[i]
        lift, mouth = b["lift"], b["mouth"]
        k = len(lift)
        names = list(_MAIN_UTENSIL_P)
        main = names[int(rng.choice(len(names), p=np.array(list(_MAIN_UTENSIL_P.values()))))]
        onames = list(_OTHER_UTENSIL_P)
        op = np.array(list(_OTHER_UTENSIL_P.values()))
        utensil = [
            main if rng.random() < 0.85 else onames[int(rng.choice(len(onames), p=op / op.sum()))] for _ in range(k)
        ]
        reach = rng.uniform(cfg.reach_s[0], cfg.reach_s[1], k)
        prev_free = np.concatenate([[0.0], b["back"][:-1]]) if k else np.zeros(0)  # hand back from the last bite
        reach = np.minimum(reach, np.maximum(0.2, lift - prev_free))
        amp = cfg.reach_amplitude_px * rng.lognormal(0.0, 0.35, k)
        hidden = rng.random(k) < cfg.reach_hidden_prob
        amp = np.where(hidden, amp * 0.2, amp)
        ang = rng.normal(0.0, 0.35, k)
        lead = np.minimum(
            _gamma_ms(rng, cfg.mouth_open_lead_mean_s, cfg.mouth_open_lead_sd_s, k),
            np.maximum(mouth - lift - 0.05, 0.02),
        )
        open_start = mouth - lead
        open_end = mouth + rng.uniform(0.2, 0.6, k)
        has_entered = rng.random(k) < cfg.entered_prob
        frac = rng.beta(cfg.entered_beta[0], cfg.entered_beta[1], k)
        avail = np.maximum(lift - prev_free, 0.0)
        entered = lift - frac * avail
        lift_end = np.minimum(lift + rng.uniform(0.3, 0.8, k), np.maximum(mouth - 0.02, lift + 0.05))
        mouth_end = b["mouth_end"]
        for j in range(k):
            u = utensil[j]
            if has_entered[j]:
                rows.append((session, d, "food_entered", entered[j], min(entered[j] + 0.5, lift[j]), u))
            rows.append((session, d, "food_lifted", lift[j], lift_end[j], u))
            rows.append((session, d, "mouth_open", open_start[j], open_end[j], u))
            rows.append((session, d, "food_to_mouth", mouth[j], mouth_end[j], u))
        b.update(
            reach=reach,
            amp=amp,
            ang=ang,
            open_start=open_start,
            open_end=open_end,
            hand=1 if rng.random() < 0.85 else -1,
            chew=rng.uniform(4.0, 12.0, k),
        )
        # busy intervals (reach start .. hand back) that drinks and decoys avoid
        busy = np.stack([lift - reach - 1.0, b["back"] + 0.5], 1) if k else np.zeros((0, 2))

        def free(a, z):
            return not (len(busy) and ((busy[:, 0] < z) & (busy[:, 1] > a)).any())

        # drinks: Poisson over the meal
        dr = []
        t0 = lift[0] if k else 0.0
        t = t0 + rng.exponential(cfg.drink_gap_mean_s)
        vessel = "bottle" if rng.random() < 0.5 else "cup"
        while t < b["t_end"]:
            dl = min(float(_lognormal_ms(rng, 4.0, 9.0)), 40.0)
            dm = min(float(_lognormal_ms(rng, 3.0, 5.0)) + 0.8, 20.0)
            e, l, mth = t, t + dl, t + dl + dm
            if mth + 2.0 < duration and free(e - 1.0, mth + 2.0):
                dr.append((e, l, mth))
                rows.append((session, d, "drink_entered", e, min(e + 0.5, l), vessel))
                rows.append((session, d, "drink_lifted", l, l + 0.5, vessel))
                rows.append((session, d, "drink_to_mouth", mth, mth + rng.uniform(1.0, 3.0), vessel))
                busy = np.concatenate([busy, [[e - 1.0, mth + 4.0]]])
            t += rng.exponential(cfg.drink_gap_mean_s)
        drinks.append(np.array(dr, dtype=np.float64).reshape(-1, 3))
        # decoys: unannotated reach-like movements
        dc = []
        t = rng.exponential(60.0 / cfg.decoy_rate_per_min) if cfg.decoy_rate_per_min > 0 else math.inf
        while t < duration - 5.0:
            up = rng.uniform(cfg.reach_s[0], cfg.reach_s[1])
            hold = rng.uniform(0.2, 1.5)
            back = rng.uniform(0.6, 1.5)
            if free(t, t + up + hold + back):
                dc.append(
                    (t, t + up, t + up + hold, t + up + hold + back, rng.lognormal(0.0, 0.35), rng.normal(0, 0.5))
                )
            t += rng.exponential(60.0 / cfg.decoy_rate_per_min)
        decoys.append(np.array(dc, dtype=np.float64).reshape(-1, 6))
    return rows, drinks, decoys


def _plan(cfg: SynthConfig, idx: int) -> _Plan:
    rng = _rngs(cfg, idx)
    session = f"{idx + 1:02d}"
    duration = _duration(cfg, rng["length"])
    turns, speech = _conversation(cfg, rng["conversation"], duration)
    bites = _bites(cfg, rng["bites"], duration, speech)
    rows, drinks, decoys = _annotate(cfg, rng["annotations"], session, duration, bites)
    return _Plan(session, duration, turns, speech, bites, drinks, decoys, rows)


def _events_frame(rows: list) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=list(EVENT_COLUMNS))
    df["start_ms"] = np.round(df["start_ms"].astype(np.float64) * 1000.0).astype(np.int64)
    df["end_ms"] = np.round(df["end_ms"].astype(np.float64) * 1000.0).astype(np.int64)
    return check_events(df)


# ============================================================================ rendering

# Body template (neck-relative, px, y down), in spec.BODY25_KEEP order:
# nose, neck, RShoulder, RElbow, RWrist, LShoulder, LElbow, LWrist, MidHip, RHip, LHip, REye, LEye, REar.
_BODY = np.array(
    [
        (0, -70),
        (0, 0),
        (-110, 10),
        (-150, 150),
        (-110, 270),
        (110, 10),
        (150, 150),
        (110, 270),
        (0, 330),
        (-60, 330),
        (60, 330),
        (-20, -90),
        (20, -90),
        (-45, -80),
    ],
    dtype=np.float64,
)
_HEAD_PTS = [0, 11, 12, 13]
_R_ELBOW, _R_WRIST, _L_ELBOW, _L_WRIST = 3, 4, 6, 7
_MOUTH_REL = np.array([0.0, -40.0])  # mouth position relative to the neck
_FACE_UNIT = 55.0  # px per face-template unit


def _face_template() -> np.ndarray:
    """70 OpenPose face points (68 dlib + 2 pupils) relative to the nose tip, in face units, y down."""
    p = []
    for i in range(17):  # jaw
        a = math.pi * i / 16
        p.append((-0.95 * math.cos(a), -0.35 + 1.35 * math.sin(a)))
    for side in (-1, 1):  # brows 17-21 (right), 22-26 (left)
        xs = np.linspace(-0.8, -0.15, 5) if side < 0 else np.linspace(0.15, 0.8, 5)
        for x in xs:
            p.append((x, -0.85 - 0.08 * math.cos((abs(x) - 0.47) * 3)))
    for y in np.linspace(-0.65, -0.1, 4):  # nose bridge 27-30
        p.append((0.0, y))
    for x in np.linspace(-0.25, 0.25, 5):  # nose bottom 31-35
        p.append((x, 0.05 - 0.04 * (1 - abs(x) / 0.25)))
    for cx in (-0.42, 0.42):  # eyes 36-41, 42-47
        for a in np.linspace(0, 2 * math.pi, 6, endpoint=False):
            p.append((cx - 0.14 * math.cos(a), -0.55 - 0.05 * math.sin(a)))
    for a in np.linspace(0, 2 * math.pi, 12, endpoint=False):  # outer mouth 48-59
        p.append((-0.45 * math.cos(a), 0.45 - 0.16 * math.sin(a)))
    for a in np.linspace(0, 2 * math.pi, 8, endpoint=False):  # inner mouth 60-67
        p.append((-0.32 * math.cos(a), 0.45 - 0.06 * math.sin(a)))
    p.append((-0.42, -0.55))  # pupils 68, 69
    p.append((0.42, -0.55))
    return np.array(p, dtype=np.float64)


_FACE = _face_template()
_LOWER_LIP = np.array([55, 56, 57, 58, 59, 65, 66, 67])  # points that drop when the mouth opens (y > centre)
_CHIN = np.array([6, 7, 8, 9, 10])


def _ar1(rng, shape, tau_frames: float, sd: float) -> np.ndarray:
    """Stationary AR(1) noise along axis 0 with time constant `tau_frames` and sd `sd`."""
    a = math.exp(-1.0 / max(tau_frames, 1e-6))
    e = rng.standard_normal(shape)
    zi = a * sd * rng.standard_normal((1,) + tuple(shape[1:]))
    y, _ = lfilter([sd * math.sqrt(1.0 - a * a)], [1.0, -a], e, axis=0, zi=zi)
    return y


def _lowpass(x: np.ndarray, tau_frames: float) -> np.ndarray:
    a = math.exp(-1.0 / max(tau_frames, 1e-6))
    zi = a * x[:1]
    y, _ = lfilter([1.0 - a], [1.0, -a], x, axis=0, zi=zi)
    return y


def _keyframes(out: np.ndarray, fps: float, keys: list) -> None:
    """Add a smoothstep path through (time, displacement) keys to out (n, 2); keys start and end at 0."""
    n = out.shape[0]
    for (ta, pa), (tb, pb) in zip(keys[:-1], keys[1:]):
        fa, fb = max(0, int(math.ceil(ta * fps))), min(n, int(math.ceil(tb * fps)))
        if fb <= fa or tb <= ta:
            continue
        s = (np.arange(fa, fb) / fps - ta) / (tb - ta)
        w = (s * s * (3.0 - 2.0 * s))[:, None]
        out[fa:fb] += np.asarray(pa) + (np.asarray(pb) - np.asarray(pa)) * w


def _rot(v: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _gaze_targets(cfg: SynthConfig, rng, plan: _Plan, i: int, n: int, dirs: dict) -> np.ndarray:
    """(n, 2) target gaze direction per DT step for diner i."""
    pos = POSITIONS[i]
    left, right = codiners(pos)
    idx_of = {left - 1: "left", right - 1: "right"}
    out = np.empty((n, 2))
    # background fixations
    k = 0
    while k < n:
        length = max(2, int(rng.exponential(1.5) / DT))
        u = rng.random()
        if u < 0.55:
            d = dirs["plate"]
        elif u < 0.7:
            d = dirs["left"]
        elif u < 0.85:
            d = dirs["right"]
        else:
            d = np.array([rng.uniform(-0.4, 0.2), rng.uniform(-0.35, 0.5)])
        out[k : k + length] = d + rng.normal(0, 0.03, 2)
        k += length
    # conversation: listeners look at the speaker, the speaker at an addressee
    for spk, a, b in plan.turns:
        spk = int(spk)
        if rng.random() >= cfg.gaze_to_speaker:
            continue
        if spk != i:
            ka, kb = int((a + 0.3) / DT), int((b + 0.3) / DT)
            out[ka:kb] = dirs[idx_of[spk]] + rng.normal(0, 0.03, 2)
        else:
            t = a
            while t < b:
                seg = min(b, t + rng.uniform(1.5, 3.5))
                out[int(t / DT) : int(seg / DT)] = dirs["left" if rng.random() < 0.5 else "right"] + rng.normal(
                    0, 0.03, 2
                )
                t = seg
    # own bites and drinks: look at the plate / the drink
    bt = plan.bites[i]
    for lift, reach, mouth in zip(bt["lift"], bt["reach"], bt["mouth"]):
        if rng.random() < cfg.plate_gaze_prob:
            out[max(0, int((lift - rng.uniform(0.3, 1.0) * reach) / DT)) : int((mouth + 0.2) / DT)] = dirs["plate"]
    for _e, l, m in plan.drinks[i]:
        out[max(0, int((l - 1.0) / DT)) : int(m / DT)] = dirs["drink"]
    return out


def _render(cfg: SynthConfig, plan: _Plan, idx: int) -> Session:
    rng = _rngs(cfg, idx)
    rr, rg = rng["render"], rng["gaps"]
    fps = float(cfg.fps)
    n = int(round(plan.duration * fps))
    n_steps = int(math.ceil(plan.duration / DT))
    tf = np.arange(n) / fps
    step_of = np.minimum((tf / DT).astype(np.int64), n_steps - 1)
    sl = group_slices()
    feats = np.empty((3, n, FRAME_WIDTH), dtype=np.float32)
    has_sp = plan.session not in NO_SPEAKING_SESSIONS
    lag = int(round(cfg.headpose_lag_s * fps))
    for i in range(3):
        sc = rr.uniform(0.85, 1.15)
        neck = np.array([320.0 + rr.normal(0, 20), 270.0 + rr.normal(0, 15)])
        off = rr.normal(0, 0.06, 4)
        dirs = {
            "plate": np.array([0.85 + off[0], 0.0 + off[1]]),
            "left": np.array([0.05 + off[2], 0.42 + off[3]]),
            "right": np.array([0.05 + off[2], -0.33 + off[3]]),
            "drink": np.array([0.55 + off[0], 0.3 * (1 if rr.random() < 0.5 else -1)]),
        }
        # ---- speaking
        speaking = _raster(plan.speech[i], n, 1.0 / fps).astype(np.float64)
        # ---- gaze and head pose
        tgt = _gaze_targets(cfg, rr, plan, i, n_steps, dirs)[step_of]
        gaze = _lowpass(tgt, 0.06 * fps) + _ar1(rr, (n, 2), 0.4 * fps, 0.04) + rr.normal(0, 0.015, (n, 2))
        hp_src = np.concatenate([np.repeat(gaze[:1], lag, 0), gaze[: n - lag]]) if lag > 0 else gaze
        head = (
            cfg.headpose_gain * _lowpass(hp_src, 0.25 * fps)
            + rr.normal(0, 0.08, 2)
            + _ar1(rr, (n, 2), 0.8 * fps, cfg.headpose_noise)
        )
        # ---- body
        sway = _ar1(rr, (n, 2), 3.0 * fps, 6.0)
        head_px = np.stack([-head[:, 1] * 70.0, (head[:, 0] - 0.4) * 40.0], 1)
        body = np.broadcast_to(_BODY * sc + neck, (n, 14, 2)).copy()
        body += sway[:, None, :]
        body[:, _HEAD_PTS] += head_px[:, None, :]
        bt = plan.bites[i]
        hand = bt["hand"]  # +1 right hand (image left), -1 left hand
        wr, el = (_R_WRIST, _R_ELBOW) if hand > 0 else (_L_WRIST, _L_ELBOW)
        ow, oe = (_L_WRIST, _L_ELBOW) if hand > 0 else (_R_WRIST, _R_ELBOW)
        arm = np.zeros((n, 2))  # dominant wrist displacement
        arm2 = np.zeros((n, 2))  # other wrist
        plate_dir = np.array([hand * 0.8, 0.6])
        to_mouth = (_MOUTH_REL - _BODY[wr]) * sc + np.array([15.0 * hand, 0.0])
        for j in range(len(bt["lift"])):
            lift, mouth, r = bt["lift"][j], bt["mouth"][j], bt["reach"][j]
            v = _rot(plate_dir, bt["ang"][j] * hand) * bt["amp"][j] * sc
            keys = [
                (lift - r, (0.0, 0.0)),
                (lift, v),
                (mouth, to_mouth),
                (bt["mouth_end"][j], to_mouth),
                (bt["back"][j], (0.0, 0.0)),
            ]
            if mouth - lift < 0.05:
                keys = [keys[0], keys[1], (lift + 0.05, to_mouth)] + keys[3:]
            _keyframes(arm, fps, keys)
        for _e, l, m in plan.drinks[i]:
            v = np.array([-hand * 90.0, 40.0]) * sc
            mth = (_MOUTH_REL - _BODY[ow]) * sc
            _keyframes(arm2, fps, [(l - 1.2, (0, 0)), (l, v), (m, mth), (m + 1.0, mth), (m + 2.0, (0, 0))])
        for a, p, hld, z, amp, ang in plan.decoys[i]:
            v = _rot(plate_dir, ang * hand) * cfg.reach_amplitude_px * amp * sc
            _keyframes(arm, fps, [(a, (0, 0)), (p, v), (hld, v), (z, (0, 0))])
        spk_s = _lowpass(speaking, 0.3 * fps)
        gest = _ar1(rr, (n, 4), 0.3 * fps, cfg.gesture_px) * spk_s[:, None]
        posture = _ar1(rr, (n, 4), 20.0 * fps, 12.0)
        arm += gest[:, :2] + posture[:, :2]
        arm2 += gest[:, 2:] * 0.6 + posture[:, 2:]
        body[:, wr] += arm
        body[:, el] += 0.45 * arm
        body[:, ow] += arm2
        body[:, oe] += 0.45 * arm2
        body += _ar1(rr, (n, 14, 2), 0.2 * fps, 1.5)
        body += rr.standard_normal((n, 14, 2), dtype=np.float32)
        # ---- face
        face = rr.standard_normal((n, 70, 2), dtype=np.float32)
        face *= np.float32(0.8)
        face += (_FACE * _FACE_UNIT * sc).astype(np.float32)[None]
        face += body[:, None, 0, :].astype(np.float32)
        mouth_dy = np.zeros(n)
        tmp = np.zeros((n, 2))
        for a, z in zip(bt["open_start"], bt["open_end"]):
            _keyframes(
                tmp,
                fps,
                [(a - 0.1, (0, 0)), (a + 0.05, (0, cfg.mouth_open_px)), (z, (0, cfg.mouth_open_px)), (z + 0.2, (0, 0))],
            )
        mouth_dy += tmp[:, 1]
        chew = np.zeros(n)
        for me, dur in zip(bt["mouth_end"], bt["chew"]):
            fa, fb = int(me * fps), min(n, int((me + dur) * fps))
            if fb > fa:
                chew[fa:fb] = 1.0
        phase = rr.uniform(0, 2 * math.pi, 2)
        mouth_dy += 3.0 * chew * (0.5 + 0.5 * np.sin(2 * math.pi * 1.4 * tf + phase[0]))
        mouth_dy += 2.5 * speaking * (0.5 + 0.5 * np.sin(2 * math.pi * 4.5 * tf + phase[1]))
        face[:, _LOWER_LIP, 1] += mouth_dy[:, None]
        face[:, _CHIN, 1] += 0.6 * mouth_dy[:, None]
        # ---- detector gaps
        op = _runs(rg, n, fps, plan.duration, cfg.openpose_miss_per_min, cfg.openpose_miss_mean_s)
        rt = _runs(rg, n, fps, plan.duration, cfg.rtgene_miss_per_min, cfg.rtgene_miss_mean_s) | op
        _glitch_keypoints(rg, body, face, fps, plan.duration, cfg.keypoint_glitch_per_min, cfg.keypoint_glitch_mean_s)
        head = _flip_headpose(rg, head, fps, plan.duration, cfg.headpose_flip_per_min, cfg.headpose_flip_mean_s)
        f = feats[i]
        f[:, sl["body"]] = np.concatenate([body[..., 0], body[..., 1]], 1)
        f[:, sl["face"]] = np.concatenate([face[..., 0], face[..., 1]], 1)
        f[:, sl["gaze"]] = gaze
        f[:, sl["headpose"]] = head
        f[:, sl["speaking"]] = speaking[:, None] if has_sp else np.nan
        f[op, : sl["face"].stop] = np.nan
        f[rt, sl["gaze"].start : sl["headpose"].stop] = np.nan
    return Session(plan.session, fps, feats, has_speaking=has_sp)


# Image boxes of the keypoint glitches: the ranges seen in HHCD, px.
BODY_BOX = (-150.0, 800.0)
FACE_BOX = (-100.0, 450.0)


def _glitch_keypoints(
    rng, body: np.ndarray, face: np.ndarray, fps: float, duration: float, per_min: float, mean_s: float
) -> None:
    """In place: short runs in which one body or face point sits at a random place of its image box
    (OpenPose attaching a point to the wrong blob), the source of the real ranges' extremes."""
    n = body.shape[0]
    k = int(rng.poisson(per_min * duration / 60.0))
    starts = rng.uniform(0, duration, k)
    lengths = rng.exponential(mean_s, k) + 1.0 / fps
    is_face = rng.random(k) < 0.5
    point = np.where(is_face, rng.integers(0, 70, k), rng.integers(0, 14, k))
    where = rng.random((k, 2))
    for a, ln, f, p, w in zip(starts, lengths, is_face, point, where):
        fa, fb = int(math.ceil(a * fps)), min(n, int(math.ceil((a + ln) * fps)))
        lo, hi = FACE_BOX if f else BODY_BOX
        (face if f else body)[fa:fb, p] = lo + w * (hi - lo)


def _flip_headpose(rng, head: np.ndarray, fps: float, duration: float, per_min: float, mean_s: float) -> np.ndarray:
    """Runs in which the head-pose fit flips: first angle + pi (wrapped to [-pi, pi)), second angle
    reflected toward +-pi/2. Gives the real ranges (about +-pi and +-pi/2)."""
    flip = _runs(rng, head.shape[0], fps, duration, per_min, mean_s)
    out = head.copy()
    out[flip, 0] = (head[flip, 0] + 2.0 * np.pi) % (2.0 * np.pi) - np.pi
    h1 = head[flip, 1]
    out[flip, 1] = np.clip(np.where(h1 >= 0, np.pi / 2, -np.pi / 2) - h1, -np.pi / 2, np.pi / 2)
    return out


def _runs(rng, n: int, fps: float, duration: float, per_min: float, mean_s: float) -> np.ndarray:
    """bool (n,): random runs of missing frames (Poisson starts, exponential lengths, a few long ones)."""
    k = int(rng.poisson(per_min * duration / 60.0))
    starts = rng.uniform(0, duration, k)
    lengths = rng.exponential(mean_s, k) * np.where(rng.random(k) < 0.03, 10.0, 1.0) + 1.0 / fps
    return _raster(np.stack([starts, starts + lengths], 1), n, 1.0 / fps)


# ============================================================================ public API


def generate_events(cfg: SynthConfig) -> tuple[pd.DataFrame, dict[str, float]]:
    """The events table and each session's length in seconds, without rendering frames (fast)."""
    rows, durations = [], {}
    for idx in range(cfg.sessions):
        p = _plan(cfg, idx)
        rows += p.rows
        durations[p.session] = p.duration
    return _events_frame(rows), durations


def generate(cfg: SynthConfig) -> tuple[list[Session], pd.DataFrame]:
    """Sessions (features at cfg.fps) and the events table (same events for any fps)."""
    sessions, rows = [], []
    for idx in range(cfg.sessions):
        p = _plan(cfg, idx)
        rows += p.rows
        sessions.append(_render(cfg, p, idx))
    return sessions, _events_frame(rows)


def generate_session(cfg: SynthConfig, idx: int) -> Session:
    """Session `idx` (0-based) alone, rendered as `generate(cfg)` renders it (it does not depend on the others)."""
    return _render(cfg, _plan(cfg, idx), idx)


def n_frames_30(sessions: list[Session]) -> dict[str, int]:
    """Session -> number of 30 fps frames (the label table's frame rate), whatever the sessions' fps."""
    return {s.session: int(round(s.n_frames * SOURCE_FPS / s.fps)) for s in sessions}


def write_synth(out_dir: str | os.PathLike, cfg: SynthConfig | None = None) -> Path:
    """Generate and write a sessions directory (features, events.csv, labels.csv, meta.json)."""
    cfg = cfg or SynthConfig()
    sessions, events = generate(cfg)
    labels = derive_labels(
        events, fps=SOURCE_FPS, n_frames=n_frames_30(sessions), negatives=cfg.negatives, seed=cfg.seed
    )
    return write_sessions_dir(out_dir, sessions, events, labels, source="synthetic", params=dataclasses.asdict(cfg))
