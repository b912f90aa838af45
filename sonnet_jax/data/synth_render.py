"""The synthetic generator's rendering: one planned session's per-frame features at `cfg.fps`.

`render(cfg, plan, idx)` turns a `synth_events.Plan` into a `Session`: body and face keypoints,
gaze, head pose and speaking status, then detector gaps and errors (step 5 of
`sonnet_jax.data.synth`'s description). It draws from the session's own "render" and "gaps"
streams only, so the events do not depend on the frame rate.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from sonnet_jax.data.session import Session
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.data.synth_events import DT, Plan, raster, rngs
from sonnet_jax.spec import FRAME_WIDTH, NO_SPEAKING_SESSIONS, POSITIONS, codiners, group_slices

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


def _gaze_targets(cfg: SynthConfig, rng, plan: Plan, i: int, n: int, dirs: dict) -> np.ndarray:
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


def render(cfg: SynthConfig, plan: Plan, idx: int) -> Session:
    rng = rngs(cfg, idx)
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
        speaking = raster(plan.speech[i], n, 1.0 / fps).astype(np.float64)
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
    return raster(np.stack([starts, starts + lengths], 1), n, 1.0 / fps)
