"""TensorBoard event files of loso, sweep and train-deploy runs, read back with TensorBoard's own event
reader and compared with curves.csv, per_fold.csv and results.csv (sonnet_jax/io/tensorboard.py)."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.windows import build_windows
from sonnet_jax.eval.metrics import METRIC_NAMES
from sonnet_jax.io import tensorboard as TB
from sonnet_jax.presets import resolve
from tests.conftest import make_sessions

pytest.importorskip("tensorboardX", reason="the [tensorboard] extra writes the event files")
event_accumulator = pytest.importorskip(
    "tensorboard.backend.event_processing.event_accumulator", reason="TensorBoard reads the event files"
)

SETS = {"train.max_epochs": 4, "train.patience": 2, "train.batch_size": 8}


def read_run(folder: Path):
    """{tag: [(step, value), ...]} of one TensorBoard run folder, through TensorBoard's reader."""
    acc = event_accumulator.EventAccumulator(str(folder), size_guidance={event_accumulator.SCALARS: 0})
    acc.Reload()
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}, acc


def assert_events_equal_curves(run_dir: Path, curves: pd.DataFrame):
    runs = sorted(p.name for p in (run_dir / TB.TB_DIR).iterdir())
    assert runs == sorted(TB.fold_run(s) for s in curves["session"].unique())
    for s, c in curves.groupby("session"):
        scal, _ = read_run(run_dir / TB.TB_DIR / TB.fold_run(s))
        for col, tag in TB.CURVE_TAGS.items():
            steps = [st for st, _ in scal[tag]]
            assert steps == sorted(c["epoch"]), (s, tag)  # every epoch once, none twice
            np.testing.assert_allclose([v for _, v in scal[tag]], c.sort_values("epoch")[col], rtol=1e-6)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("tb") / "sessions"
    make_sessions(root, n_sessions=4, minutes=0.4, no_speaking=())
    return build_windows(root, root.parent / "cache", fps=2.5)


@pytest.mark.slow
def test_loso_events_hold_every_folds_curves_and_test_metrics(cache, tmp_path):
    from sonnet_jax.train.runners import run_loso

    run, exe = resolve("tiny", "triplet-sonnet", {**SETS, "train.lr_schedule": "exponential", "lr_decay_steps": 3})
    out = tmp_path / "run"
    run_loso(cache, run, out, exe, quiet=True)
    curves = pd.read_csv(out / "curves.csv", dtype={"session": str})
    assert len(curves) > 4 * 2
    # the learning rate decays per step (the schedule, as the optimizer applies it); the counter counts
    assert curves.groupby("session")["lr"].apply(lambda v: (np.diff(v.to_numpy()) < 0).all()).all()
    assert curves["lr"].iloc[0] == pytest.approx(run.train.lr)
    assert (curves.loc[curves["improved"] & (curves["epoch"] > 0), "stop_counter"] == 0).all()
    assert_events_equal_curves(out, curves)
    per_fold = pd.read_csv(out / "per_fold.csv", dtype={"session": str})
    for _, r in per_fold.iterrows():
        scal, _ = read_run(out / TB.TB_DIR / TB.fold_run(r["session"]))
        for m in METRIC_NAMES:
            ((step, v),) = scal[TB.TEST_PREFIX + m]
            assert step == r["best_epoch"] and v == pytest.approx(r[m], rel=1e-6)


@pytest.mark.slow
def test_resumed_run_continues_its_curves_without_duplicated_steps(cache, tmp_path, monkeypatch):
    """Killed two epochs after its last resume state: the event files then hold epochs the state does
    not; the resumed run's files hold every epoch exactly once, equal to its curves.csv."""
    from sonnet_jax.train import runners

    run, exe = resolve("tiny", "triplet-sonnet", {**SETS, "train.max_epochs": 6, "train.patience": 6})
    exe = exe.__class__(**{**exe.__dict__, "checkpoint_every": 2, "fold_chunk": 2})
    out = tmp_path / "run"
    real = TB.RunEvents.append
    seen = {"epochs": 0}

    class Killed(Exception):
        pass

    def append_then_die(self, rows):
        real(self, rows)
        seen["epochs"] += 1
        if seen["epochs"] == 1 + 6:  # the start's record, then epochs 0-5; states saved after epochs 1 and 3
            raise Killed

    monkeypatch.setattr(TB.RunEvents, "append", append_then_die)
    with pytest.raises(Killed):
        runners.run_loso(cache, run, out, exe, quiet=True)
    monkeypatch.setattr(TB.RunEvents, "append", real)
    first = sorted((out / TB.TB_DIR).iterdir())
    scal, _ = read_run(first[0])
    assert len(scal[TB.CURVE_TAGS["val_loss"]]) == 6  # epochs 4 and 5 lie beyond the last saved state
    runners.run_loso(cache, run, out, exe, quiet=True)
    curves = pd.read_csv(out / "curves.csv", dtype={"session": str})
    assert_events_equal_curves(out, curves)


@pytest.mark.slow
def test_tiny_sweep_hparams_summary_lists_every_point(cache, tmp_path):
    from tensorboard.plugins.hparams import metadata

    from sonnet_jax.sweep import nested_select, read_results, run_sweep
    from sonnet_jax.sweep.config import sweep_from_dict
    from sonnet_jax.sweep.report import report_sweep

    raw = {
        "name": "tb",
        "preset": "tiny",
        "data": {"source": str(cache), "fps": 2.5},
        "grid": {"model": ["triplet-sonnet"], "gamma": [1, 3], "lr": [1e-3, 3e-3]},
        "options": {"max_epochs": 2, "patience": 2},
    }
    r = run_sweep(sweep_from_dict(raw, "test"), tmp_path / "sw", quiet=True)
    report_sweep(r["out"], plots=False)
    df = read_results(r["out"])
    sel = nested_select(df, "val_loss", ["gamma", "lr"])
    (nested,) = [v["summary"]["mean"]["nmcc"] for v in sel.values()]
    sessions = sorted((r["out"] / TB.TB_DIR).iterdir())
    assert [p.name for p in sessions] == sorted(df["point"].unique()) and len(sessions) == 4
    for p in sessions:
        scal, acc = read_run(p)
        content = acc.PluginTagToContent(metadata.PLUGIN_NAME)
        info = metadata.parse_session_start_info_plugin_data(content[metadata.SESSION_START_INFO_TAG])
        mine = df[df["point"] == p.name]
        assert info.hparams["gamma"].number_value == mine["gamma"].iloc[0]
        assert info.hparams["lr"].number_value == pytest.approx(mine["lr"].iloc[0])
        assert info.hparams["variant"].string_value == "Triplet-SoNNET"
        assert scal["hparam/nmcc"][0][1] == pytest.approx(mine["nmcc"].mean(), rel=1e-6)
        assert scal["hparam/nested_nmcc"][0][1] == pytest.approx(nested, rel=1e-6)
        # and every point's folds have their curves, under the point's run directory
        curves = pd.read_csv(r["out"] / "points" / p.name / "curves.csv", dtype={"session": str})
        assert_events_equal_curves(r["out"] / "points" / p.name, curves)


@pytest.mark.slow
def test_train_deploy_writes_its_curves(cache, tmp_path):
    from sonnet_jax.train.runners import run_deploy

    run, exe = resolve("tiny", "couplet-sonnet", SETS)
    run_deploy(cache, run, tmp_path / "dep", exe, quiet=True)
    curves = pd.read_csv(tmp_path / "dep" / "curves.csv", dtype={"session": str})
    assert_events_equal_curves(tmp_path / "dep", curves)


def test_without_the_writer_the_run_says_once_how_to_get_curves(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(TB, "available", lambda: False)
    monkeypatch.setattr(TB, "_hinted", False)
    for _ in range(3):
        ev = TB.RunEvents({0: tmp_path}, quiet=False)
        ev.restart([{"session": "01", "epoch": 0, "train_loss": 1.0}])
        ev.test_metrics([{"session": "01", "nmcc": 0.5}], ["nmcc"])
    err = capsys.readouterr().err.splitlines()
    assert err == [TB.INSTALL_HINT] and "sonnet-jax[tensorboard]" in err[0] and len(err[0]) < 120
    assert not (tmp_path / TB.TB_DIR).exists()


def test_events_are_on_disk_after_each_call_and_nan_is_left_out(tmp_path):
    """Each append is readable at once (the file is closed after every epoch's rows); a missing or
    NaN value (a curves row without a learning rate) writes no scalar."""
    ev = TB.RunEvents({0: tmp_path})
    ev.restart([{"session": "02", "epoch": 0, "train_loss": 0.7, "val_loss": 0.6, "lr": math.nan}])
    scal, _ = read_run(tmp_path / TB.TB_DIR / "fold-02")
    assert scal == {"loss/train": [(0, pytest.approx(0.7))], "loss/validation": [(0, pytest.approx(0.6))]}
    ev.append([{"session": "02", "epoch": 1, "train_loss": 0.5}])
    scal, _ = read_run(tmp_path / TB.TB_DIR / "fold-02")
    assert [s for s, _ in scal["loss/train"]] == [0, 1]
