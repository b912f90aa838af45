"""Synthetic HHCD-like sessions: three diners, a conversation, bites, and the per-frame features.

`generate(cfg)` returns `(sessions, events)`; `write_synth(out, cfg)` writes a sessions directory
(see `sonnet_jax.data.session`) with `labels.csv` derived from its events by `labels.derive_labels`,
the path real annotations take (the reference rule by default; `cfg.negatives`). `docs/synthetic.md`
describes the model, every parameter and what it plants. Statistics of the output (timing
statistics compared against HHCD, feature ranges) are in `sonnet_jax.data.synth_stats`.
The parameters are `sonnet_jax.data.synth_config.SynthConfig`; steps 1-4 below are
`sonnet_jax.data.synth_events`, step 5 `sonnet_jax.data.synth_render`.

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
import os
from pathlib import Path

import pandas as pd

from sonnet_jax.data.labels import derive_labels
from sonnet_jax.data.session import Session, write_sessions_dir
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.data.synth_events import events_frame, plan
from sonnet_jax.data.synth_render import render
from sonnet_jax.spec import SOURCE_FPS

# ============================================================================ public API


def generate_events(cfg: SynthConfig) -> tuple[pd.DataFrame, dict[str, float]]:
    """The events table and each session's length in seconds, without rendering frames (fast)."""
    rows, durations = [], {}
    for idx in range(cfg.sessions):
        p = plan(cfg, idx)
        rows += p.rows
        durations[p.session] = p.duration
    return events_frame(rows), durations


def generate(cfg: SynthConfig) -> tuple[list[Session], pd.DataFrame]:
    """Sessions (features at cfg.fps) and the events table (same events for any fps)."""
    sessions, rows = [], []
    for idx in range(cfg.sessions):
        p = plan(cfg, idx)
        rows += p.rows
        sessions.append(render(cfg, p, idx))
    return sessions, events_frame(rows)


def generate_session(cfg: SynthConfig, idx: int) -> Session:
    """Session `idx` (0-based) alone, rendered as `generate(cfg)` renders it (it does not depend on the others)."""
    return render(cfg, plan(cfg, idx), idx)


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
