"""`sonnet-jax plan`: the projection's arithmetic with a given step time (no timing here), the ETA,
and the commands wiring a calibration into it without training anything."""

from __future__ import annotations

import math

import pytest

from sonnet_jax import plan as P
from sonnet_jax.train.progress import eta_seconds


def test_projection_by_hand():
    p = P.projection(2.0, 10, 29, 200, 10, 8, 3, val_time_s=1.0, compile_s=5.0)
    # per task: at least patience + 1 = 11 epochs, typically best (= patience) + patience + 1 = 21, at most 200
    assert (p["epochs_per_task_min"], p["epochs_per_task_typical"], p["epochs_per_task_max"]) == (11, 21, 200)
    assert (p["fold_epochs_min"], p["fold_epochs_typical"], p["fold_epochs_max"]) == (29 * 11, 29 * 21, 29 * 200)
    assert p["epoch_call_s"] == 21.0  # 10 steps x 2 s + 1 s validation
    assert (p["chunks"], p["waves"]) == (4, 2)  # ceil(29 / 8) chunks on 3 nodes
    assert p["seconds_typical"] == pytest.approx(5 + 29 * 21 / 8 * 21)
    assert p["ray_seconds_typical"] == pytest.approx(2 * (5 + 21 * 21))
    assert p["ray_seconds_max"] == pytest.approx(2 * (5 + 200 * 21))


def test_projection_grid_nodes_cap_and_best_epoch():
    one = P.projection(1.0, 4, 6, 5, 3, 6, 1)
    assert one["epochs_per_task_typical"] == 5  # 3 + 3 + 1 = 7, capped at 5 epochs
    assert one["seconds_max"] == pytest.approx(6 * 5 / 6 * 4)
    grid = P.projection(1.0, 4, 6, 5, 3, 6, 1, points=12)  # a 12-point grid: 12 x the fold-epochs
    assert grid["fold_epochs_max"] == 12 * one["fold_epochs_max"] and grid["chunks"] == 12
    assert grid["seconds_max"] == pytest.approx(12 * one["seconds_max"])
    many = P.projection(1.0, 4, 6, 5, 3, 6, 12, points=12)  # a node per chunk: one wave
    assert many["waves"] == 1 and many["ray_seconds_max"] == pytest.approx(one["ray_seconds_max"])
    early = P.projection(1.0, 4, 6, 50, 3, 6, 1, best_epoch=0)
    assert early["epochs_per_task_typical"] == early["epochs_per_task_min"] == 4
    assert P.projection(1.0, 4, 6, 50, 3, 100, 1)["fold_chunk"] == 6  # a chunk is at most every task


def test_projection_counts_what_lies_beyond_the_epochs():
    """Checkpoints each epoch call, a first use once per process, a cost per task, and re-compiles of
    the epoch (typical and at most) go into the seconds; locally once, on Ray once per task."""
    base = P.projection(1.0, 4, 6, 5, 3, 2, 1)
    p = P.projection(
        1.0,
        4,
        6,
        5,
        3,
        2,
        1,
        save_time_s=0.5,
        setup_s=7.0,
        task_s=0.25,
        recompiles_typical=1,
        recompiles_max=3,
        compile_s=2.0,
    )
    assert p["epoch_call_s"] == base["epoch_call_s"] + 0.5
    # 6 tasks x 4 epochs (min: patience + 1) or 5 (typical and max: the cap) over 2 slots: 12 or 15 epoch
    # calls of 4.5 s; + 6 x 0.25 s; + 7 s + 2 s once; + the re-compiles of 2 s
    assert p["seconds_min"] == pytest.approx(7 + 2 + 12 * 4.5 + 6 * 0.25)
    assert p["seconds_typical"] == pytest.approx(7 + 2 + 15 * 4.5 + 6 * 0.25 + 1 * 2.0)
    assert p["seconds_max"] == pytest.approx(7 + 2 + 15 * 4.5 + 6 * 0.25 + 3 * 2.0)
    assert p["ray_seconds_min"] == pytest.approx(3 * (7 + 2 + 4 * 4.5 + 2 * 0.25))  # 3 chunks in 3 waves
    with pytest.raises(ValueError, match="recompiles"):
        P.projection(1.0, 4, 6, 5, 3, 2, 1, recompiles_typical=2, recompiles_max=1)


@pytest.mark.parametrize(
    "kw",
    [
        {"step_time_s": -1.0},
        {"step_time_s": math.nan},
        {"folds": 0},
        {"fold_chunk": 0},
        {"nodes": 0},
        {"points": 1.5},
        {"task_s": -1.0},
        {"setup_s": math.inf},
    ],
)
def test_projection_refuses_bad_input(kw):
    args = {"step_time_s": 1.0, "steps_per_epoch": 3, "folds": 4, "epoch_cap": 5, "patience": 2, "fold_chunk": 2}
    with pytest.raises(ValueError, match=next(iter(kw))):
        P.projection(**{**args, **kw})


def test_eta_bounds():
    book = {"0-0": {"epoch": 3, "bad": 1}, "0-1": {"epoch": 9, "bad": 0}}
    lo, hi = eta_seconds(book, pending=2, n_slots=2, patience=4, epoch_cap=10, epoch_call_s=6.0)
    # live: min(4 - 1, 10 - 3) + min(4 - 0, 10 - 9) = 3 + 1; pending: 2 x (4 + 1); over 2 slots, 6 s a call
    assert lo == pytest.approx((3 + 1 + 10) / 2 * 6.0)
    assert hi == pytest.approx((7 + 1 + 2 * 10) / 2 * 6.0)
    assert P.human(30) == "30 s" and P.human(7200) == "2.0 h" and P.human(3 * 86400) == "3.0 d"


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from sonnet_jax.data.windows import build_windows
    from tests.conftest import make_sessions

    root = tmp_path_factory.mktemp("plandata")
    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


@pytest.mark.slow
def test_plan_wires_calibration_into_projection(tiny_cache, monkeypatch):
    """plan_run calibrates at the run's own chunk and shapes and hands the measured step to projection."""
    from sonnet_jax.presets import resolve

    seen = {}

    def fake_calibrate(engine, plans, n_slots, *, steps=3, reps=2, rehearse=False):
        seen.update(n_slots=n_slots, steps=steps, batch=engine.tcfg.batch_size, folds=len(plans), rehearse=rehearse)
        cal = {"step_time_s": 0.5, "val_time_s": 0.25, "compile_s": 2.0, "calibration_steps": steps, "fold_chunk": 2}
        return {**cal, "save_s": 0.125, "setup_s": 3.0, "task_s": 0.75, "rehearsed_tasks": 4}

    monkeypatch.setattr(P, "calibrate", fake_calibrate)
    run, exe = resolve("tiny", "triplet-tcn", {"data.fps": 5.0, "exec.fold_chunk": 2})
    p = P.plan_run(tiny_cache, run, exe, nodes=2, steps=2)
    assert seen == {"n_slots": 2, "steps": 2, "batch": 16, "folds": p["folds"], "rehearse": True} and p["folds"] >= 2
    # every distinct steps-per-epoch of the folds typically; x the chunk and its half (compaction) at most
    n_steps = len({math.ceil(n / 16) for n in p["train_windows"]})
    assert (p["recompiles_typical"], p["recompiles_max"]) == (n_steps - 1, 2 * n_steps - 1)
    want = P.projection(
        0.5,
        p["steps_per_epoch"],
        p["folds"],
        3,
        2,
        2,
        2,
        val_time_s=0.25,
        compile_s=2.0,
        save_time_s=0.125,  # a resume checkpoint every epoch (exec.checkpoint_every = 1)
        setup_s=3.0,
        task_s=0.75,
        recompiles_typical=n_steps - 1,
        recompiles_max=2 * n_steps - 1,
    )
    assert {k: p[k] for k in want} == want
    assert "2 Ray nodes" in P.format_plan(p)


@pytest.mark.slow
def test_plan_command_and_loso_dry_run_train_nothing(tiny_cache, tmp_path, capsys):
    from sonnet_jax.cli import main

    run_dir = tmp_path / "run"
    args = ["loso", "--cache", str(tiny_cache), "--model", "triplet-tcn", "--preset", "tiny", "--out", str(run_dir)]
    assert main([*args, "--dry-run", "--steps", "1", "--nodes", "3"]) == 0
    out = capsys.readouterr().out
    assert "fold-epochs: at most 9 (3 tasks x epoch cap 3)" in out and "3 Ray nodes" in out  # 3 folds have speaking
    assert "step time here" in out
    assert not run_dir.exists()  # nothing trained, nothing written
    assert main(["plan", "--cache", str(tiny_cache), "--model", "svm", "--preset", "tiny"]) == 0
    assert "no training epochs" in capsys.readouterr().out


@pytest.mark.slow
def test_real_calibration_is_finite(tiny_cache):
    """The calibration runs the engine's own compiled epoch (a few steps) and times it."""
    from sonnet_jax.presets import resolve
    from sonnet_jax.train.runners import fold_plans, load_run_data, make_engine

    run, exe = resolve("tiny", "triplet-tcn", {"data.fps": 5.0})
    windows, spec = load_run_data(tiny_cache, run)
    engine = make_engine(run, exe, spec, windows)
    c = P.calibrate(engine, fold_plans(windows, run), 2, steps=2, reps=1)
    assert c["fold_chunk"] == 2 and c["loss_finite"] and c["step_time_s"] > 0 and c["val_time_s"] > 0
    assert ("epoch" in {k[0] for k in engine._cache}) and c["compile_s"] > 0


def test_paper_scale_table_and_grid():
    """The benchmark table reads the grid from sweeps/gamma_lr.toml and puts sonnet-jax beside Keras."""
    from benchmarks.paper_scale import grid_points, paper_scale_section, paper_steps_per_epoch

    assert grid_points() == (12, "gamma 4 x lr 3")
    assert paper_steps_per_epoch(128, 0.2) == 54  # (8834 x 28 / 29) x 0.8 = 6823 windows
    row = {"s_per_fold_epoch": 0.0, "hours_loso_typical": 1.0, "hours_loso_max": 9.0, "hours_grid_typical": 12.0}
    rows = [
        {**row, "model": "triplet-sonnet", "framework": "sonnet-jax", "s_per_step": 2.0},
        {**row, "model": "triplet-sonnet", "framework": "keras", "s_per_step": 5.0},
    ]
    ps = {"rows": rows, "skipped": [{"label": "couplet-tcn keras", "why": "time budget spent"}], "folds": 29}
    text = "\n".join(paper_scale_section({"paper_scale": {**ps, "grid": "gamma 4 x lr 3", "grid_points": 12}}))
    assert "## Paper scale on this machine" in text and "| 2.50x |" in text
    assert "skipped couplet-tcn keras: time budget spent" in text


@pytest.mark.slow
def test_sweep_dry_run_plans_each_group_and_trains_nothing(tiny_cache, tmp_path, monkeypatch):
    from sonnet_jax import sweep as S

    steps = []
    real = P.calibrate
    monkeypatch.setattr(P, "calibrate", lambda *a, **k: steps.append(k["steps"]) or real(*a, **k))
    raw = {
        "name": "dry",
        "preset": "tiny",
        "data": {"source": str(tiny_cache), "fps": 5.0},
        "grid": {"model": ["svm", "triplet-tcn"], "lr": [1e-3, 3e-3]},
    }
    r = S.run_sweep(S.sweep_from_dict(raw), tmp_path / "sw", quiet=True, dry_run=True, nodes=2, plan_steps=1)
    by = {p["model"]: p for p in r["plan"]}
    assert set(by) == {"svm", "triplet-tcn"} and not by["svm"]["neural"]
    assert by["triplet-tcn"]["points"] == 2 and by["triplet-tcn"]["tasks"] == 2 * by["triplet-tcn"]["folds"]
    assert steps == [1]  # one calibration for the batched group of two lr points
    assert not any((tmp_path / "sw" / "points").rglob("summary.json"))  # nothing trained


@pytest.mark.slow
def test_projection_agrees_with_a_real_run(tiny_cache):
    """`plan` in one process, the `loso` it plans in another (each pays its own first compiles, as a
    user's commands do): the run's training and evaluation seconds are within a factor of 2 of the
    projection (tiny preset, fold chunk 1: every fold runs the epoch cap, so the fold-epochs are exact
    and only the time per fold-epoch and what lies beyond it are projected). Without the first use, the
    per-task costs and the checkpoints the projection was 3-5x below the run here."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parents[1]
    # no shared persistent compilation cache: each process compiles, as a user's commands do
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"} | {"PYTHONPATH": str(root)}
    sets = {"data.fps": 5.0, "exec.fold_chunk": 1}
    code = (
        "import json, sys; from sonnet_jax.presets import resolve; from sonnet_jax.plan import plan_run; "
        f"run, exe = resolve('tiny', 'triplet-tcn', {sets!r}); p = plan_run(sys.argv[1], run, exe); "
        "print(json.dumps({k: p[k] for k in ('seconds_min', 'seconds_max', 'fold_epochs_typical')}))"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tiny_cache)], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]
    plan = json.loads(out.stdout.strip().splitlines()[-1])
    run_dir = Path(tiny_cache).parent / "planned-run"
    cmd = [sys.executable, "-m", "sonnet_jax.cli", "loso", "--cache", str(tiny_cache), "--model", "triplet-tcn"]
    cmd += ["--preset", "tiny", "--out", str(run_dir), "--quiet"] + [
        x for k, v in sets.items() for x in ("--set", f"{k}={v}")
    ]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    t = json.loads((run_dir / "timings.json").read_text())
    assert t["fold_epochs"] == plan["fold_epochs_typical"]
    real = t["train_seconds"] + t["evaluate_seconds"]
    assert plan["seconds_min"] / 2 <= real <= plan["seconds_max"] * 2, (real, plan)


def test_node_projection_by_hand():
    """Tasks sized to the nodes: 6 chunks on 2 nodes of 2 tasks each are 2 waves; a task of 1 CPU
    against the 2 measured here takes twice the epoch."""
    proj = {"chunks": 6, "epoch_call_s": 3.0, "epochs_per_task_min": 3, "epochs_per_task_typical": 5}
    proj["epochs_per_task_max"] = 10
    sizing = {"cpus_per_task": 1, "memory": 2**30, "tasks_per_node": [2, 2], "capped": False}
    p = P.node_projection(proj, sizing, 2, 4.0, 2)
    assert (p["node_waves"], p["node_tasks_per_node"], p["node_speed_factor"]) == (2, 2, 2.0)
    assert p["node_seconds_typical"] == 2 * (4.0 + 5 * 3.0 * 2.0) and p["node_seconds_max"] == 2 * (4.0 + 60.0)


@pytest.mark.slow
def test_plan_with_node_resources_prints_tasks_per_node(tiny_cache, capsys):
    from sonnet_jax.cli import main

    args = ["plan", "--cache", str(tiny_cache), "--model", "triplet-tcn", "--preset", "tiny", "--steps", "1"]
    args += ["--set", "exec.task_memory_gib=1.2", "--nodes", "2", "--node-cpus", "4", "--node-memory-gib", "3"]
    assert main(args) == 0
    out = capsys.readouterr().out
    # 3 GiB holds two 1.2 GiB tasks: each gets half of the 4 CPUs
    assert "2 nodes of 4 CPUs and 3 GiB: a task needs 1.2 GiB and asks for 1.2 GiB and 2 CPUs" in out
    assert "2 tasks per node at once" in out
    assert main(args[:-2]) == 2  # CPUs without memory
    assert "--node-memory-gib" in capsys.readouterr().err


def test_paper_scale_table_names_ray_tasks_per_node():
    """A paper Triplet-SoNNET fold fits one task per 16-core 16 GB node (with remat), with all 16 CPUs;
    a Couplet-SoNNET fold (two branches' blocks) two of 8; the table prints it."""
    from benchmarks.paper_scale import node_fit, paper_scale_section

    t, c = node_fit("triplet-sonnet"), node_fit("couplet-sonnet")
    assert (t["tasks_per_node"], t["cpus"], t["remat"]) == (1, 16, "full") and t["task_gib"] <= 15
    assert (c["tasks_per_node"], c["cpus"]) == (2, 8) and node_fit("triplet-tcn") is None
    row = {"s_per_fold_epoch": 0.0, "hours_loso_typical": 1.0, "hours_loso_max": 9.0, "hours_grid_typical": 12.0}
    rows = [{**row, "model": "triplet-sonnet", "framework": "sonnet-jax", "s_per_step": 2.0, "node_fit": t}]
    ps = {"rows": rows, "skipped": [], "folds": 29, "grid": "gamma 4 x lr 3", "grid_points": 12}
    assert f"| 1 x 16 CPUs ({t['task_gib']:.1f} GiB, remat full) |" in "\n".join(
        paper_scale_section({"paper_scale": ps})
    )
