"""The synthetic generator's simulation: one session's length, conversation, bites and annotations.

`plan(cfg, idx)` is everything about session `idx` except its frames (a `Plan`); its `rows` are the
session's events (`events_frame` turns them into the checked events table). Steps 1-4 of
`sonnet_jax.data.synth`'s description; the rendering (step 5) is `sonnet_jax.data.synth_render`'s.
Each session draws from its own independent streams (`rngs`), so it depends on neither the other
sessions nor the frame rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sonnet_jax.data.events import EVENT_COLUMNS, check_events
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.spec import POSITIONS, diner_id

DT = 0.1  # seconds per step of the bite / conversation simulation grid

UTENSILS = ("fork", "knife", "spoon", "chopsticks", "hand", "empty")
_MAIN_UTENSIL_P = {"fork": 0.45, "chopsticks": 0.25, "spoon": 0.15, "hand": 0.15}
_OTHER_UTENSIL_P = {"fork": 0.3, "knife": 0.25, "spoon": 0.15, "chopsticks": 0.05, "hand": 0.15, "empty": 0.10}


# ============================================================================ random streams

_STREAMS = ("length", "conversation", "bites", "annotations", "render", "gaps")


def rngs(cfg: SynthConfig, idx: int) -> dict[str, np.random.Generator]:
    """Session `idx`'s independent random streams, one per stage (_STREAMS), from `cfg.seed` alone."""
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
class Plan:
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


def raster(intervals: np.ndarray, n: int, step: float) -> np.ndarray:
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
    spk = np.stack([raster(speech[i], n, DT) for i in range(3)])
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


def plan(cfg: SynthConfig, idx: int) -> Plan:
    rng = rngs(cfg, idx)
    session = f"{idx + 1:02d}"
    duration = _duration(cfg, rng["length"])
    turns, speech = _conversation(cfg, rng["conversation"], duration)
    bites = _bites(cfg, rng["bites"], duration, speech)
    rows, drinks, decoys = _annotate(cfg, rng["annotations"], session, duration, bites)
    return Plan(session, duration, turns, speech, bites, drinks, decoys, rows)


def events_frame(rows: list) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=list(EVENT_COLUMNS))
    df["start_ms"] = np.round(df["start_ms"].astype(np.float64) * 1000.0).astype(np.int64)
    df["end_ms"] = np.round(df["end_ms"].astype(np.float64) * 1000.0).astype(np.int64)
    return check_events(df)
