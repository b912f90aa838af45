"""Statistics of the synthetic generator's output (docs/synthetic.md quotes them).

`summary_stats(events, durations)`: HHCD-style timing statistics of an events table (the tests
compare them against HHCD: the paper, the reference pipeline). `range_stats(cfg)`: the value
ranges of the rendered features. Neither is used to generate anything.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from sonnet_jax.data.labels import derive_labels
from sonnet_jax.data.synth import generate_session
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.spec import FRAME_WIDTH, SOURCE_FPS, group_slices


def _next_after(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each time in a, the first time in b that is >= it, minus it (NaN when there is none)."""
    b = np.sort(b)
    k = np.searchsorted(b, a, side="left")
    ok = k < len(b)
    out = np.full(len(a), np.nan)
    out[ok] = b[k[ok]] - a[ok]
    return out


def summary_stats(events: pd.DataFrame, durations: dict[str, float] | None = None) -> dict:
    """HHCD-style timing statistics (seconds) of an events table.

    Gaps are per diner, to the next annotation of that tier (or the next food_lifted /
    food_to_mouth). `durations` (session -> seconds) limits the per-minute eating rate to the
    diners still recorded in that minute and drops label windows past a session's end.
    """
    ev = events
    out: dict = {}

    def per_diner(tier):
        e = ev[ev["tier"] == tier]
        return {d: np.sort(g["start_ms"].to_numpy(np.float64) / 1000.0) for d, g in e.groupby("diner")}

    lifted, mouth, entered, opened = (
        per_diner(t) for t in ("food_lifted", "food_to_mouth", "food_entered", "mouth_open")
    )
    diners = sorted(set(ev["diner"]))
    gaps = np.concatenate([np.diff(lifted[d]) for d in lifted] or [np.zeros(0)])
    e2l = np.concatenate([_next_after(entered[d], lifted.get(d, np.zeros(0))) for d in entered] or [np.zeros(0)])
    l2m = np.concatenate([_next_after(lifted[d], mouth.get(d, np.zeros(0))) for d in lifted] or [np.zeros(0)])
    o2m = np.concatenate([_next_after(opened[d], mouth.get(d, np.zeros(0))) for d in opened] or [np.zeros(0)])

    def ms(x):
        x = x[np.isfinite(x)]
        return (float(x.mean()) if len(x) else math.nan, float(x.std(ddof=1)) if len(x) > 1 else math.nan)

    out["counts"] = {
        t: int((ev["tier"] == t).sum())
        for t in ("food_lifted", "food_entered", "food_to_mouth", "mouth_open", "drink_lifted")
    }
    out["lift_gap_mean_s"], out["lift_gap_sd_s"] = ms(gaps)
    out["lift_gap_median_s"] = float(np.median(gaps)) if len(gaps) else math.nan
    out["entered_to_lifted_mean_s"], out["entered_to_lifted_sd_s"] = ms(e2l)
    out["lifted_to_mouth_mean_s"], out["lifted_to_mouth_sd_s"] = ms(l2m)
    out["open_to_mouth_mean_s"], out["open_to_mouth_sd_s"] = ms(o2m)
    per = np.array([len(lifted[d]) for d in lifted] or [0])
    out["bites_per_diner"] = {"min": int(per.min()), "median": float(np.median(per)), "max": int(per.max())}
    # eating rate: food_to_mouth per minute per diner
    mins = (
        int(
            max((max(durations.values()) if durations else 0.0), (ev["start_ms"].max() / 1000.0 if len(ev) else 0.0))
            // 60
        )
        + 1
    )
    counts = np.zeros(mins)
    at_risk = np.zeros(mins)
    for d in diners:
        m = mouth.get(d, np.zeros(0))
        counts += np.bincount((m // 60).astype(np.int64), minlength=mins)[:mins]
        if durations is not None:
            at_risk += np.arange(mins) * 60.0 + 60.0 <= durations[d[:2]] + 1e-9
        else:
            at_risk += 1.0
    rate = np.where(at_risk > 0, counts / np.maximum(at_risk, 1), np.nan)
    out["eating_rate_per_min"] = [float(x) for x in rate]
    out["eating_peak_minute"] = int(np.nanargmax(rate)) + 1 if np.isfinite(rate).any() else None
    n30 = {s: int(round(v * SOURCE_FPS)) for s, v in durations.items()} if durations else None
    lab = derive_labels(ev, fps=SOURCE_FPS, n_frames=n30)
    out["windows"] = int(len(lab))
    out["positives"] = int(lab["label"].sum())
    out["negatives"] = int(len(lab) - lab["label"].sum())
    out["positive_fraction"] = float(lab["label"].mean()) if len(lab) else math.nan
    return out


def range_stats(cfg: SynthConfig) -> dict:
    """Value ranges of the rendered features, one session at a time (constant memory; the `paper`
    preset, HHCD's size, takes the longest): per group (body, face, gaze theta/phi, headpose 0/1) the min, max and
    0.1 / 99.9 percentiles over every finite value; the speaking share per diner (min, max)."""
    sl = group_slices()
    cols = {
        "body": sl["body"],
        "face": sl["face"],
        "gaze theta": sl["gaze"].start,
        "gaze phi": sl["gaze"].start + 1,
        "headpose 0": sl["headpose"].start,
        "headpose 1": sl["headpose"].start + 1,
    }
    lo = {k: [] for k in cols}
    hi = {k: [] for k in cols}
    samples = {k: [] for k in cols}
    speak = []
    for idx in range(cfg.sessions):
        s = generate_session(cfg, idx)
        f = s.features.reshape(-1, FRAME_WIDTH)
        sub = np.random.default_rng(idx).random(len(f)) < 0.05  # a 5 % subsample for the percentiles
        for k, c in cols.items():
            v = f[:, c]
            lo[k].append(float(np.nanmin(v)))
            hi[k].append(float(np.nanmax(v)))
            v = v[sub].ravel()
            samples[k].append(v[np.isfinite(v)])
        if s.has_speaking:
            speak += [float(np.nanmean(s.features[i, :, sl["speaking"].start])) for i in range(3)]
    out = {}
    for k in cols:
        v = np.concatenate(samples[k])
        out[k] = {
            "min": min(lo[k]),
            "max": max(hi[k]),
            "p0.1": float(np.percentile(v, 0.1)),
            "p99.9": float(np.percentile(v, 99.9)),
        }
    out["speaking share"] = {"min": min(speak), "max": max(speak)} if speak else None
    return out
