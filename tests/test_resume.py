"""Resume under another ExecConfig, the checkpoint interval, a damaged resume state, a real SIGKILL.

A killed run resumes to the result of an uninterrupted run whatever strategy and fold chunk the
resume runs under: the resume state is kept per task and re-laid into the new slots. Each case
is compared fold by fold with the uninterrupted run (stopping epochs exactly, weights to float
tolerance where the float order differs)."""

import copy
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest

from sonnet_jax.data.cache import load_windows
from sonnet_jax.data.windows import build_windows
from sonnet_jax.presets import resolve
from sonnet_jax.spec import FeatureSpec
from sonnet_jax.train import rundir as R
from sonnet_jax.train.engine import Engine
from sonnet_jax.train.folds import plan_folds
from sonnet_jax.train.scheduler import Progress, train_folds
from tests.conftest import make_sessions
from tests.toy_model import Toy

N_SESSIONS = 7
_REFS: dict = {}


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume") / "sessions"
    make_sessions(root, n_sessions=N_SESSIONS, minutes=0.4, no_speaking=())
    cache = build_windows(root, root.parent / "cache", fps=5.0)
    return load_windows(cache, FeatureSpec.from_drop(("speaking",), fps=5.0))


_ENGINES: dict = {}


def _engine(w, spec, strategy="vmap", **sets):
    """One engine per ExecConfig for the module: its compiled programs are reused (an engine holds no
    training state)."""
    every = sets.pop("exec.checkpoint_every", None)
    key = (id(w), strategy, tuple(sorted(sets.items())))
    if key not in _ENGINES:
        _ENGINES[key] = _new_engine(w, spec, strategy, **sets)
    if every is None:
        return _ENGINES[key]
    eng = copy.copy(_ENGINES[key])  # checkpoint_every changes no program: the compiled ones are shared
    eng.exe = dataclasses.replace(eng.exe, checkpoint_every=every)
    return eng


def _new_engine(w, spec, strategy="vmap", **sets):
    run, exe = resolve(
        "tiny",
        "triplet-sonnet",
        {"exec.strategy": strategy, "train.max_epochs": 4, "train.patience": 2, "train.batch_size": 8, **sets},
    )
    return Engine(Toy, run, spec, np.asarray(w.x), w.bite, w.label, exe=exe, scale=True)


def _reference(w, spec, plans, strategy, n_slots):
    """The uninterrupted run (computed once per module and ExecConfig)."""
    key = (strategy, n_slots)
    if key not in _REFS:
        _REFS[key] = train_folds(_engine(w, spec, strategy), plans, n_slots=n_slots)
    return _REFS[key]


def _same(res, ref, rtol=1e-5, atol=1e-6):
    assert [r.plan.fold_id for r in res] == [r.plan.fold_id for r in ref]
    for a, b in zip(res, ref):
        assert (a.best_epoch, a.epochs_run) == (b.best_epoch, b.epochs_run), a.plan.test_session
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            np.testing.assert_allclose(la, lb, rtol=rtol, atol=atol, err_msg=a.plan.test_session)
        np.testing.assert_allclose(a.best_val_loss, b.best_val_loss, rtol=rtol)


def _kill_after(rd, n):
    saves = {"n": 0}

    def save_then_die(state):
        rd.save_state(state)
        saves["n"] += 1
        if saves["n"] == n:
            raise Killed

    return save_then_die


@pytest.mark.slow
@pytest.mark.parametrize(
    "first,second,kill_at",
    [
        (("vmap", 4), ("sequential", 1), 3),  # 4 started tasks into one slot: 3 parked
        (("sequential", 1), ("vmap", 4), 6),  # fold 0 done, fold 1 mid-way
        (("vmap", 4), ("vmap", 8), 3),  # a raised chunk (7 folds: 7 slots)
        (("vmap", 8), ("vmap", 2), 2),  # a lowered chunk: 7 started tasks, 2 slots
    ],
    ids=["vmap-to-sequential", "sequential-to-vmap", "chunk4-to-8", "chunk8-to-2"],
)
def test_killed_run_resumes_under_another_strategy_or_chunk(windows, tmp_path, first, second, kill_at):
    w, spec = windows
    plans = plan_folds(w.session, seed=0)
    assert len(plans) == N_SESSIONS
    ref_first, ref_first_curves = _reference(w, spec, plans, *first)
    ref_second, _ = _reference(w, spec, plans, *second)
    # the folds differ from each other (a run that trains every fold as fold 0 fails the comparison)
    k0 = [np.asarray(r.variables["params"]["w"]) for r in ref_second]
    assert not any(np.allclose(k0[0], k) for k in k0[1:])

    rd = R.RunDir(tmp_path / "run")
    rd.path.mkdir()
    with pytest.raises(Killed):
        train_folds(
            _engine(w, spec, first[0]),
            plans,
            n_slots=first[1],
            progress=Progress(on_fold_done=rd.save_fold, save_state=_kill_after(rd, kill_at)),
        )
    state, done = rd.load_state(), rd.load_done(plans)
    started = [t for t in state["slots"] if t is not None and tuple(t) not in done]
    assert started and (state["pending"] or len(started) > second[1]), "the kill must leave tasks to re-lay"
    stats = {}
    res, curves = train_folds(
        _engine(w, spec, second[0]),
        plans,
        n_slots=second[1],
        resume=state,
        done=done,
        progress=Progress(on_fold_done=rd.save_fold, save_state=rd.save_state),
        stats=stats,
    )
    assert stats["slots"] == min(second[1], len(plans) - len(done))  # the new chunk, not the saved one
    same_order = first[0] == second[0] == "sequential"
    tol = {} if same_order else {"rtol": 1e-4, "atol": 1e-5}
    _same(res, ref_second, **tol)
    _same(res, ref_first, **({"rtol": 1e-4, "atol": 1e-5}))
    key = lambda c: (c["fold_id"], c["epoch"])  # noqa: E731
    assert [key(c) for c in curves] == sorted(map(key, ref_first_curves))


@pytest.mark.slow
def test_same_exec_resume_is_byte_equal(windows, tmp_path):
    """Resumed under the ExecConfig it was saved under, a run keeps its slot layout: the weights are
    byte-identical to the uninterrupted run's."""
    w, spec = windows
    plans = plan_folds(w.session, seed=0)
    ref, _ = _reference(w, spec, plans, "vmap", 4)
    rd = R.RunDir(tmp_path / "run")
    rd.path.mkdir()
    with pytest.raises(Killed):
        train_folds(
            _engine(w, spec),
            plans,
            n_slots=4,
            progress=Progress(on_fold_done=rd.save_fold, save_state=_kill_after(rd, 5)),
        )
    res, _ = train_folds(_engine(w, spec), plans, n_slots=4, resume=rd.load_state(), done=rd.load_done(plans))
    for a, b in zip(res, ref):
        assert (a.best_epoch, a.epochs_run) == (b.best_epoch, b.epochs_run)
        for la, lb in zip(jax.tree_util.tree_leaves(a.variables), jax.tree_util.tree_leaves(b.variables)):
            assert np.asarray(la).tobytes() == np.asarray(lb).tobytes()


@pytest.mark.slow
def test_sequential_engine_refuses_more_than_one_slot(windows):
    """The un-vmapped step runs slot 0 only: the scheduler refuses to hand it more slots."""
    from sonnet_jax.train.scheduler import SlotRun

    w, spec = windows
    plans = plan_folds(w.session, seed=0)[:3]
    run = SlotRun(_engine(w, spec, "sequential"), plans, None)
    run.start([(0, p.fold_id) for p in plans], 3)
    with pytest.raises(RuntimeError, match="sequential runs one slot"):
        run.epoch_inputs()


def _count_saves(monkeypatch):
    """Completed resume-state writes, observed at RunDir's pointer write (after the rename)."""
    n = {"saves": 0}

    def hook(where):
        if where == "pointer":
            n["saves"] += 1

    monkeypatch.setattr(R, "FAULT_HOOK", hook)
    return n


@pytest.mark.slow
@pytest.mark.parametrize("every", [0, 1, 3])
def test_checkpoint_every_saves_every_n_epochs_and_at_the_end(windows, tmp_path, monkeypatch, every):
    w, spec = windows
    plans = plan_folds(w.session, seed=0)[:5]
    rd = R.RunDir(tmp_path / "run")
    rd.path.mkdir()
    n = _count_saves(monkeypatch)
    epochs, written = [], []

    def save(state):
        rd.save_state(state)
        written.append(len(epochs))

    train_folds(
        _engine(w, spec, **{"exec.checkpoint_every": every}),
        plans,
        n_slots=2,
        progress=Progress(on_epoch=epochs.append, save_state=save),
    )
    E = len(epochs)
    assert E > 6
    want = [] if every == 0 else sorted({e for e in range(every, E + 1, every)} | {E})
    assert written == want and n["saves"] == len(want)
    if every:  # the state names count the saves too
        assert json.loads((rd.state / "LATEST.json").read_text())["name"] == f"s-{len(want) - 1:06d}"


@pytest.mark.slow
def test_resume_from_a_save_up_to_n_minus_1_epochs_old(windows, tmp_path):
    """checkpoint_every=3, killed two epochs after the last save (and after folds finished and
    slots refilled since it): the resume recomputes those epochs to the uninterrupted result."""
    w, spec = windows
    plans = plan_folds(w.session, seed=0)
    eng = lambda: _engine(w, spec, **{"exec.checkpoint_every": 3})  # noqa: E731
    ref, _ = train_folds(eng(), plans, n_slots=4)
    rd = R.RunDir(tmp_path / "run")
    rd.path.mkdir()
    seen = {"epochs": 0, "saved_at": []}

    def on_epoch(info):
        seen["epochs"] += 1
        if seen["epochs"] == 8:  # saves happened after epochs 3 and 6
            raise Killed

    def save(state):
        rd.save_state(state)
        seen["saved_at"].append(seen["epochs"])

    with pytest.raises(Killed):
        train_folds(eng(), plans, n_slots=4, progress=Progress(on_epoch, rd.save_fold, save))
    assert seen["saved_at"] == [3, 6]
    res, _ = train_folds(eng(), plans, n_slots=4, resume=rd.load_state(), done=rd.load_done(plans))
    _same(res, ref)


# ---------------------------------------------------------------------------------------------------
# real runs: a damaged state, a SIGKILL at a random moment, a lowered chunk
# ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume-cache") / "sessions"
    make_sessions(root, n_sessions=5, minutes=0.4, no_speaking=())
    return build_windows(root, root.parent / "cache", fps=2.5)


SETS = {"train.max_epochs": 3, "train.patience": 3, "train.batch_size": 8}


def _run(chunk):
    return resolve("tiny", "triplet-sonnet", {"exec.fold_chunk": chunk, **SETS})


@pytest.fixture(scope="module")
def reference(cache, tmp_path_factory):
    """The uninterrupted run at fold chunk 2."""
    from sonnet_jax.train import runners

    out = tmp_path_factory.mktemp("resume-ref") / "ref"
    run, exe = _run(2)
    runners.run_loso(cache, run, out, exe, quiet=True)
    return out


def _results(out):
    out = Path(out)
    return pd.read_csv(out / "per_fold.csv"), pd.read_csv(out / "predictions.csv")


def _assert_same_results(a, b, atol=0.0):
    (fa, pa), (fb, pb) = _results(a), _results(b)
    assert list(fa["session"]) == list(fb["session"])
    assert list(fa["best_epoch"]) == list(fb["best_epoch"]) and list(fa["epochs"]) == list(fb["epochs"])
    np.testing.assert_allclose(pa["probability"], pb["probability"], rtol=0, atol=atol)
    np.testing.assert_allclose(fa["val_loss"], fb["val_loss"], rtol=max(atol, 1e-7))


@pytest.mark.slow
def test_a_state_that_does_not_fit_the_model_is_set_aside(windows, tmp_path, capsys):
    """A resume state that reads back but whose rows do not fit the model (here: one array of the
    wrong shape, the rest missing) is reported in one line and set aside, never deleted."""
    from sonnet_jax.train.slots import check_resume

    w, spec = windows
    plans = plan_folds(w.session, seed=0)
    eng = _engine(w, spec)
    rd = R.RunDir(tmp_path / "run")
    state = rd.state
    (state / "s-000000").mkdir(parents=True)
    np.savez(state / "s-000000" / "arrays.npz", state_00000=np.zeros((1, 2)))
    book = {"slots": [[0, 0]], "book": {}, "pending": [], "curves": []}
    (state / "s-000000" / "book.json").write_text(json.dumps(book))
    (state / "LATEST.json").write_text(json.dumps({"name": "s-000000"}))
    assert rd.load_state(check=lambda s: check_resume(eng, plans, s)) is None
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "damaged resume state" in err[0] and "arrays" in err[0]
    (aside,) = (tmp_path / "run").glob("state.damaged-*")
    assert (aside / "s-000000" / "book.json").exists() and not state.exists()
    # a pointer to a missing state: set aside as well; no state at all: nothing to report
    state.mkdir()
    (state / "LATEST.json").write_text(json.dumps({"name": "s-000009"}))
    assert rd.load_state() is None and "names no complete state" in capsys.readouterr().err
    assert len(list((tmp_path / "run").glob("state.damaged-*"))) == 2
    assert rd.load_state() is None and capsys.readouterr().err == ""


@pytest.mark.slow
def test_damaged_resume_state_is_set_aside_and_the_run_completes(cache, reference, tmp_path, monkeypatch, capsys):
    """A truncated arrays.npz (BadZipFile on every rerun before): reported in one line naming the
    file, set aside whole, and the rerun completes to the uninterrupted run's results."""
    from sonnet_jax.train import runners

    run, exe = _run(2)
    real_save = R.RunDir.save_state
    n = {"saves": 0}

    def save_then_die(self, state):
        real_save(self, state)
        n["saves"] += 1
        if n["saves"] == 2:
            raise Killed

    monkeypatch.setattr(R.RunDir, "save_state", save_then_die)
    with pytest.raises(Killed):
        runners.run_loso(cache, run, tmp_path / "run", exe, quiet=True)
    monkeypatch.setattr(R.RunDir, "save_state", real_save)
    state = tmp_path / "run" / "state"
    name = json.loads((state / "LATEST.json").read_text())["name"]
    arrays = state / name / "arrays.npz"
    data = arrays.read_bytes()
    arrays.write_bytes(data[: len(data) // 2])  # truncated
    capsys.readouterr()
    runners.run_loso(cache, run, tmp_path / "run", exe, quiet=True)
    err = [ln for ln in capsys.readouterr().err.splitlines() if "damaged resume state" in ln]
    assert len(err) == 1 and f"{name}/arrays.npz: BadZipFile" in err[0]
    (aside,) = (tmp_path / "run").glob("state.damaged-*")
    assert str(aside) in err[0]
    assert (aside / name / "arrays.npz").read_bytes() == data[: len(data) // 2]  # kept, not deleted
    assert not state.exists()  # the completed run removed its own (fresh) state
    _assert_same_results(tmp_path / "run", reference)


@pytest.mark.slow
def test_sigkill_at_a_random_moment_resumes_with_a_lowered_chunk(cache, reference, tmp_path):
    """A real `loso` (fold chunk 4) SIGKILLed at a seeded random moment of its training, then resumed
    with fold chunk 2: the result is the uninterrupted chunk-2 run's, and timings.json reports 2."""
    from sonnet_jax.train import runners

    rng = np.random.default_rng(7)
    out = tmp_path / "run"
    sets = [f"{k}={v}" for k, v in {"exec.fold_chunk": 4, **SETS}.items()]
    cmd = [sys.executable, "-m", "sonnet_jax.cli", "loso", "--cache", str(cache), "--model", "triplet-sonnet"]
    cmd += ["--preset", "tiny", "--out", str(out)] + [a for s in sets for a in ("--set", s)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for = int(rng.integers(0, 2))  # the k-th save, then a random part of an epoch
        deadline = time.monotonic() + 300
        latest = out / "state" / "LATEST.json"
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                if int(json.loads(latest.read_text())["name"][2:]) >= wait_for:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.02)
        time.sleep(float(rng.uniform(0, 0.3)))
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(60) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert not (out / "summary.json").exists() and (out / "state" / "LATEST.json").exists()
    run, exe2 = _run(2)
    runners.run_loso(cache, run, out, exe2, quiet=True)
    assert json.loads((out / "timings.json").read_text())["fold_chunk"] == 2
    _assert_same_results(out, reference, atol=1e-4)


# every scaler mode with a real model: unscaled (identity, per column), per column, per (frame, column)
SCALER_MODES = {
    "unscaled": ("triplet-sonnet", {}),
    "column": ("triplet-tcn", {"train.scale": "minmax", "train.scaler_granularity": "column"}),
    "frame-column": ("triplet-tcn", {"train.scale": "minmax", "train.scaler_granularity": "frame-column"}),
}


@pytest.mark.slow
@pytest.mark.parametrize("mode", list(SCALER_MODES))
@pytest.mark.parametrize("kill_at,chunk", [(1, 2), (3, 3)], ids=["same-chunk", "idle-rows-new-chunk"])
def test_killed_run_resumes_in_every_scaler_mode(cache, tmp_path, monkeypatch, capsys, mode, kill_at, chunk):
    """A real model's `loso` (fold chunk 2) killed after a resume-state save resumes from that state in
    every scaler mode (no "damaged resume state", no state.damaged-* folder, the saved epochs not
    retrained) and ends with the uninterrupted run's results. Killed after the first save, it resumes
    with the same chunk; after the third (the first two folds done, the others not started), with
    chunk 3, whose slots start from identity rows."""
    from sonnet_jax.train import runners
    from sonnet_jax.train import scheduler as S

    model, sets = SCALER_MODES[mode]
    run, exe = resolve("tiny", model, {"exec.fold_chunk": 2, **SETS, **sets})
    runners.run_loso(cache, run, tmp_path / "ref", exe, quiet=True)
    real_save = R.RunDir.save_state
    n = {"saves": 0}

    def save_then_die(self, state):
        real_save(self, state)
        n["saves"] += 1
        if n["saves"] == kill_at:
            raise Killed

    monkeypatch.setattr(R.RunDir, "save_state", save_then_die)
    with pytest.raises(Killed):
        runners.run_loso(cache, run, tmp_path / "run", exe, quiet=True)
    monkeypatch.setattr(R.RunDir, "save_state", real_save)
    restored = []
    real_restore = S.SlotRun.restore
    monkeypatch.setattr(S.SlotRun, "restore", lambda self, *a: restored.append(1) or real_restore(self, *a))
    capsys.readouterr()
    exe2 = resolve("tiny", model, {"exec.fold_chunk": chunk, **SETS, **sets})[1]
    runners.run_loso(cache, run, tmp_path / "run", exe2, quiet=True)
    assert "damaged resume state" not in capsys.readouterr().err
    assert not list((tmp_path / "run").glob("state.damaged-*"))
    assert restored == [1]  # continued from the saved state, not retrained from the finished folds
    _assert_same_results(tmp_path / "run", tmp_path / "ref", atol=0.0 if chunk == 2 else 1e-4)


@pytest.mark.slow
def test_killed_grid_group_resumes_with_the_frame_column_scaler(cache, tmp_path, monkeypatch, capsys):
    """A sweep group's state (two learning rates of a per-(frame, column)-scaled TCN batched in one job)
    resumes from its saved state, not from the finished folds, to the uninterrupted group's results."""
    from sonnet_jax.train import runners
    from sonnet_jax.train import scheduler as S

    sets = {"exec.fold_chunk": 4, **SETS, "train.scale": "minmax", "train.scaler_granularity": "frame-column"}
    runs = [resolve("tiny", "triplet-tcn", {**sets, "train.lr": lr})[0] for lr in (3e-3, 1e-3)]
    exe = resolve("tiny", "triplet-tcn", sets)[1]

    def grid(root):
        outs = [tmp_path / root / f"p{i}" for i in range(2)]
        runners.run_loso_grid(cache, runs, outs, exe, state_dir=tmp_path / root / "group", quiet=True)
        return outs

    ref = grid("ref")
    real_save = R.RunDir.save_state

    def save_then_die(self, state):
        real_save(self, state)
        raise Killed

    monkeypatch.setattr(R.RunDir, "save_state", save_then_die)
    with pytest.raises(Killed):
        grid("run")
    monkeypatch.setattr(R.RunDir, "save_state", real_save)
    restored = []
    real_restore = S.SlotRun.restore
    monkeypatch.setattr(S.SlotRun, "restore", lambda self, *a: restored.append(1) or real_restore(self, *a))
    capsys.readouterr()
    outs = grid("run")
    assert "damaged resume state" not in capsys.readouterr().err
    assert not list((tmp_path / "run" / "group").glob("state.damaged-*")) and restored == [1]
    for a, b in zip(outs, ref):
        _assert_same_results(a, b)
