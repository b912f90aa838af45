"""Replay of the four policies (learned, fixed interval, Mouth-Open, always feed) with a feed duration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sonnet_jax.data.session import load_events
from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.deploy.replay import FEED_DURATION_S, POLICIES, format_summary, replay
from tests.run_fixtures import make_run


@pytest.fixture(scope="module")
def setup(tiny_data, tmp_path_factory):  # noqa: F811
    sess, cache = tiny_data
    root = tmp_path_factory.mktemp("replay")
    return export_bundle(make_run(root / "run", cache, "couplet-sonnet"), root / "bundle"), sess


def test_four_policies_with_the_paper_feed_duration(setup, tmp_path):
    bundle, sess = setup
    png = tmp_path / "tl.png"
    s = replay(bundle, sess, ["01", "02"], tolerance_s=3.0, plot=png)
    assert FEED_DURATION_S == 14.0 and s["feed_duration_s"] == 14.0
    assert s["policies"] == list(POLICIES) == ["learned", "fixed-interval", "mouth-open", "always-feed"]
    for did, tl in s["timelines"].items():
        ticks = np.asarray(tl["ticks"])
        for p in POLICIES:
            f = np.asarray(tl["feeds"][p])
            assert np.all(np.diff(f) >= 14.0 - 1e-9), (did, p, f)  # no feed starts during a feed
            assert f.size == 0 or f[0] >= 6.0 - 1e-9  # nor before the first full window
        # always feed: the first tick, then the first tick after each feed's 14 s: every 15 s on the 3 s grid
        assert tl["feeds"]["always-feed"] == pytest.approx(list(ticks[::5]))
        fixed = np.asarray(tl["feeds"]["fixed-interval"])
        if fixed.size:
            assert fixed[0] == pytest.approx(45.0) and np.all(np.diff(fixed) >= 44.5 + 14.0)
        # the learned policy's busy ticks are exactly those within 14 s of its previous feed
        feeds = np.asarray(tl["feeds"]["learned"])
        for t, busy in zip(ticks, tl["busy"]):
            prev = feeds[feeds < t - 1e-9]
            assert busy == bool(prev.size and t < prev[-1] + 14.0 - 1e-9)
    for p in POLICIES:
        m = s["overall"][p]
        assert m["feeds_on_time"] + m["feeds_too_early"] + m["feeds_late"] == m["n_feeds"]
        assert 0 <= m["bites_served"] <= m["n_bites"]
    table = format_summary(s)
    for p in POLICIES:
        assert f"| {p} |" in table
    for col in ("bites served on time", "too-early feeds", "mean wait (s)"):
        assert col in table
    assert "feed duration 14 s" in table
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_mouth_open_feeds_follow_the_targets_mouth(setup):
    """The synthetic generator opens the target's mouth (face points 62/66) in each mouth_open annotation:
    Mouth-Open feeds there, shortly after the opening starts."""
    bundle, sess = setup
    s = replay(bundle, sess, "02", tolerance_s=3.0, feed_duration_s=0.0)
    ev = load_events(sess)
    n_feeds = n_inside = 0
    for did, tl in s["timelines"].items():
        mo = ev[(ev["diner"] == did) & (ev["tier"] == "mouth_open")]
        spans = np.stack([mo["start_ms"].to_numpy() / 1000.0, mo["end_ms"].to_numpy() / 1000.0], 1)
        for f in tl["feeds"]["mouth-open"]:
            n_feeds += 1
            n_inside += bool(((f >= spans[:, 0] - 0.2) & (f <= spans[:, 1] + 0.3)).any())
        # the measure itself is higher inside the annotations
        t = np.arange(len(tl["mouth_opening"])) / tl["fps"]
        m = np.asarray(tl["mouth_opening"])
        inside = ((t[:, None] >= spans[None, :, 0]) & (t[:, None] <= spans[None, :, 1])).any(1) & (m >= 0)
        assert np.median(m[inside]) > np.median(m[~inside & (m >= 0)]) + 0.05
    assert n_feeds >= 3 and n_inside / n_feeds >= 0.8, (n_inside, n_feeds)
    assert s["overall"]["mouth-open"]["too_early_frac"] <= 0.25


def test_no_feed_duration_and_settings(setup):
    bundle, sess = setup
    s = replay(bundle, sess, "02", target=1, feed_duration_s=0.0)
    tl = s["timelines"]["02_1"]
    assert len(tl["feeds"]["always-feed"]) == len(tl["ticks"])  # instantaneous feeds: every tick
    with pytest.raises(ValueError, match="feed_duration_s"):
        replay(bundle, sess, "02", feed_duration_s=float("nan"))
    with pytest.raises(ValueError, match="close_threshold"):
        replay(bundle, sess, "02", mouth_open=0.1, mouth_close=0.2)
    with pytest.raises(ValueError, match="tolerance_s"):
        replay(bundle, sess, "02", tolerance_s=0)


def test_replay_cli(setup, tmp_path, capsys):
    from sonnet_jax.cli import main

    bundle, sess = setup
    js = tmp_path / "r.json"
    assert (
        main(
            [
                "replay",
                str(bundle),
                "--sessions",
                str(sess),
                "--session",
                "01",
                "--target",
                "2",
                "--feed-duration",
                "10",
                "--mouth-open",
                "0.25",
                "--json",
                str(js),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "feed duration 10 s" in out and "mouth open/closed at 0.25/0.16" in out
    assert sum(f"| {p} |" in out for p in POLICIES) == 4
    r = json.loads(js.read_text())
    assert r["feed_duration_s"] == 10.0 and r["mouth_open"]["open_threshold"] == 0.25
    assert set(r["overall"]) == set(POLICIES)


@pytest.mark.parametrize("damage", ["duplicate", "same_start"])
def test_replay_refuses_an_event_given_twice(setup, tmp_path, capsys, damage):
    """A food_lifted row given twice (or a second one at the same start) would count one real bite
    twice in every policy's score: refused, naming events.csv, the row and the row it repeats."""
    import shutil

    from sonnet_jax.cli import main
    from sonnet_jax.data.errors import DataError

    bundle, sess = setup
    copy = Path(shutil.copytree(sess, tmp_path / "s"))
    p = copy / "events.csv"
    lines = p.read_text().splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("01,01_2,food_lifted,"))
    row = lines[k].split(",")
    if damage == "same_start":
        row[4] = str(int(row[4]) + 100)
    p.write_text("\n".join(lines + [",".join(row)]) + "\n")
    n = len(lines) - 1
    what = "repeats" if damage == "duplicate" else "starts at the same time as"
    with pytest.raises(DataError, match=rf"events.csv: row {n + 1} \(line {n + 2} of a CSV\) {what} row {k}\b"):
        replay(bundle, copy, ["01"])
    assert main(["replay", str(bundle), "--sessions", str(copy), "--session", "01"]) == 2
    err = capsys.readouterr().err
    assert f"{p}: row {n + 1}" in err and "Traceback" not in err


def test_replay_refuses_a_tslb_factor_beyond_its_bound(setup, capsys):
    """`replay --tslb-factor 1e300` (finite, but the bite feature it makes is not) is refused naming the
    setting and its bound, before any tick runs."""
    from sonnet_jax.cli import main

    bundle, sess = setup
    args = ["replay", str(bundle), "--sessions", str(sess), "--session", "01", "--target", "2"]
    assert main([*args, "--tslb-factor", "1e300"]) == 2
    assert "tslb_factor must be <= 1000, got 1e+300" in capsys.readouterr().err
