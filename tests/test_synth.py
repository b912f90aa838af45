"""The synthetic HHCD-like generator: presets, HHCD timing statistics, determinism, formats, planted cues."""

from __future__ import annotations

import dataclasses
import json
import zipfile

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.labels import read_label_table
from sonnet_jax.data.session import load_events, load_session, read_meta
from sonnet_jax.data.synth import generate, generate_events, n_frames_30, write_synth
from sonnet_jax.data.synth_config import SynthConfig
from sonnet_jax.data.synth_events import UTENSILS
from sonnet_jax.data.synth_stats import summary_stats
from sonnet_jax.spec import FRAME_WIDTH, group_slices
from tests.synth_cues import cue_stats

SL = group_slices()
# HHCD mean timings (s), from the paper and the reference data (docs/synthetic.md)
HHCD_MEANS = {
    "lift_gap_mean_s": 23.6,
    "entered_to_lifted_mean_s": 9.9,
    "lifted_to_mouth_mean_s": 1.8,
    "open_to_mouth_mean_s": 0.3,
}
# a medium configuration for the cue tests: 8 sessions of about 18 min, 5 fps
MEDIUM = dict(sessions=8, fps=5.0, duration_scale=0.5, seed=0)


@pytest.fixture(scope="module")
def hhcd_events():
    return generate_events(SynthConfig.preset("paper"))


@pytest.fixture(scope="module")
def medium():
    out = {}
    for s in (1.0, 0.0):
        sessions, events = generate(SynthConfig(social_strength=s, **MEDIUM))
        out[s] = (sessions, events, cue_stats(sessions, events))
    return out


@pytest.fixture(scope="module")
def tiny():
    return generate(SynthConfig.preset("tiny"))


# ----------------------------------------------------------------------------------- config


def test_presets_and_validation():
    tiny = SynthConfig.preset("tiny")
    assert tiny.sessions == 4 and tiny.fps == 15.0
    assert 1.0 <= tiny.duration_mean_min * tiny.duration_scale <= 2.0
    quick = SynthConfig.preset("quick")
    assert quick.sessions == 30 and quick.fps == 15.0
    assert 3.0 <= quick.duration_mean_min * quick.duration_scale <= 4.0
    assert SynthConfig.preset("paper") == SynthConfig()
    assert SynthConfig().sessions == 30 and SynthConfig().fps == 30.0 and SynthConfig().duration_min == (21.0, 55.0)
    assert SynthConfig.preset("quick", seed=3, social_strength=0.0).seed == 3
    for bad in (
        lambda: SynthConfig.preset("huge"),
        lambda: SynthConfig.preset("tiny", sesions=3),
        lambda: SynthConfig(social_strength=1.5),
        lambda: SynthConfig(sessions=0),
        lambda: SynthConfig(fps=0.0),
        lambda: SynthConfig(duration_min=(30.0, 20.0)),
        lambda: SynthConfig(negatives="middle"),
        lambda: SynthConfig(diner_rate_sigma=-0.1),
        lambda: SynthConfig(keypoint_glitch_per_min=-1.0),
    ):
        with pytest.raises(ValueError):
            bad()
    cfg = SynthConfig.preset("quick", seed=5)
    assert SynthConfig.from_params(json.loads(json.dumps(dataclasses.asdict(cfg)))) == cfg


# ----------------------------------------------------------------------------------- HHCD statistics


def test_timing_statistics_match_hhcd(hhcd_events):
    events, durations = hhcd_events
    st = summary_stats(events, durations)
    for key, want in HHCD_MEANS.items():
        assert abs(st[key] - want) <= 0.15 * want, (key, st[key], want)
    assert 0.7 * 39.8 <= st["lift_gap_sd_s"] <= 1.3 * 39.8  # heavy tailed ...
    assert st["lift_gap_median_s"] < 0.7 * st["lift_gap_mean_s"]  # ... and skewed
    assert abs(st["counts"]["food_lifted"] - 6830) <= 0.2 * 6830
    assert abs(st["counts"]["food_entered"] / st["counts"]["food_lifted"] - 6000 / 6830) < 0.05
    assert st["counts"]["food_to_mouth"] == st["counts"]["food_lifted"] > 0
    assert st["counts"]["drink_lifted"] > 0
    # the reference rule's windows on these events: HHCD has 6,830 positives (19 dropped) and 2,486 negatives
    assert abs(st["negatives"] - 2486) <= 0.2 * 2486 and abs(st["positive_fraction"] - 0.733) < 0.03
    # fast and slow eaters: some diners take several hundred bites, some a few dozen
    assert st["bites_per_diner"]["max"] >= 200 and st["bites_per_diner"]["min"] < 40
    minutes = np.array(list(durations.values())) / 60.0
    assert len(minutes) == 30 and minutes.min() >= 21 and minutes.max() <= 55
    assert abs(minutes.mean() - 37) < 4.5 and 5 < minutes.std() < 13
    lifted = events[events["tier"] == "food_lifted"]
    assert set(lifted["value"]) <= set(UTENSILS) and lifted["value"].nunique() >= 4
    assert sorted(events["session"].unique()) == [f"{i:02d}" for i in range(1, 31)]


def test_eating_rate_rises_then_falls(hhcd_events):
    events, durations = hhcd_events
    rate = np.array(summary_stats(events, durations)["eating_rate_per_min"])
    smooth = np.convolve(rate[:30], np.ones(3) / 3, mode="valid")  # minute k+2 = mean of minutes k+1..k+3
    peak_minute = int(np.argmax(smooth)) + 2
    assert 3 <= peak_minute <= 8, rate[:12]
    assert rate[3:7].mean() > 1.2 * rate[:2].mean()
    assert rate[3:7].mean() > 1.2 * rate[20:30].mean()


def test_timing_statistics_hold_without_social_coupling():
    st = summary_stats(*generate_events(SynthConfig(social_strength=0.0, seed=1)))
    for key, want in HHCD_MEANS.items():
        assert abs(st[key] - want) <= 0.15 * want, (key, st[key], want)


def test_summary_stats_on_a_known_table():
    rows = []
    for d, lifts in (("01_1", [10.0, 20.0, 50.0]), ("01_2", [5.0, 35.0])):
        for t in lifts:
            rows += [
                ("01", d, "food_entered", int((t - 2) * 1000), int((t - 1.5) * 1000), "fork"),
                ("01", d, "food_lifted", int(t * 1000), int((t + 0.5) * 1000), "fork"),
                ("01", d, "mouth_open", int((t + 0.7) * 1000), int((t + 1.5) * 1000), "fork"),
                ("01", d, "food_to_mouth", int((t + 1.0) * 1000), int((t + 2) * 1000), "fork"),
            ]
    st = summary_stats(pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"]))
    assert st["lift_gap_mean_s"] == pytest.approx((10 + 30 + 30) / 3)
    assert st["entered_to_lifted_mean_s"] == pytest.approx(2.0)
    assert st["lifted_to_mouth_mean_s"] == pytest.approx(1.0)
    assert st["open_to_mouth_mean_s"] == pytest.approx(0.3)
    assert st["bites_per_diner"] == {"min": 2, "median": 2.5, "max": 3}
    # windows (reference rule): the lift at 5 s has no full window before it; a 30 s gap (900 frames < 931)
    # has no negative
    assert (st["positives"], st["negatives"]) == (4, 0)
    assert st["eating_rate_per_min"][0] == pytest.approx(2.5)  # 5 food_to_mouth in minute 1, 2 diners


# ----------------------------------------------------------------------------------- files and determinism


def _npz_members(path):
    with zipfile.ZipFile(path) as z:
        return {n: z.read(n) for n in sorted(z.namelist())}


def test_write_synth_files_and_determinism(tmp_path):
    cfg = SynthConfig.preset("tiny")
    a = write_synth(tmp_path / "a", cfg)
    b = write_synth(tmp_path / "b", cfg)
    c = write_synth(tmp_path / "c", dataclasses.replace(cfg, seed=1))
    for name in ("meta.json", "events.csv", "labels.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "events.csv").read_bytes() != (c / "events.csv").read_bytes()
    for sid in ("01", "02", "03", "04"):
        ma, mb = _npz_members(a / "sessions" / f"{sid}.npz"), _npz_members(b / "sessions" / f"{sid}.npz")
        assert ma == mb, sid
        assert (a / "sessions" / f"{sid}.npz").read_bytes() == (b / "sessions" / f"{sid}.npz").read_bytes()
        assert _npz_members(c / "sessions" / f"{sid}.npz")["features.npy"] != ma["features.npy"]
    meta = read_meta(a)
    assert meta["source"] == "synthetic" and meta["fps"] == 15.0 and meta["sessions"] == ["01", "02", "03", "04"]
    assert meta["params"] == json.loads(json.dumps(dataclasses.asdict(cfg)))
    events = load_events(a)
    labels = read_label_table(a / "labels.csv")
    assert {"food_lifted", "food_entered", "food_to_mouth", "mouth_open"} <= set(events["tier"])
    for sid in meta["sessions"]:
        s = load_session(a, sid)
        assert s.fps == 15.0 and s.features.shape[0] == 3 and s.features.shape[2] == FRAME_WIDTH
        n30 = round(s.n_frames * 30 / 15)
        lab = labels[labels["Session Number"] == sid]
        assert (lab["Start Frame"] >= 0).all() and (lab["Start Frame"] + 180 <= n30).all()
        # label frames are 30 fps frames: each positive window ends where a food_lifted starts
        lifted = events[(events["session"] == sid) & (events["tier"] == "food_lifted")]
        ends = set(zip(lifted["diner"], [int(ms * 0.030) for ms in lifted["start_ms"]]))
        pos = lab[lab["label"] == 1]
        assert len(pos) > 0 and all((n, f + 180) in ends for n, f in zip(pos["Name"], pos["Start Frame"]))
    # labels.csv is derive_labels of the written events (the path real data takes), reference rule by default;
    # negatives="random" keeps the positives and the counts, not the places
    assert cfg.negatives == "reference"
    from sonnet_jax.data.labels import derive_labels

    n30 = {sid: round(load_session(a, sid).n_frames * 30 / 15) for sid in meta["sessions"]}
    pd.testing.assert_frame_equal(labels, derive_labels(events, n_frames=n30), check_dtype=False)
    assert (labels.label == 0).sum() > 0
    r = write_synth(tmp_path / "r", dataclasses.replace(cfg, negatives="random"))
    rnd = read_label_table(r / "labels.csv")
    pd.testing.assert_frame_equal(
        rnd, derive_labels(events, n_frames=n30, negatives="random", seed=cfg.seed), check_dtype=False
    )
    assert rnd[rnd.label == 1].values.tolist() == labels[labels.label == 1].values.tolist()
    assert (rnd.label == 0).sum() == (labels.label == 0).sum()
    assert set(rnd.loc[rnd.label == 0, "Start Frame"]) != set(labels.loc[labels.label == 0, "Start Frame"])
    assert (r / "events.csv").read_bytes() == (a / "events.csv").read_bytes()


def test_sessions_do_not_depend_on_count_or_fps(tiny):
    sessions4, events4 = tiny
    sessions2, events2 = generate(SynthConfig.preset("tiny", sessions=2))
    for s2, s4 in zip(sessions2, sessions4[:2]):
        np.testing.assert_array_equal(s2.features, s4.features)
    pd.testing.assert_frame_equal(events2, events4[events4["session"].isin(["01", "02"])].reset_index(drop=True))
    _, events_5fps = generate(SynthConfig.preset("tiny", fps=5.0))
    pd.testing.assert_frame_equal(events_5fps, events4)
    pd.testing.assert_frame_equal(generate_events(SynthConfig.preset("tiny"))[0], events4)
    assert n_frames_30(sessions4) == {s.session: 2 * s.n_frames for s in sessions4}


def test_session_09_has_no_speaking():
    sessions, _ = generate(SynthConfig.preset("tiny", sessions=10, duration_scale=0.6 / 37))
    assert [s.session for s in sessions] == [f"{i:02d}" for i in range(1, 11)]
    for s in sessions:
        sp = s.features[:, :, SL["speaking"]]
        if s.session == "09":
            assert not s.has_speaking and np.isnan(sp).all()
            assert np.isfinite(s.features[:, :, SL["headpose"]]).mean() > 0.8
        else:
            assert s.has_speaking and np.isin(sp, (0.0, 1.0)).all()


# ----------------------------------------------------------------------------------- per-frame features


def test_feature_widths_ranges_and_smoothness(tiny):
    sessions, _ = tiny
    for s in sessions:
        f = s.features
        assert f.dtype == np.float32 and f.shape == (3, round(f.shape[1]), FRAME_WIDTH)
        body, face = f[..., SL["body"]], f[..., SL["face"]]
        gaze, head, sp = f[..., SL["gaze"]], f[..., SL["headpose"]], f[..., SL["speaking"]]
        assert -150 <= np.nanmin(body) and np.nanmax(body) <= 800
        assert -100 <= np.nanmin(face) and np.nanmax(face) <= 450
        assert -0.8 <= np.nanmin(gaze[..., 0]) and np.nanmax(gaze[..., 0]) <= 1.4
        assert -0.65 <= np.nanmin(gaze[..., 1]) and np.nanmax(gaze[..., 1]) <= 0.7
        assert np.nanmax(np.abs(head[..., 0])) <= np.pi and np.nanmax(np.abs(head[..., 1])) <= np.pi / 2
        assert np.isin(sp, (0.0, 1.0)).all()
        for d in range(3):
            share = sp[d].mean()
            assert 0.05 < share < 0.6
            x = body[d, :, 1]  # neck x
            ok = np.isfinite(x)
            assert np.median(np.abs(np.diff(x[ok]))) < 4.0 < np.nanstd(x)  # smooth, but moving
            assert np.nanstd(gaze[d, :, 1]) > 0.1
        assert not np.allclose(np.nanmean(body[0], 0), np.nanmean(body[1], 0), atol=2.0)  # own seats


def test_missing_detections(medium):
    sessions, _, _ = medium[1.0]
    op_runs, rt_only = [], 0
    for s in sessions:
        for d in range(3):
            f = s.features[d]
            body, face = np.isnan(f[:, SL["body"]]), np.isnan(f[:, SL["face"]])
            gaze, head = np.isnan(f[:, SL["gaze"]]), np.isnan(f[:, SL["headpose"]])
            op = body.all(1)
            assert (body.any(1) == op).all() and (face.all(1) == op).all() and (face.any(1) == op).all()
            assert (gaze.all(1) == head.all(1)).all() and (gaze.any(1) == gaze.all(1)).all()
            assert gaze.all(1)[op].all()  # no face, no RT-GENE
            rt_only += int((gaze.all(1) & ~op).sum())
            edges = np.flatnonzero(np.diff(np.r_[0, op.astype(int), 0]))
            op_runs += list(edges[1::2] - edges[::2])
            assert op.mean() < 0.1 and gaze.all(1).mean() < 0.15
    assert len(op_runs) > 20 and max(op_runs) >= 3 and rt_only > 0


# ----------------------------------------------------------------------------------- planted cues


def test_speaking_suppresses_own_lifts(medium):
    c = medium[1.0][2]
    assert c["lift_rate_self_speaking_per_min"] < 0.5 * c["lift_rate_silence_per_min"]
    assert c["lift_rate_silence_per_min"] < c["lift_rate_other_speaking_per_min"]


@pytest.mark.parametrize("strength", [1.0, 0.0])
def test_own_cues_at_any_strength(medium, strength):
    c = medium[strength][2]
    assert c["lifts"] > 500
    # reach: the wrists move more in the 2 s before food_lifted than elsewhere
    assert c["wrist_displacement_2s_before_lift_px"] > 1.3 * c["wrist_displacement_elsewhere_px"]
    # gaze toward the speaker: phi is larger while the left co-diner speaks than while the right one does
    assert c["gaze_phi_left_speaks"] - c["gaze_phi_right_speaks"] > 0.3
    # head pose follows gaze, later
    assert 0.1 <= c["headpose_lag_s"] <= 0.8


def test_social_strength_switch(medium):
    on, off = medium[1.0][2], medium[0.0][2]
    # co-diners speak more in the 6 s before a target's food_lifted than on average, only when coupled
    assert on["codiner_speaking_before_lift"] - on["codiner_speaking_baseline"] > 0.03
    assert abs(off["codiner_speaking_before_lift"] - off["codiner_speaking_baseline"]) < 0.025
    # bite synchrony: co-diner food_lifted in the 6 s before vs. a control interval 30 s earlier
    assert on["codiner_lifts_in_6s_before_lift"] > 1.25 * on["codiner_lifts_control_30s_earlier"]
    assert 0.85 < off["codiner_lifts_in_6s_before_lift"] / off["codiner_lifts_control_30s_earlier"] < 1.18
    # own speaking no longer matters either (at 0 bites ignore the conversation)
    assert 0.75 < off["lift_rate_self_speaking_per_min"] / off["lift_rate_other_speaking_per_min"] < 1.33
    # the conversation itself is the same at both strengths (bites do not drive it)
    s_on, s_off = medium[1.0][0][0], medium[0.0][0][0]
    np.testing.assert_array_equal(s_on.features[:, :, SL["speaking"]], s_off.features[:, :, SL["speaking"]])


def test_ranges_reach_hhcd_extremes(medium):
    # HHCD (docs/synthetic.md): body about -150..800 px, face -100..450, head pose about +-pi and +-pi/2;
    # the extremes come from rare detector errors, the bulk stays inside the seat template's span
    sessions = medium[1.0][0]
    f = np.concatenate([s.features.reshape(-1, FRAME_WIDTH) for s in sessions])
    body, face, head = f[:, SL["body"]], f[:, SL["face"]], f[:, SL["headpose"]]
    assert -150 <= np.nanmin(body) < -50 and 700 < np.nanmax(body) <= 800
    assert -100 <= np.nanmin(face) < 0 and 350 < np.nanmax(face) <= 460
    assert np.nanmax(np.abs(head[:, 0])) > 3.0 and np.nanmax(np.abs(head[:, 1])) > 1.45
    assert np.nanmax(np.abs(head[:, 0])) <= np.pi and np.nanmax(np.abs(head[:, 1])) <= np.pi / 2
    assert 0.0 < np.nanmean(np.abs(head[:, 0]) > 2.0) < 0.02  # flips are rare
    assert 0 < np.nanpercentile(body, 0.1) and np.nanpercentile(body, 99.9) < 720


def _in_intervals(t, starts, ends):
    inside = np.zeros(len(t), bool)
    for a, b in zip(starts, ends):
        inside |= (t >= a) & (t < b)
    return inside


def test_mouth_opens_during_mouth_open(tiny):
    # OpenPose face points 62 and 66 (inner lips): the reference's mouth-opening measure is y66 - y62
    sessions, events = tiny
    inside, outside = [], []
    for s in sessions:
        t = np.arange(s.n_frames) / s.fps
        for i in range(3):
            y = s.features[i][:, SL["face"].start + 70 : SL["face"].stop]
            gap = y[:, 66] - y[:, 62]
            mo = events[(events["diner"] == f"{s.session}_{i + 1}") & (events["tier"] == "mouth_open")]
            m = _in_intervals(t, mo["start_ms"] / 1000.0, mo["end_ms"] / 1000.0)
            ok = np.isfinite(gap)
            inside.append(gap[m & ok])
            outside.append(gap[~m & ok])
    inside, outside = np.concatenate(inside), np.concatenate(outside)
    assert len(inside) > 100
    assert np.median(inside) > np.median(outside) + 12
    assert np.percentile(inside, 10) > np.percentile(outside, 90)
    assert 20 < np.median(inside) < 35  # the reference's "open" band is 25-35 px


def test_every_lift_has_its_food_to_mouth(hhcd_events):
    # bite features count food_to_mouth: each food_lifted is followed by one food_to_mouth before the next
    # lift, and each food_to_mouth by a mouth_open just before it (HHCD timings, docs/synthetic.md)
    events, _ = hhcd_events
    l2m, o2m = [], []
    for d, g in events.groupby("diner"):
        lift, mouth, opened = (
            np.sort(g.loc[g["tier"] == t, "start_ms"].to_numpy() / 1000.0)
            for t in ("food_lifted", "food_to_mouth", "mouth_open")
        )
        assert len(lift) == len(mouth) == len(opened) > 0, d
        assert (lift < mouth).all() and (mouth[:-1] < lift[1:]).all(), d
        assert (opened <= mouth).all() and (opened[1:] > mouth[:-1]).all(), d
        l2m.append(mouth - lift)
        o2m.append(mouth - opened)
    l2m, o2m = np.concatenate(l2m), np.concatenate(o2m)
    assert abs(l2m.mean() - 1.8) < 0.3 and 2.0 < l2m.std() < 5.0
    assert abs(o2m.mean() - 0.3) < 0.05 and 0.1 < o2m.std() < 0.3


def test_synth_command_output_policy(tmp_path, capsys):
    from sonnet_jax.cli import main

    out = tmp_path / "s"
    args = ["synth", "--preset", "tiny", "--sessions", "1", "--duration-scale", "0.02", "--out", str(out)]
    assert main(args) == 0 and read_meta(out)["params"]["negatives"] == "reference"
    before = (out / "labels.csv").read_bytes()
    assert main(args + ["--negatives", "random"]) == 2  # an existing product: only with --overwrite
    assert "--overwrite" in capsys.readouterr().err and (out / "labels.csv").read_bytes() == before
    assert main(args + ["--negatives", "random", "--overwrite"]) == 0
    assert read_meta(out)["params"]["negatives"] == "random"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    assert main(args[:-1] + [str(mine), "--overwrite"]) == 2  # never a folder that is not a product
    assert "not a sonnet-jax sessions" in capsys.readouterr().err
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith(".s.lock")) == ["mine", "s"]
