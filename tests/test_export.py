"""Export bundles: round trip, checksums, spec checks, numpy-runtime parity with the JAX models, replay."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.windows import clean_features
from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.models.registry import MODEL_NAMES
from sonnet_jax.presets import resolve
from sonnet_jax.runtime import BundleError, Predictor, SpecMismatchError, clean_frames, load_bundle, read_safetensors
from sonnet_jax.runtime.manifest import manifest_digest
from sonnet_jax.spec import FEATURE_GROUPS, FeatureSpec
from sonnet_jax.train.rundir import load_fold_checkpoint
from tests.run_fixtures import jax_proba, make_run


@pytest.fixture(scope="module")
def bundle_couplet(tiny_data, tmp_path_factory):
    sess, cache = tiny_data
    root = tmp_path_factory.mktemp("bundle")
    run = make_run(root / "run", cache, "couplet-sonnet")
    return export_bundle(run, root / "bundle"), run


# ------------------------------------------------------------------------------------------- parity


@pytest.mark.parametrize(
    "model,drop,bite_scale",
    [(m, (), (1.0, 1.0)) for m in MODEL_NAMES]
    + [
        ("triplet-sonnet", ("body_face",), (1.0, 1.0)),
        ("triplet-sonnet", (), (0.1, 0.5)),
        ("couplet-tcn", (), (0.1, 0.5)),
    ],
)
@pytest.mark.slow
def test_runtime_equals_jax_model(tiny_data, tmp_path, model, drop, bite_scale):
    sess, cache = tiny_data
    run = make_run(tmp_path / "run", cache, model, drop=drop, bite_scale=bite_scale)
    out = export_bundle(run, tmp_path / "bundle")
    w, spec = load_windows(cache, FeatureSpec.from_drop(drop, fps=5.0))
    idx = np.random.default_rng(0).choice(len(w), size=24, replace=False)
    x = np.asarray(w.x[np.sort(idx)])
    bite = np.asarray(w.bite[np.sort(idx)]).copy()
    bite[::3, 0] *= 0.2  # robot-scaled values too
    pj = jax_proba(run, x, bite)
    pr = Predictor(load_bundle(out, expected_spec=spec))
    pn = pr.predict_proba(x[:, 0], x[:, 1], x[:, 2], bite)
    assert pn.shape == (24,)
    assert np.abs(pn - pj).max() < 1e-5, (model, np.abs(pn - pj).max())
    assert ((pj > 0.02) & (pj < 0.98)).mean() > 0.5, "probabilities saturated: parity check would be vacuous"
    assert pj.std() > 1e-3, "probabilities constant: parity check would be vacuous"
    np.testing.assert_array_equal(pr.predict(x[:, 0], x[:, 1], x[:, 2], bite), pn >= 0.5)
    # one window without a batch axis gives the same number
    one = pr.predict_proba(x[0, 0], x[0, 1], x[0, 2], bite[:1])
    assert abs(one[0] - pn[0]) < 1e-6  # float32 rounding differs with the batch size
    if model.startswith("couplet"):  # the target's frames never reach a Couplet model's output
        assert np.allclose(pr.predict_proba(x[:, 0] * 0 + 7, x[:, 1], x[:, 2], bite), pn)
    else:
        assert not np.allclose(pr.predict_proba(x[::-1, 0], x[:, 1], x[:, 2], bite), pn)


# ------------------------------------------------------------------------------------------- bundle


def test_bundle_round_trip(bundle_couplet):
    out, run = bundle_couplet
    m = json.loads((out / "manifest.json").read_text())
    assert m["format"] == "sonnet-jax-bundle" and m["format_version"] == 2
    assert m["model"]["name"] == "couplet-sonnet" and m["model"]["config"]["gamma"] == 4
    assert m["inputs"]["diner_order"] == ["target", "left", "right"]
    assert [(g["name"], g["width"]) for g in m["inputs"]["groups"]] == list(FEATURE_GROUPS)
    assert m["inputs"]["width"] == 173 and m["inputs"]["fps"] == 5.0 and m["inputs"]["window_frames"] == 30
    assert m["decision"]["threshold"] == 0.5
    assert m["robot"]["time_since_last_bite_factor"] == pytest.approx(0.2)
    assert m["robot"]["sample_every_s"] == 3.0
    assert m["training"]["run"]["train"]["batch_size"] == resolve("tiny", "couplet-sonnet")[0].train.batch_size
    assert m["training"]["fold"] == "all" and m["scaler"]["applied"] is False
    assert set(m["files"]) == {"weights.safetensors"} and len(m["files"]["weights.safetensors"]["sha256"]) == 64
    assert m["manifest_sha256"] == manifest_digest(m)
    # tensors: the runtime's reader, the reference safetensors library and the checkpoint agree
    from safetensors.numpy import load_file

    mine, meta = read_safetensors(out / "weights.safetensors")
    ref = load_file(str(out / "weights.safetensors"))
    assert set(mine) == set(ref) and meta["model"] == "couplet-sonnet"
    for k in ref:
        np.testing.assert_array_equal(mine[k], ref[k])
    ck = load_fold_checkpoint(run / "checkpoints" / "fold-all")
    np.testing.assert_array_equal(mine["params/conv_a1/kernel"], ck["variables"]["params"]["conv_a1"]["kernel"])
    np.testing.assert_array_equal(mine["batch_stats/bn_x1/var"], ck["variables"]["batch_stats"]["bn_x1"]["var"])
    assert "params/conv_c1/kernel" not in mine  # Couplet: no target branch
    b = load_bundle(out)
    assert b.inputs.frames == 30 and b.tslb_factor == pytest.approx(0.2) and b.model_name == "couplet-sonnet"


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_tampered_bundle_is_refused(bundle_couplet, tmp_path):
    out, _ = bundle_couplet
    # a flipped byte in the weights
    b1 = _copy(out, tmp_path / "b1")
    data = bytearray((b1 / "weights.safetensors").read_bytes())
    data[-3] ^= 0x01
    (b1 / "weights.safetensors").write_bytes(bytes(data))
    with pytest.raises(BundleError, match="weights.safetensors: checksum mismatch"):
        load_bundle(b1)
    # an edited manifest (a different threshold) without a matching checksum
    b2 = _copy(out, tmp_path / "b2")
    m = json.loads((b2 / "manifest.json").read_text())
    m["decision"]["threshold"] = 0.1
    (b2 / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest checksum mismatch"):
        load_bundle(b2)
    # another format version (checksum recomputed: the version check itself refuses it)
    m = json.loads((out / "manifest.json").read_text())
    m["format_version"] = 99
    m["manifest_sha256"] = manifest_digest(m)
    b3 = _copy(out, tmp_path / "b3")
    (b3 / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="format version 99"):
        load_bundle(b3)
    # a missing weights file, and no manifest at all
    b4 = _copy(out, tmp_path / "b4")
    (b4 / "weights.safetensors").unlink()
    with pytest.raises(BundleError, match="missing"):
        load_bundle(b4)
    with pytest.raises(BundleError, match="not a bundle"):
        load_bundle(tmp_path)
    # a truncated safetensors header is reported, not crashed on
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(struct.pack("<Q", 10_000) + b"{}")
    with pytest.raises(BundleError, match="not a safetensors file"):
        read_safetensors(bad)


def test_spec_mismatch_errors(bundle_couplet):
    out, _ = bundle_couplet
    load_bundle(out, expected_spec=FeatureSpec(fps=5.0))  # the right spec passes
    load_bundle(out, expected_spec=list(FEATURE_GROUPS))
    wrong_order = [("face", 140), ("body", 28), ("gaze", 2), ("headpose", 2), ("speaking", 1)]
    with pytest.raises(SpecMismatchError, match="in this order"):
        load_bundle(out, expected_spec=wrong_order)
    wrong_width = [("body", 28), ("face", 139), ("gaze", 2), ("headpose", 2), ("speaking", 1)]
    with pytest.raises(SpecMismatchError, match="'face' is 140 wide in the bundle, the caller's is 139"):
        load_bundle(out, expected_spec=wrong_width)
    with pytest.raises(SpecMismatchError, match="groups differ"):
        load_bundle(out, expected_spec=FeatureSpec.from_drop(("speaking",), fps=5.0))
    with pytest.raises(SpecMismatchError, match="15 fps"):
        load_bundle(out, expected_spec=FeatureSpec(fps=15.0))
    pr = Predictor(load_bundle(out))
    z = np.zeros((2, 30, 173), np.float32)
    with pytest.raises(ValueError, match=r"\(B, 30, 173\)"):
        pr.predict_proba(z, z[:, :, :170], z, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        pr.predict_proba(z, z * np.nan, z, np.zeros((2, 2)))


def test_export_chooses_checkpoints_and_refuses_baselines(tiny_data, tmp_path):
    _, cache = tiny_data
    run = make_run(tmp_path / "loso", cache, "couplet-tcn", folds=("01", "02"))
    with pytest.raises(BundleError, match=r"folds \['01', '02'\]: pass --fold SS"):
        export_bundle(run, tmp_path / "b")
    with pytest.raises(BundleError, match="no checkpoint for fold '07'"):
        export_bundle(run, tmp_path / "b", fold="07")
    out = export_bundle(run, tmp_path / "b", fold="02")
    m = json.loads((out / "manifest.json").read_text())
    assert m["training"]["fold"] == "02" and m["training"]["mode"] == "loso" and m["scaler"]["applied"] is True
    b = load_bundle(out)
    assert b.scaler_hi.shape == (3, 173) and (b.scaler_hi >= b.scaler_lo).all() and (b.scaler_hi > b.scaler_lo).any()
    (tmp_path / "svm").mkdir()
    (tmp_path / "svm" / "config.json").write_text(
        json.dumps({"format": "sonnet-jax-run/1", "run": resolve("tiny", "svm")[0].to_dict()})
    )
    with pytest.raises(BundleError, match="not a neural model"):
        export_bundle(tmp_path / "svm", tmp_path / "b2")
    with pytest.raises(BundleError, match="not a run directory"):
        export_bundle(tmp_path / "nothing", tmp_path / "b3")


def test_clean_frames_equals_clean_features():
    rng = np.random.default_rng(5)
    f = rng.normal(100, 30, size=(3, 80, 173)).astype(np.float32)
    f[0, 10:15, 168:170] = np.nan  # RT-GENE gap inside
    f[1, :4, 170:172] = np.nan  # gap at the start (edge hold)
    f[2, 70:, 168] = np.nan  # gap at the end
    f[2, :, 171] = np.nan  # never any head pose value -> 0
    f[1, 20:25, :168] = np.nan  # OpenPose miss -> 0
    f[0, 30:40, 172] = np.nan  # missing speaking -> 0
    got = clean_frames(f, FEATURE_GROUPS)
    np.testing.assert_array_equal(got, clean_features(f))
    assert not np.isnan(got).any() and np.isnan(f).any()  # input untouched
    # a kept subset of groups is cleaned the same as the full frame's columns
    sub = [("gaze", 2), ("headpose", 2), ("speaking", 1)]
    np.testing.assert_array_equal(clean_frames(f[..., 168:], sub), clean_features(f)[..., 168:])
    with pytest.raises(ValueError, match="173"):
        clean_frames(f[..., :100], FEATURE_GROUPS)


# ------------------------------------------------------------------------------------------- replay


def test_replay_tiny_session(bundle_couplet, tiny_data, tmp_path):
    from sonnet_jax.data.session import load_events
    from sonnet_jax.deploy.replay import POLICIES, format_summary, replay

    out, _ = bundle_couplet
    sess, _ = tiny_data
    png = tmp_path / "timeline.png"
    s = replay(out, sess, "02", tolerance_s=2.0, plot=png, feed_duration_s=0.0)  # instantaneous feeds
    assert set(s["per_diner"]) == {"02_1", "02_2", "02_3"} and s["policies"] == list(POLICIES)
    for p in POLICIES:
        m = s["overall"][p]
        for k in ("served_within_tol", "feeds_too_early", "mean_delay_s", "n_feeds", "n_bites", "feeds_late"):
            assert k in m
        assert m["feeds_on_time"] + m["feeds_too_early"] + m["feeds_late"] == m["n_feeds"]
    ev = load_events(sess)
    n_real = sum(((ev["diner"] == d) & (ev["tier"] == "food_lifted")).sum() for d in s["per_diner"])
    assert 0 < s["overall"]["learned"]["n_bites"] <= n_real
    # always-feed feeds at every 3 s tick: every bite is within 2 s (> half a tick) of a feed
    assert s["overall"]["always-feed"]["served_within_tol"] == 1.0
    tl = s["timelines"]["02_1"]
    assert np.allclose(np.diff(tl["ticks"]), 3.0) and tl["ticks"][0] == pytest.approx(6.0)
    assert len(tl["feeds"]["always-feed"]) == len(tl["ticks"])
    fixed = np.asarray(tl["feeds"]["fixed-interval"])
    assert fixed.size >= 1 and fixed[0] == pytest.approx(45.0) and np.all(np.diff(fixed) >= 44.5)
    # the learned policy's bite features come from its own feeds, times the bundle's 1/5
    feeds = np.asarray(tl["feeds"]["learned"])
    for t, (tslb, n) in zip(tl["ticks"], tl["model_bite"]):
        k = int((feeds < t - 1e-6).sum())
        last = feeds[k - 1] if k else 0.0
        assert n == k and tslb == pytest.approx((t - last) * 0.2, abs=1e-4)
    assert s["tslb_factor"] == pytest.approx(0.2) and s["bite_source"] == "policy"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert "fixed-interval" in format_summary(s)
    # real-bite features: human speed (factor 1) and the diner's own food_lifted count
    r = replay(out, sess, "02", target=1, tolerance_s=2.0, bite_source="real", feed_duration_s=0.0)
    assert list(r["per_diner"]) == ["02_1"] and r["tslb_factor"] == 1.0
    bites = np.asarray(r["timelines"]["02_1"]["bites"])
    for t, (_, n) in zip(r["timelines"]["02_1"]["ticks"], r["timelines"]["02_1"]["model_bite"]):
        assert n == (bites < t - 1e-6).sum()
    with pytest.raises(ValueError, match="not in session"):
        replay(out, sess, "02", target="03_1")


def test_score_feeds_by_hand():
    from sonnet_jax.deploy.replay import score_feeds

    bites = [10.0, 30.0, 60.0]
    m = score_feeds([9.0, 20.0, 33.5, 70.0], bites, 2.0, 0.0, 80.0)
    assert m["n_bites"] == 3 and m["n_feeds"] == 4
    assert m["served_within_tol"] == pytest.approx(1 / 3)  # only 10.0 (fed at 9.0)
    assert (m["feeds_on_time"], m["feeds_too_early"], m["feeds_late"]) == (1, 0, 3)
    # delays: 10 -> 9 (-1), 30 -> 33.5 (3.5), 60 -> 70 (10)
    assert m["mean_delay_s"] == pytest.approx((-1 + 3.5 + 10) / 3) and m["unserved"] == 0
    m = score_feeds([25.0], bites, 2.0, 0.0, 80.0)
    assert m["feeds_too_early"] == 1 and m["unserved"] == 2  # nothing after 30 - 2: 30 and 60 unserved
    assert m["mean_delay_s"] == pytest.approx(15.0) and m["served_within_tol"] == 0.0


def test_replay_other_frame_rate_and_no_speaking(bundle_couplet, sessions_dir, tmp_path):
    """A hand-made sessions dir at 10 fps (resampled to the bundle's 5 fps); session 03 has no speaking."""
    from sonnet_jax.deploy.replay import replay, summary_json

    out, _ = bundle_couplet
    root, _, _ = sessions_dir
    s = replay(out, root, ["01", "03"], tolerance_s=1.5)
    assert len(s["per_diner"]) == 6 and any("03 has no speaking" in n for n in s["notes"])
    tl = s["timelines"]["03_2"]
    assert np.allclose(np.diff(tl["ticks"]), 3.0) and max(tl["missing"]) == 0.0  # 10 fps covers every 5 fps sample
    assert json.loads(summary_json(s))["overall"]["learned"]["n_bites"] > 0
    with pytest.raises(ValueError, match="plot_diner"):
        replay(out, root, "01", plot=tmp_path / "x.png", plot_diner="02_1")
