"""`cue_stats`: a measurement of each cue the synthetic generator plants (docs/synthetic.md, "The planted
cues and their parameters"). tests/test_synth.py checks the cues with it."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from sonnet_jax.data.session import Session
from sonnet_jax.spec import POSITIONS, WINDOW_SECONDS, codiners, diner_id, group_slices


def cue_stats(sessions: list[Session], events: pd.DataFrame) -> dict:
    """Measure the planted cues in generated (or any) sessions; docs/synthetic.md lists what each means.

    Speaking-based numbers skip sessions without speaking status. Times in seconds, positions in px.
    """
    sl = group_slices()
    lifted = {
        d: np.sort(g["start_ms"].to_numpy(np.float64) / 1000.0)
        for d, g in events[events["tier"] == "food_lifted"].groupby("diner")
    }
    n_state = np.zeros(3)  # frames: self speaking, only others speaking, silence
    k_state = np.zeros(3)  # lifts in those frames
    co_pre, co_base, sync_pre, sync_ctrl, n_lifts = [], [], 0, 0, 0
    reach, ctrl = [], []
    phi_l, phi_r = [], []
    lag_num = None
    for s in sessions:
        fps, n = s.fps, s.n_frames
        w = int(round(WINDOW_SECONDS * fps))
        spk = s.features[:, :, sl["speaking"].start]
        for i, pos in enumerate(POSITIONS):
            lift = lifted.get(diner_id(s.session, pos), np.zeros(0))
            fr = np.round(lift * fps).astype(np.int64)
            fr = fr[fr < n]
            others = [j for j in range(3) if j != i]
            co_l = np.concatenate([lifted.get(diner_id(s.session, POSITIONS[j]), np.zeros(0)) for j in others])
            for t in lift:
                sync_pre += int(((co_l > t - 6.0) & (co_l < t - 0.5)).sum())
                sync_ctrl += int(((co_l > t - 36.0) & (co_l < t - 30.5)).sum())
                n_lifts += 1
            if s.has_speaking and len(fr):
                me, oth = spk[i] > 0.5, (spk[others] > 0.5).any(0)
                span = np.zeros(n, bool)
                span[: fr.max() + 1] = True
                hit = np.zeros(n, bool)
                hit[fr] = True
                for k, m in enumerate((span & me, span & ~me & oth, span & ~me & ~oth)):
                    n_state[k] += m.sum()
                    k_state[k] += hit[m].sum()
                co_pre += [oth[f - w : f].mean() for f in fr if f >= w]
                if fr.max() > w:
                    co_base.append(oth[w : fr.max()].mean())
                left, right = codiners(pos)
                phi = s.features[i, :, sl["gaze"].start + 1]
                only_l = (spk[left - 1] > 0.5) & (spk[right - 1] < 0.5) & ~me
                only_r = (spk[right - 1] > 0.5) & (spk[left - 1] < 0.5) & ~me
                phi_l.append(np.nanmean(phi[only_l]) if only_l.any() else np.nan)
                phi_r.append(np.nanmean(phi[only_r]) if only_r.any() else np.nan)
            # reach: largest wrist displacement over the 2 s up to the frame
            b = s.features[i][:, sl["body"]]
            nb = b.shape[1] // 2
            xy = np.stack([b[:, [4, 7]], b[:, [nb + 4, nb + 7]]], -1)  # (n, 2 wrists, 2)
            lag2 = int(round(2.0 * fps))
            if n > lag2:
                disp = np.full(n, np.nan)
                dd = np.linalg.norm(xy[lag2:] - xy[:-lag2], axis=-1)
                disp[lag2:] = np.fmax(dd[:, 0], dd[:, 1])
                near = np.zeros(n, bool)
                for f in fr:
                    near[max(0, f - int(4 * fps)) : f + int(8 * fps)] = True
                reach += [disp[f] for f in fr if f >= lag2]
                cf = np.arange(lag2, n, max(1, int(fps)))
                ctrl += list(disp[cf[~near[cf]]])
            # head pose vs gaze (phi), lagged cross-correlation
            g = s.features[i, :, sl["gaze"].start + 1].astype(np.float64)
            h = s.features[i, :, sl["headpose"].start + 1].astype(np.float64)
            lags = np.arange(-int(fps), int(fps) + 1)
            if lag_num is None:
                lag_num = {"lags": lags / fps, "num": np.zeros(len(lags)), "fps": fps}
            if len(lags) == len(lag_num["lags"]) and n > 4 * fps:
                for k, L in enumerate(lags):
                    a = h[max(L, 0) : n + min(L, 0)]
                    c = g[max(-L, 0) : n - max(L, 0)]
                    ok = np.isfinite(a) & np.isfinite(c)
                    if ok.sum() > 10:
                        lag_num["num"][k] += np.corrcoef(a[ok], c[ok])[0, 1]
    rate = (
        np.where(n_state > 0, k_state / np.maximum(n_state, 1) * sessions[0].fps * 60.0, np.nan)
        if sessions
        else np.full(3, np.nan)
    )

    def mean(x):
        x = np.asarray(x, np.float64)
        x = x[np.isfinite(x)]
        return float(x.mean()) if len(x) else math.nan

    def median(x):
        x = np.asarray(x, np.float64)
        x = x[np.isfinite(x)]
        return float(np.median(x)) if len(x) else math.nan

    return {
        "lift_rate_self_speaking_per_min": float(rate[0]),
        "lift_rate_other_speaking_per_min": float(rate[1]),
        "lift_rate_silence_per_min": float(rate[2]),
        "codiner_speaking_before_lift": mean(co_pre),
        "codiner_speaking_baseline": mean(co_base),
        "codiner_lifts_in_6s_before_lift": sync_pre / max(n_lifts, 1),
        "codiner_lifts_control_30s_earlier": sync_ctrl / max(n_lifts, 1),
        "wrist_displacement_2s_before_lift_px": median(reach),
        "wrist_displacement_elsewhere_px": median(ctrl),
        "gaze_phi_left_speaks": mean(phi_l),
        "gaze_phi_right_speaks": mean(phi_r),
        "headpose_lag_s": float(lag_num["lags"][int(np.argmax(lag_num["num"]))]) if lag_num else math.nan,
        "lifts": n_lifts,
    }
