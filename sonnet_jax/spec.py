"""Feature layout of one diner's frame, diner ids and co-diner order (HHCD facts).

Everything that knows "which column is what" reads it from here.
"""

from __future__ import annotations

from dataclasses import dataclass

# Per-frame feature groups of one diner, in column order (docs/formats.md; the paper, HHCD section).
FEATURE_GROUPS: tuple[tuple[str, int], ...] = (
    ("body", 28),  # 14 upper-body OpenPose BODY_25 points, x then y (pixels)
    ("face", 140),  # 70 OpenPose face points, x then y (pixels)
    ("gaze", 2),  # RT-GENE gaze (theta, phi), radians
    ("headpose", 2),  # RT-GENE head pose, radians
    ("speaking", 1),  # binary speaking status
)
FRAME_WIDTH = sum(w for _, w in FEATURE_GROUPS)  # 173
# BODY_25 indices kept for "body" (legs and feet 10,11,13,14,18-24 removed).
BODY25_KEEP = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 15, 16, 17)
BITE_FEATURES = ("time_since_last_bite", "num_bites")

# Ablation switches of the paper's Table 1: name -> frame groups removed.
DROPPABLE = {
    "speaking": ("speaking",),
    "gaze": ("gaze", "headpose"),
    "body_face": ("body", "face"),
    "bite": (),  # removes the bite vector, not a frame group
    "face": ("face",),  # not a paper ablation: the quick preset leaves the 140 face columns out for speed
}

SOURCE_FPS = 30.0
WINDOW_SECONDS = 6.0
NO_SPEAKING_SESSIONS = ("09",)
POSITIONS = (1, 2, 3)


def group_slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, width in FEATURE_GROUPS:
        out[name] = slice(start, start + width)
        start += width
    return out


def diner_id(session: str | int, position: int) -> str:
    return f"{int(session):02d}_{int(position)}"


SHOWN_CHARS = 40  # the most characters of an input value an error message quotes


def shown(value, limit: int = SHOWN_CHARS) -> str:
    """``repr(value)`` for an error message, cut to its first ``limit`` characters (with the length of
    the whole) so that a huge or damaged input value never makes a huge message."""
    text = value if isinstance(value, str) else None
    if text is not None and len(text) > limit:
        return f"{text[:limit]!r}... ({len(text)} characters)"
    r = repr(value)
    return r if len(r) <= limit + 2 else f"{r[: limit + 2]}... ({len(r)} characters)"


def parse_diner_id(name: str) -> tuple[str, int]:
    """ "07_2" -> ("07", 2). Raises ValueError on anything else."""
    if not isinstance(name, str):
        raise ValueError(f"diner id must be a string like '07_2', got {shown(name)} ({type(name).__name__})")
    parts = name.split("_")
    if len(parts) != 2 or len(parts[0]) != 2 or not parts[0].isdigit() or parts[1] not in ("1", "2", "3"):
        raise ValueError(f"diner id must look like '07_2' (session 2 digits, position 1-3), got {shown(name)}")
    return parts[0], int(parts[1])


# (left, right) co-diner positions per target position: the order of the reference pipeline's window
# builder (process_all_op in src/preprocessing/Untitled.ipynb), which made the windows the paper's
# models were trained on. An older reference script used (2, 3), (1, 3), (1, 2); the Couplet models'
# two branches, and any reference weights or scalers, are not interchangeable between the two.
CODINERS: dict[int, tuple[int, int]] = {1: (3, 2), 2: (1, 3), 3: (2, 1)}


def codiners(position: int) -> tuple[int, int]:
    """(left, right) co-diner positions for a target at `position`: (3, 2), (1, 3), (2, 1) for 1, 2, 3."""
    try:
        return CODINERS[int(position)]
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"diner position must be 1, 2 or 3, got {position!r}") from None


def codiner_order_text() -> str:
    """One line stating the order, for manifests and docs."""
    return "target at position p: (left, right) = " + ", ".join(
        f"({a}, {b}) for p={p}" for p, (a, b) in CODINERS.items()
    )


@dataclass(frozen=True)
class FeatureSpec:
    """What a model sees: kept frame groups, frames per window, bite features on/off."""

    groups: tuple[str, ...] = tuple(n for n, _ in FEATURE_GROUPS)
    fps: float = 15.0
    window_seconds: float = WINDOW_SECONDS
    use_bite: bool = True

    @classmethod
    def from_drop(cls, drop: tuple[str, ...] | list[str] = (), fps: float = 15.0) -> "FeatureSpec":
        unknown = set(drop) - set(DROPPABLE)
        if unknown:
            raise ValueError(f"unknown feature group(s) to drop: {sorted(unknown)}; choose from {sorted(DROPPABLE)}")
        removed = {g for d in drop for g in DROPPABLE[d]}
        groups = tuple(n for n, _ in FEATURE_GROUPS if n not in removed)
        if not groups:
            raise ValueError("dropping every frame group leaves no per-frame features")
        return cls(groups=groups, fps=float(fps), use_bite="bite" not in drop)

    @property
    def frames(self) -> int:
        return int(round(self.fps * self.window_seconds))

    @property
    def width(self) -> int:
        widths = dict(FEATURE_GROUPS)
        return sum(widths[g] for g in self.groups)

    @property
    def uses_speaking(self) -> bool:
        return "speaking" in self.groups

    def columns(self, within: tuple[str, ...] | None = None) -> list[int]:
        """Column indices of this spec's groups, in order, into a frame holding the groups `within`
        (in FEATURE_GROUPS order; default: all of them, the full 173-wide frame)."""
        widths = dict(FEATURE_GROUPS)
        start, at = {}, 0
        for g in within if within is not None else tuple(widths):
            start[g], at = at, at + widths[g]
        return [i for g in self.groups for i in range(start[g], start[g] + widths[g])]

    def to_dict(self) -> dict:
        return {
            "groups": list(self.groups),
            "fps": self.fps,
            "window_seconds": self.window_seconds,
            "use_bite": self.use_bite,
            "frames": self.frames,
            "width": self.width,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        return cls(
            groups=tuple(d["groups"]),
            fps=float(d["fps"]),
            window_seconds=float(d["window_seconds"]),
            use_bite=bool(d["use_bite"]),
        )
