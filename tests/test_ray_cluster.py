"""One LOSO run across a Ray cluster (sonnet_jax/sweep/ray_loso.py) on a 2-node cluster simulated on
this machine (ray.cluster_utils.Cluster, 1 CPU a node): the same predictions and report as a local
run with the same fold chunk, a node removed mid-run, a killed driver resuming from finished tasks.
On nodes that declare CPUs and memory (2 CPUs, 4 GiB each): `sonnet-jax loso --backend ray --address`
places the tasks by memory, each runs its threads on the CPUs it was given, and says so in its record."""

from __future__ import annotations

import functools
import json
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from tests.hooks import hold_chunk, record_chunk

pytestmark = [pytest.mark.ray, pytest.mark.slow]
WAIT = 240  # seconds any one wait may take (a loaded box starts Ray workers slowly)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    from sonnet_jax.data.windows import build_windows
    from tests.conftest import make_sessions

    root = tmp_path_factory.mktemp("raydata")
    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


@pytest.fixture(scope="module")
def run_exe():
    from sonnet_jax.presets import resolve

    return resolve("tiny", "triplet-tcn", {"data.fps": 5.0, "exec.fold_chunk": 2, "train.max_epochs": 2})


@pytest.fixture(scope="module")
def local(cache, run_exe, tmp_path_factory):
    from sonnet_jax.train.runners import run_loso

    out = tmp_path_factory.mktemp("local") / "run"
    run_loso(cache, *run_exe[:1], out, run_exe[1], quiet=True)
    return out


@pytest.fixture
def cluster():
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    worker = c.add_node(num_cpus=1)
    c.wait_for_nodes()
    ray.init(address=c.address, logging_level="ERROR", log_to_driver=False)
    try:
        yield c, worker
    finally:
        ray.shutdown()
        c.shutdown()


def _same_run(a: Path, b: Path) -> None:
    ca, cb = json.loads((a / "config.json").read_text()), json.loads((b / "config.json").read_text())
    assert ca["run_key"] == cb["run_key"]
    pa, pb = pd.read_csv(a / "predictions.csv"), pd.read_csv(b / "predictions.csv")
    pd.testing.assert_frame_equal(pa.drop(columns="probability"), pb.drop(columns="probability"))
    assert (pa.probability - pb.probability).abs().max() < 1e-5
    fa, fb = pd.read_csv(a / "per_fold.csv"), pd.read_csv(b / "per_fold.csv")
    assert list(fa.best_epoch) == list(fb.best_epoch) and list(fa.session) == list(fb.session)


def test_node_removed_mid_run_is_retried_and_matches_local(cache, run_exe, local, cluster, tmp_path):
    from sonnet_jax.sweep.ray_loso import run_loso_ray

    c, worker = cluster
    run, exe = run_exe
    marks = tmp_path / "marks"
    marks.mkdir()
    out, box = tmp_path / "ray", {}

    def drive():
        try:
            hook = functools.partial(hold_chunk, str(marks))
            box["summary"] = run_loso_ray(cache, run, out, exe, quiet=True, hook=hook)
        except Exception as e:  # noqa: BLE001
            box["error"] = e

    th = threading.Thread(target=drive)
    th.start()
    t0 = time.time()
    while len(list(marks.glob("start-*"))) < 2 and time.time() - t0 < WAIT and th.is_alive():  # a chunk a node
        time.sleep(0.2)
    assert "error" not in box, box
    starts = {p.name: p.read_text() for p in marks.glob("start-*")}
    assert len(starts) == 2 and len(set(starts.values())) == 2, starts
    on_worker = next(n for n, node in starts.items() if node == worker.node_id)
    c.remove_node(worker, allow_graceful=False)  # the node dies with its task
    (marks / "go").write_text("")  # the tasks go on (hold_chunk waits at most WAIT)
    th.join(timeout=WAIT)
    assert not th.is_alive() and "error" not in box, box
    chunk = on_worker.rsplit("-", 1)[0]
    assert len(list(marks.glob(f"{chunk}-*"))) == 2  # the lost task ran again, on the other node
    _same_run(out, local)
    assert (out / "summary.json").exists() and not (out / "state").exists()


def test_killed_driver_resumes_from_finished_tasks(cache, run_exe, local, cluster, tmp_path, monkeypatch):
    from sonnet_jax.sweep import ray_loso
    from sonnet_jax.train.rundir import RunDir

    run, exe = run_exe
    marks = tmp_path / "marks"
    marks.mkdir()
    out = tmp_path / "ray"
    real_save, saved = RunDir.save_fold, []

    def save_then_die(self, res):  # the driver dies once the first finished fold is saved
        real_save(self, res)
        saved.append(res.plan.fold_id)
        raise KeyboardInterrupt("driver killed")

    monkeypatch.setattr(RunDir, "save_fold", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        ray_loso.run_loso_ray(cache, run, out, exe, quiet=True, hook=functools.partial(record_chunk, str(marks)))
    monkeypatch.setattr(RunDir, "save_fold", real_save)
    assert not (out / "summary.json").exists()
    first = [int(f) for p in marks.glob("ran-*") for f in p.name.split("-")[1:-1]]
    assert len(saved) == 1 and set(saved) <= set(first)
    for p in marks.glob("ran-*"):
        p.unlink()
    ray_loso.run_loso_ray(cache, run, out, exe, quiet=True, hook=functools.partial(record_chunk, str(marks)))
    again = sorted(int(f) for p in marks.glob("ran-*") for f in p.name.split("-")[1:-1])
    assert again == sorted({0, 1, 2} - set(saved))  # only the folds not saved ran again
    _same_run(out, local)


def test_sweep_on_cluster_matches_local(cache, cluster, tmp_path):
    """A batched lr grid of a neural model as (grid points, fold chunk) tasks: the same results table."""
    from sonnet_jax import sweep as S

    raw = {
        "name": "c",
        "preset": "tiny",
        "data": {"source": str(cache), "fps": 5.0},
        "grid": {"model": ["triplet-tcn"], "lr": [1e-3, 3e-3]},
        "options": {"exec.fold_chunk": 2, "train.max_epochs": 2},
    }
    local = S.run_sweep(S.sweep_from_dict(raw), tmp_path / "local", quiet=True)
    res = S.run_sweep(S.sweep_from_dict(raw), tmp_path / "ray", backend="ray", quiet=True)
    assert not res["failed"] and sorted(res["ran"]) == sorted(local["ran"]) and len(res["ran"]) == 2
    a, b = S.read_results(tmp_path / "ray"), S.read_results(tmp_path / "local")
    num = [c for c in a.columns if a[c].dtype.kind == "f"]
    pd.testing.assert_frame_equal(a.drop(columns=num), b.drop(columns=num))
    assert (a[num] - b[num]).abs().max().max() < 1e-5
    for p in local["points"]:  # both points in every task: the batched grid's own job, as locally
        assert json.loads((S.point_dir(tmp_path / "ray", p) / "timings.json").read_text())["grid_batched_points"] == 2
        _same_run(S.point_dir(tmp_path / "ray", p), S.point_dir(tmp_path / "local", p))


@pytest.fixture
def sized_cluster():
    """Two nodes of 2 CPUs and 4 GiB each; the test connects through --address (no ray.init here)."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    node = {"num_cpus": 2, "memory": 4 * 2**30, "object_store_memory": 100 * 2**20}
    c = Cluster(initialize_head=True, head_node_args=node)
    c.add_node(**node)
    c.wait_for_nodes()
    try:
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()


def test_cli_on_sized_nodes_places_tasks_by_memory_with_threads_equal_to_cpus(cache, sized_cluster, tmp_path):
    """3 GiB tasks on 4 GiB nodes: one task a node at a time, so it gets both CPUs (derived), and its
    XLA and OpenMP threads are 2; the predictions are the local run's (same fold chunk)."""
    from sonnet_jax.cli import main
    from sonnet_jax.ops import native
    from sonnet_jax.sweep.ray_loso import TASKS_DIR, read_task_records
    from sonnet_jax.train.runners import run_loso
    from tests.conftest import tiny_run

    sets = {"exec.fold_chunk": 1, "train.max_epochs": 2, "exec.task_memory_gib": 3}
    run, exe = tiny_run("triplet-tcn", **sets)
    run_loso(cache, run, tmp_path / "local", exe, quiet=True)
    argv = ["loso", "--model", "triplet-tcn", "--preset", "tiny", "--cache", str(cache), "--out", str(tmp_path / "ray")]
    argv += ["--set", "data.fps=5"] + [x for k, v in sets.items() for x in ("--set", f"{k}={v}")]
    assert main(argv + ["--backend", "ray", "--address", sized_cluster.address, "--quiet"]) == 0
    _same_run(tmp_path / "ray", tmp_path / "local")
    recs = read_task_records(tmp_path / "ray" / TASKS_DIR)
    folds = sorted(f for r in recs for f in r["folds"])
    assert len(folds) == len(set(folds)) == len(pd.read_csv(tmp_path / "local" / "per_fold.csv")) == len(recs) >= 3
    nodes = {n.node_id for n in [sized_cluster.head_node, *sized_cluster.worker_nodes]}
    for r in recs:
        assert r["node_id"] in nodes and r["requested"] == {"num_cpus": 2, "memory": 3 * 2**30}
        assert r["cpus_given"] == 2 and r["cpus_assigned"]["CPU"] == 2
        assert r["xla_threads"] == r["cpus_given"]
        if native.available():
            assert r["conv_threads"] == r["cpus_given"]
        assert r["peak_rss_bytes"] > 50 * 2**20 and r["seconds"] > 0
    for node in nodes:  # 4 GiB holds one 3 GiB task: a node never runs two at once
        spans = sorted((r["started_unix"], r["finished_unix"]) for r in recs if r["node_id"] == node)
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), spans
