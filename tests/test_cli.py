"""End-to-end through the command line at the tiny preset."""

import json
import subprocess
import sys

import pandas as pd
import pytest

from sonnet_jax.cli import main
from sonnet_jax.data.labels import read_label_table
from sonnet_jax.eval.metrics import METRIC_NAMES


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    assert main(["synth", "--preset", "tiny", "--out", str(d / "synth"), "--seed", "3"]) == 0
    assert main(["windows", str(d / "synth"), "--fps", "5", "--out", str(d / "cache"), "--quiet"]) == 0
    return d


def test_every_subcommand_has_help(capsys):
    """Each subcommand's --help in process; one of them through ``python -m sonnet_jax.cli`` too."""
    r = subprocess.run([sys.executable, "-m", "sonnet_jax.cli", "loso", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage" in r.stdout and "--preset" in r.stdout
    for cmd in (
        "synth",
        "import",
        "windows",
        "labels",
        "loso",
        "config",
        "report",
        "models",
        "demo",
        "sweep",
        "train-deploy",
        "export",
        "replay",
        "env",
    ):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        out = capsys.readouterr().out
        assert e.value.code == 0 and out.startswith("usage: ") and f" {cmd} " in out.splitlines()[0] + " ", cmd


def test_always_feed_from_events(tiny, tmp_path, capsys):
    out = tmp_path / "af.json"
    labels = tiny / "synth" / "labels.csv"
    assert (
        main(
            [
                "loso",
                "--model",
                "always-feed",
                "--events",
                str(labels),
                "--set",
                "data.exclude_sessions=04",  # a session the table has (one it lacks is refused)
                "--json",
                str(out),
            ]
        )
        == 0
    )
    s = json.loads(out.read_text())
    assert set(s) >= {"folds", "mean", "std", "per_fold"}
    assert set(s["mean"]) >= set(METRIC_NAMES)
    lab = read_label_table(labels)
    per = lab[lab["Session Number"] != "04"].groupby("Session Number")["label"].mean()
    assert s["folds"] == len(per) and "04" not in {f["session"] for f in s["per_fold"]}
    assert s["mean"]["accuracy"] == pytest.approx(per.mean(), abs=1e-6)
    assert s["mean"]["recall"] == 1.0 and s["mean"]["nmcc"] == 0.5
    assert "Always Feed" in capsys.readouterr().out


def _loso(tiny, out, *sets, model="couplet-tcn", preset="tiny"):
    """`sonnet-jax loso` on the tiny cache with `--set` for each of `sets`; its exit status."""
    args = ["loso", "--cache", str(tiny / "cache"), "--model", model, "--preset", preset, "--out", str(out)]
    return main([*args, "--quiet", *[a for kv in sets for a in ("--set", kv)]])


@pytest.mark.slow
def test_loso_run_dir_and_report(tiny, tmp_path, capsys):
    run = tmp_path / "run"
    assert _loso(tiny, run, "train.max_epochs=2", "data.test_sessions=01,02") == 0
    for f in ("config.json", "per_fold.csv", "summary.json", "curves.csv", "predictions.csv", "timings.json"):
        assert (run / f).exists(), f
    assert (run / "checkpoints" / "fold-01").is_dir() and not (run / "state").exists()
    pf = pd.read_csv(run / "per_fold.csv", dtype={"session": str})
    assert list(pf.session) == ["01", "02"]
    pred = pd.read_csv(run / "predictions.csv", dtype={"session": str})
    assert set(pred.session) == {"01", "02"} and pred.probability.between(0, 1).all()
    t = json.loads((run / "timings.json").read_text())
    assert t["compile_seconds"] > 0 and t["train_seconds"] > 0
    # same command again, under another ExecConfig: the finished run is reused, not retrained
    mtime = (run / "summary.json").stat().st_mtime_ns
    assert _loso(tiny, run, "max_epochs=2", "test_sessions=1,2", "exec.strategy=sequential") == 0
    assert (run / "summary.json").stat().st_mtime_ns == mtime
    # another config into the same directory is refused (exit 2, the reason on stderr)
    capsys.readouterr()
    assert _loso(tiny, run, "train.max_epochs=3", "data.test_sessions=01,02") == 2
    assert "different configuration" in capsys.readouterr().err
    png = tmp_path / "p.png"
    assert main(["report", str(run), "--plot", str(png)]) == 0
    assert "Couplet-TCN" in capsys.readouterr().out and png.stat().st_size > 1000


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["windows", str(tmp_path / "missing"), "--quiet"]) == 2
    assert "no such" in capsys.readouterr().err
    bad = tmp_path / "labels.csv"
    bad.write_text(",Name,Session Number,Person Number,Start Frame,label\n0,1_1,1,1,10,1\n")
    assert main(["loso", "--model", "always-feed", "--events", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["paper", "reference"])
def test_loso_runs_the_paper_and_reference_recipes(tiny, tmp_path, preset):
    """Both training recipes run end to end (their schedules, L2 and checkpoint rules), shrunk to the
    tiny data: the recipe fields come from the preset, only widths and epochs are overridden."""
    run = tmp_path / preset
    shrink = ("data.drop=face", "model.w=0.0625", "train.max_epochs=2", "train.batch_size=16", "data.test_sessions=01")
    assert _loso(tiny, run, *shrink, model="couplet-sonnet", preset=preset) == 0
    cfg = json.loads((run / "config.json").read_text())["run"]
    want = {"paper": ("constant", 1e-4, False, "val_loss", 0), "reference": ("exponential", 1e-3, True, "val_f1", 42)}
    t, m = cfg["train"], cfg["model"]
    assert (t["lr_schedule"], t["lr"], m["l2_dense"], t["checkpoint_criterion"], t["seed"]) == want[preset]
    assert json.loads((run / "summary.json").read_text())["folds"] == 1


@pytest.mark.slow
def test_nan_learning_rate_and_training_are_refused(tiny, tmp_path, capsys):
    for bad in ("train.lr=nan", "train.lr=inf"):
        assert _loso(tiny, tmp_path / "r", bad) == 2
        assert "finite" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    # a learning rate that makes the loss explode: exit 2 naming the fold and the epoch
    assert _loso(tiny, tmp_path / "r2", "train.lr=1e30", "data.test_sessions=01", "model.bite_scale=1000,1000") == 2
    err = capsys.readouterr().err
    assert "the loss is not finite" in err and "fold 01, epoch" in err
    assert not (tmp_path / "r2" / "summary.json").exists()
