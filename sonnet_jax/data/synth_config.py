"""The synthetic generator's parameters (`SynthConfig`) and its size presets (`tiny`, `quick`, `paper`).

docs/synthetic.md describes every parameter and what it plants; `sonnet_jax.data.synth` runs the
generator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from sonnet_jax.data.labels import NEGATIVES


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
