"""Hooks the tests hand to code that runs in other processes (importable there as tests.hooks)."""

import os
from pathlib import Path


def crash_once(marker_dir: str, name: str) -> None:
    """ray_task_hook: the first attempt of a point without a marker file writes it and kills its worker."""
    marker = Path(marker_dir) / f"{name}.crashed"
    if not marker.exists():
        marker.write_text(str(os.getpid()))
        os._exit(1)  # a crashed worker: Ray retries the task


def hold_chunk(marker_dir: str, fold_ids, wait: float = 240) -> None:
    """Ray fold-chunk hook (tests/test_ray_cluster.py): record (folds, node, attempt), then wait for `go`."""
    import time

    import ray

    d = Path(marker_dir)
    tag = "-".join(map(str, fold_ids))
    n = len(list(d.glob(f"start-{tag}-*")))
    (d / f"start-{tag}-{n}").write_text(ray.get_runtime_context().get_node_id())
    t0 = time.time()
    while not (d / "go").exists() and time.time() - t0 < wait:
        time.sleep(0.1)


def record_chunk(marker_dir: str, fold_ids) -> None:
    """Ray fold-chunk hook: one marker file per task attempt, naming its folds."""
    import time

    (Path(marker_dir) / f"ran-{'-'.join(map(str, fold_ids))}-{time.time_ns()}").write_text("")
