"""`sonnet-jax replay`: run the robot's policies over a recorded (or synthetic) session.

For each target diner of a session the frames of the three diners are pushed, in time order and
at the session's frame rate, into the four policies (the paper's user-study conditions plus
always feed), which share one 3 s tick grid where they have ticks:

- ``learned``: the bundle's :class:`~sonnet_jax.runtime.StreamingPredictor`,
- ``fixed-interval``: a feed 44.5 s after the robot is back at its waiting position (the paper's
  user-study baseline),
- ``mouth-open``: :class:`~sonnet_jax.runtime.MouthOpenPolicy` on the target's face keypoints,
  a feed when the mouth opens (hysteresis thresholds, a prompt-to-feed delay),
- ``always-feed``: a feed at every tick the robot is free.

A feed takes ``feed_duration_s`` (default ``FEED_DURATION_S`` = 14 s: the paper's user study
says the robot takes roughly 5 s to move to its waiting position after picking the food (Sec. 5,
Fixed-Interval Timing) and about 9 s to approach the user (appendix, Bite Timing Strategy
Details)); no policy can start a new feed during it, and the fixed interval counts from its end.

Bite features of the learned policy (``bite_source``):

- ``"policy"`` (default, what the robot sees): the bites are the policy's own feeds, pushed back
  into the predictor when it decides to feed (closed loop), and the time since the last bite is
  multiplied by the bundle's factor (1/5) unless ``tslb_factor`` overrides it. The diner's real
  bites are used only to score the feeds.
- ``"real"``: the diner's real food_lifted times are pushed as bites (the offline setting the
  model was trained in); the factor is then 1 (human eating speed) unless overridden.

Scoring against the diner's real food_lifted times (``tolerance_s``, default 3 s: one tick):

- ``served_within_tol`` / ``bites_served``: real bites with a feed within +-tolerance (on time);
- ``mean_delay_s`` / ``median_delay_s`` (waiting time): per real bite, first feed at or after
  (bite - tolerance) minus the bite time (how long the diner waited; negative = fed up to
  `tolerance` early); bites with no later feed count in ``unserved``;
- each feed is classed by its nearest real bite: ``on_time`` (within tolerance), ``too_early``
  (the nearest bite is more than `tolerance` later: fed before the diner was ready; feeds with no
  bite at all count here too) or ``late``.

Only real bites from (first tick - tolerance) to (last tick + tolerance) are scored: the policies
cannot act before their first full window.

Replay is open loop with respect to the humans: a recorded diner does not react to the robot.
For Mouth-Open this is optimistic: in a recording the target opens their mouth just before
their own bites (HHCD: 0.3 s before food_to_mouth), whereas a robot user opens it when prompted.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from sonnet_jax.data.errors import DataError
from sonnet_jax.data.session import load_events, load_session, read_meta
from sonnet_jax.runtime import (
    FIXED_INTERVAL_S,
    AlwaysFeedPolicy,
    Bundle,
    FixedIntervalPolicy,
    MouthOpenPolicy,
    StreamingPredictor,
    load_bundle,
    mouth_opening,
)
from sonnet_jax.runtime.mouth import CLOSE_THRESHOLD, OPEN_THRESHOLD, PROMPT_TO_FEED_S
from sonnet_jax.runtime.stream import check_setting
from sonnet_jax.spec import FEATURE_GROUPS, codiners, diner_id, group_slices, parse_diner_id

POLICIES = ("learned", "fixed-interval", "mouth-open", "always-feed")
BITE_SOURCES = ("policy", "real")
FEED_DURATION_S = 14.0  # ~5 s to the waiting position after picking food + ~9 s approach (paper, user study)


def score_feeds(feeds, bites, tolerance_s: float, t_from: float, t_to: float) -> dict:
    """Metrics of feed times against real bite times (module doc)."""
    feeds = np.sort(np.asarray(feeds, np.float64))
    bites_all = np.sort(np.asarray(bites, np.float64))
    tol = float(tolerance_s)
    bites = bites_all[(bites_all >= t_from - tol) & (bites_all <= t_to + tol)]
    served, delays = 0, []
    for b in bites:
        if feeds.size and np.abs(feeds - b).min() <= tol + 1e-9:
            served += 1
        later = feeds[feeds >= b - tol - 1e-9]
        if later.size:
            delays.append(float(later[0] - b))
    on_time = early = late = 0
    for f in feeds:
        if bites_all.size == 0:
            early += 1
            continue
        d = bites_all - f
        near = d[np.argmin(np.abs(d))]
        if abs(near) <= tol + 1e-9:
            on_time += 1
        elif near > 0:
            early += 1
        else:
            late += 1
    minutes = max(t_to - t_from, 1e-9) / 60.0
    nb, nf = int(bites.size), int(feeds.size)
    return {
        "n_bites": nb,
        "n_feeds": nf,
        "feeds_per_min": nf / minutes,
        "served_within_tol": served / nb if nb else float("nan"),
        "bites_served": served,
        "feeds_on_time": on_time,
        "feeds_too_early": early,
        "feeds_late": late,
        "too_early_frac": early / nf if nf else float("nan"),
        "mean_delay_s": float(np.mean(delays)) if delays else float("nan"),
        "median_delay_s": float(np.median(delays)) if delays else float("nan"),
        "unserved": nb - len(delays),
        "_delays": delays,
        "_minutes": minutes,
    }


def _pool(rows: list[dict]) -> dict:
    if not rows:
        return {}
    nb = sum(r["n_bites"] for r in rows)
    nf = sum(r["n_feeds"] for r in rows)
    served = sum(r["bites_served"] for r in rows)
    early = sum(r["feeds_too_early"] for r in rows)
    delays = [d for r in rows for d in r["_delays"]]
    minutes = sum(r["_minutes"] for r in rows)
    return {
        "n_bites": nb,
        "n_feeds": nf,
        "feeds_per_min": nf / minutes if minutes else 0.0,
        "served_within_tol": served / nb if nb else float("nan"),
        "bites_served": served,
        "feeds_on_time": sum(r["feeds_on_time"] for r in rows),
        "feeds_too_early": early,
        "feeds_late": sum(r["feeds_late"] for r in rows),
        "too_early_frac": early / nf if nf else float("nan"),
        "mean_delay_s": float(np.mean(delays)) if delays else float("nan"),
        "median_delay_s": float(np.median(delays)) if delays else float("nan"),
        "unserved": nb - len(delays),
    }


def _public(m: dict) -> dict:
    return {k: v for k, v in m.items() if not k.startswith("_")}


def _positions(target, session: str) -> list[int]:
    if target is None:
        return [1, 2, 3]
    if isinstance(target, str) and "_" in target:
        s, p = parse_diner_id(target)
        if s != session:
            raise ValueError(f"target diner {target!r} is not in session {session!r}")
        return [p]
    p = int(target)
    if p not in (1, 2, 3):
        raise ValueError(f"target must be a position 1-3 or a diner id like '07_2', got {target!r}")
    return [p]


def replay_diner(
    bundle: Bundle,
    features: np.ndarray,
    fps: float,
    bites: np.ndarray,
    position: int,
    *,
    bite_source: str = "policy",
    tslb_factor: float | None = None,
    interval_s: float = FIXED_INTERVAL_S,
    feed_duration_s: float = FEED_DURATION_S,
    mouth_open: float = OPEN_THRESHOLD,
    mouth_close: float = CLOSE_THRESHOLD,
    prompt_to_feed_s: float = PROMPT_TO_FEED_S,
    backend: str = "auto",
) -> dict:
    """Run the four policies for the target at ``position`` over a session's (3, n, 173) raw
    features at ``fps``; returns the timeline {"ticks", "probability", "feeds": {policy: times}, ...}."""
    if bite_source not in BITE_SOURCES:
        raise ValueError(f"bite_source must be one of {BITE_SOURCES}, got {bite_source!r}")
    factor = tslb_factor if tslb_factor is not None else (bundle.tslb_factor if bite_source == "policy" else 1.0)
    left, right = codiners(position)
    cols = np.asarray(bundle.inputs.full_frame_columns())
    rows = [features[p - 1][:, cols] for p in (position, left, right)]
    target_full = features[position - 1]
    n = features.shape[1]
    times = np.arange(n) / float(fps)
    learned = StreamingPredictor(
        bundle, tslb_factor=factor, start_time=0.0, feed_duration_s=feed_duration_s, backend=backend
    )
    kw = {
        "sample_every_s": learned.sample_every_s,
        "window_seconds": bundle.inputs.window_seconds,
        "start_time": 0.0,
        "feed_duration_s": feed_duration_s,
    }
    baselines = {"fixed-interval": FixedIntervalPolicy(interval_s, **kw), "always-feed": AlwaysFeedPolicy(**kw)}
    mouth = MouthOpenPolicy(
        open_threshold=mouth_open,
        close_threshold=mouth_close,
        prompt_to_feed_s=prompt_to_feed_s,
        feed_duration_s=feed_duration_s,
        start_time=0.0,
        first_decision_at=bundle.inputs.window_seconds,
    )  # as the tick policies: a full window first
    if bite_source == "real":
        for b in bites:
            learned.push_bite(b)
    decisions, mouth_feeds = [], []
    for k in range(n):
        for d in learned.push_frames(times[k], rows[0][k], rows[1][k], rows[2][k]):
            decisions.append(d)
            if d.feed and bite_source == "policy":
                learned.push_bite(d.time)
        for d in mouth.push_frames(times[k], target_full[k]):
            mouth.push_bite(d.time)
            mouth_feeds.append(d.time)
    ticks = np.array([d.time for d in decisions])
    feeds = {"learned": [d.time for d in decisions if d.feed], "mouth-open": mouth_feeds}
    for name, pol in baselines.items():
        out = []
        for tau in ticks:
            for d in pol.advance(float(tau)):
                if d.feed:
                    pol.push_bite(d.time)
                    out.append(d.time)
        feeds[name] = out
    return {
        "ticks": ticks.tolist(),
        "probability": [d.probability for d in decisions],
        "busy": [d.busy for d in decisions],
        "missing": [d.missing for d in decisions],
        "model_bite": [list(d.model_bite) for d in decisions],
        "feeds": {p: feeds[p] for p in POLICIES},
        "bites": [float(b) for b in bites],
        "tslb_factor": factor,
        "mouth_opening": np.nan_to_num(mouth_opening(target_full, FEATURE_GROUPS), nan=-1.0).tolist(),
        "mouth_thresholds": [mouth_close, mouth_open],
        "backend": learned.predictor.backend,
    }


def replay(
    bundle: Bundle | str | os.PathLike,
    sessions_dir: str | os.PathLike,
    session: str | list[str],
    target=None,
    tolerance_s: float = 3.0,
    *,
    bite_source: str = "policy",
    tslb_factor: float | None = None,
    interval_s: float = FIXED_INTERVAL_S,
    plot: str | os.PathLike | None = None,
    plot_diner: str | None = None,
    feed_duration_s: float = FEED_DURATION_S,
    mouth_open: float = OPEN_THRESHOLD,
    mouth_close: float = CLOSE_THRESHOLD,
    prompt_to_feed_s: float = PROMPT_TO_FEED_S,
    backend: str = "auto",
) -> dict:
    """Replay held-out session(s) per target diner; returns the summary (module doc) and writes
    the timeline plot of one diner (``plot_diner``, default the first) to ``plot`` (PNG)."""
    feed_duration_s = check_setting("feed_duration_s", feed_duration_s, strict=False)
    tolerance_s = check_setting("tolerance_s", tolerance_s)
    b = bundle if isinstance(bundle, Bundle) else load_bundle(bundle)
    root = Path(sessions_dir)
    read_meta(root)
    events = load_events(root)
    sessions = [session] if isinstance(session, str) else list(session)
    if not sessions:
        raise ValueError("replay needs at least one session id")
    if target is not None and len(sessions) > 1:
        raise ValueError("target selects one diner: give a single session with it")
    per_diner, timelines, notes = {}, {}, []
    speaking_col = group_slices()["speaking"].start
    for sid in sessions:
        s = load_session(root, sid)
        if not s.has_speaking and "speaking" in dict(b.inputs.groups):
            notes.append(
                f"session {sid} has no speaking status: its speaking columns are 0 (the model was trained "
                "without such sessions)"
            )
        for pos in _positions(target, sid):
            did = diner_id(sid, pos)
            ev = events[(events["diner"] == did) & (events["tier"] == "food_lifted")]
            bites = np.sort(ev["start_ms"].to_numpy(np.float64) / 1000.0)
            tl = replay_diner(
                b,
                s.features,
                s.fps,
                bites,
                pos,
                bite_source=bite_source,
                tslb_factor=tslb_factor,
                interval_s=interval_s,
                feed_duration_s=feed_duration_s,
                mouth_open=mouth_open,
                mouth_close=mouth_close,
                prompt_to_feed_s=prompt_to_feed_s,
                backend=backend,
            )
            if not tl["ticks"]:
                raise DataError(f"{root}: session {sid} is shorter than one window ({b.inputs.window_seconds:g} s)")
            t_from, t_to = tl["ticks"][0], tl["ticks"][-1]
            per_diner[did] = {p: score_feeds(tl["feeds"][p], bites, tolerance_s, t_from, t_to) for p in POLICIES}
            l, r = codiners(pos)
            tl["speaking"] = {
                k: np.nan_to_num(s.features[q - 1, :, speaking_col]).tolist()
                for k, q in (("target", pos), ("left", l), ("right", r))
            }
            tl["fps"] = s.fps
            tl["feed_duration_s"] = feed_duration_s
            timelines[did] = tl
    summary = {
        "bundle": str(b.path),
        "model": b.model_name,
        "sessions_dir": str(root),
        "sessions": sessions,
        "tolerance_s": float(tolerance_s),
        "bite_source": bite_source,
        "tslb_factor": next(iter(timelines.values()))["tslb_factor"],
        "interval_s": float(interval_s),
        "backend": next(iter(timelines.values()))["backend"],
        "sample_every_s": b.sample_every_s,
        "policies": list(POLICIES),
        "feed_duration_s": feed_duration_s,
        "mouth_open": {
            "open_threshold": mouth_open,
            "close_threshold": mouth_close,
            "prompt_to_feed_s": prompt_to_feed_s,
        },
        "overall": {p: _pool([per_diner[d][p] for d in per_diner]) for p in POLICIES},
        "per_diner": {d: {p: _public(m) for p, m in v.items()} for d, v in per_diner.items()},
        "notes": notes,
        "plot": None,
    }
    if plot is not None:
        diner = plot_diner or next(iter(timelines))
        if diner not in timelines:
            raise ValueError(f"plot_diner {diner!r} was not replayed (replayed: {sorted(timelines)})")
        summary["plot"] = str(
            plot_timeline(timelines[diner], plot, title=f"{b.model_name} replay, diner {diner}", threshold=b.threshold)
        )
        summary["plot_diner"] = diner
    summary["timelines"] = timelines
    return summary


def plot_timeline(tl: dict, path: str | os.PathLike, *, title: str = "replay", threshold: float = 0.5) -> Path:
    """PNG: speaking of the three diners, the learned probability, the target's mouth opening, each
    policy's feeds (with their feed durations), real bites."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(4, 1, figsize=(12, 8), sharex=True, gridspec_kw={"height_ratios": [1.2, 2, 1.3, 1.6]})
    t = np.arange(len(tl["speaking"]["target"])) / float(tl["fps"])
    for i, (k, c) in enumerate((("target", "tab:blue"), ("left", "tab:orange"), ("right", "tab:green"))):
        sp = np.asarray(tl["speaking"][k]) > 0.5
        axes[0].fill_between(t, i, i + 0.8 * sp, step="post", color=c, lw=0)
    axes[0].set_yticks([0.4, 1.4, 2.4], ["target", "left", "right"])
    axes[0].set_ylabel("speaking")
    axes[1].plot(tl["ticks"], tl["probability"], "-o", ms=3, color="tab:purple", label="learned P(feed)")
    axes[1].axhline(threshold, color="gray", ls="--", lw=1, label=f"threshold {threshold:g}")
    axes[1].set_ylim(-0.02, 1.02)
    axes[1].set_ylabel("probability")
    axes[1].legend(loc="upper right", fontsize=8)
    mo = np.asarray(tl.get("mouth_opening", []), float)
    if mo.size:
        mo = np.where(mo < 0, np.nan, mo)
        axes[2].plot(np.arange(mo.size) / float(tl["fps"]), mo, lw=0.7, color="tab:brown", label="mouth opening")
        lo, hi = tl.get("mouth_thresholds", (CLOSE_THRESHOLD, OPEN_THRESHOLD))
        axes[2].axhline(hi, color="gray", ls="--", lw=1, label=f"open {hi:g}")
        axes[2].axhline(lo, color="gray", ls=":", lw=1, label=f"closed {lo:g}")
        axes[2].legend(loc="upper right", fontsize=8)
    axes[2].set_ylabel("target mouth")
    colors = {
        "learned": "tab:purple",
        "fixed-interval": "tab:red",
        "mouth-open": "tab:brown",
        "always-feed": "tab:gray",
    }
    dur = float(tl.get("feed_duration_s", 0.0))
    for i, p in enumerate(POLICIES):
        f = tl["feeds"].get(p, [])
        if dur > 0 and f:
            axes[3].broken_barh([(x, dur) for x in f], (i - 0.3, 0.6), color=colors[p], alpha=0.25, lw=0)
        axes[3].eventplot([f], lineoffsets=i, linelengths=0.7, colors=colors[p])
    axes[3].set_yticks(range(len(POLICIES)), POLICIES)
    axes[3].set_ylabel("feeds")
    axes[3].set_xlabel("time (s)")
    for ax in axes:
        for bt in tl["bites"]:
            ax.axvline(bt, color="black", lw=0.8, alpha=0.5)
    axes[0].set_title(f"{title}  (black lines: real food_lifted; shaded: feed duration {dur:g} s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_summary(summary: dict) -> str:
    """Markdown table of the pooled metrics, one row per policy."""
    mo = summary.get("mouth_open", {})
    head = (
        f"replay of {', '.join(summary['sessions'])} with {summary['model']} "
        f"(tolerance {summary['tolerance_s']:g} s, feed duration {summary.get('feed_duration_s', 0):g} s, "
        f"bite features from {summary['bite_source']}, "
        f"time-since-last-bite factor {summary['tslb_factor']:g}, fixed interval {summary['interval_s']:g} s, "
        f"mouth open/closed at {mo.get('open_threshold', OPEN_THRESHOLD):g}/"
        f"{mo.get('close_threshold', CLOSE_THRESHOLD):g} for {mo.get('prompt_to_feed_s', PROMPT_TO_FEED_S):g} s, "
        f"{len(summary['per_diner'])} diners, learned policy on {summary.get('backend', 'numpy')})"
    )
    rows = [
        "| policy | bites | feeds | feeds/min | bites served on time | too-early feeds | late feeds | "
        "mean wait (s) | median wait (s) | unserved |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for p in summary["policies"]:
        m = summary["overall"][p]
        rows.append(
            f"| {p} | {m['n_bites']} | {m['n_feeds']} | {m['feeds_per_min']:.1f} | "
            f"{m['bites_served']} ({m['served_within_tol']:.2f}) | {m['feeds_too_early']} "
            f"({m['too_early_frac']:.2f}) | {m['feeds_late']} | {m['mean_delay_s']:.1f} | "
            f"{m['median_delay_s']:.1f} | {m['unserved']} |"
        )
    out = head + "\n\n" + "\n".join(rows)
    if summary.get("notes"):
        out += "\n\n" + "\n".join(f"note: {n}" for n in summary["notes"])
    if summary.get("plot"):
        out += f"\n\ntimeline plot ({summary.get('plot_diner')}): {summary['plot']}"
    return out


def summary_json(summary: dict, timelines: bool = False) -> str:
    s = {k: v for k, v in summary.items() if timelines or k != "timelines"}
    return json.dumps(s, indent=2, default=float)
