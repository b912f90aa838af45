"""Ray tasks sized to their node (sonnet_jax/train/memory.py: size_tasks) and a Ray address that does
not answer failing within its timeout, naming the address (issue 36 item 7)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sonnet_jax.config import ConfigError
from sonnet_jax.presets import resolve

GIB = 2**30
ROOT = Path(__file__).resolve().parent.parent


def test_derived_cpus_share_each_node_among_the_folds_its_memory_holds():
    from sonnet_jax.train.memory import size_tasks

    # a paper fold (15 GB) on 16-core 16 GB nodes: one task a node, with all its cores
    s = size_tasks(15 * GIB, [{"cpus": 16, "memory": 16 * GIB}] * 3)
    assert (s["cpus_per_task"], s["tasks_per_node"], s["memory"]) == (16, [1, 1, 1], 15 * GIB)
    # 4 GB tasks on 16-core 16 GB nodes: 4 a node, 4 CPUs each
    s = size_tasks(4 * GIB, [{"cpus": 16, "memory": 16 * GIB}])
    assert (s["cpus_per_task"], s["tasks_per_node"]) == (4, [4])
    # small tasks: memory holds more than the CPUs, so one CPU each and one task per CPU
    s = size_tasks(GIB // 4, [{"cpus": 2, "memory": 4 * GIB}, {"cpus": 8, "memory": 4 * GIB}])
    assert (s["cpus_per_task"], s["tasks_per_node"]) == (1, [2, 8])
    # mixed nodes: the least share, so that a task fits on every node
    s = size_tasks(8 * GIB, [{"cpus": 16, "memory": 16 * GIB}, {"cpus": 4, "memory": 64 * GIB}])
    assert s["cpus_per_task"] == 1 and s["tasks_per_node"] == [2, 4]


def test_a_task_larger_than_every_node_asks_for_the_largest_and_says_so():
    from sonnet_jax.train.memory import size_tasks

    s = size_tasks(20 * GIB, [{"cpus": 8, "memory": 6 * GIB}, {"cpus": 8, "memory": 12 * GIB}])
    assert s["capped"] and s["memory"] == 12 * GIB and s["tasks_per_node"] == [0, 1]


def test_set_cpus_per_task_is_used_and_refused_beyond_every_node():
    from sonnet_jax.train.memory import size_tasks

    _, exe = resolve("tiny", "triplet-sonnet", ["exec.cpus_per_task=3"])
    s = size_tasks(GIB, [{"cpus": 8, "memory": 32 * GIB}], exe.cpus_per_task)
    assert s["cpus_per_task"] == 3 and s["tasks_per_node"] == [2]
    with pytest.raises(ConfigError, match="cpus_per_task=9.*most is 8"):
        size_tasks(GIB, [{"cpus": 8, "memory": 32 * GIB}], 9)
    with pytest.raises(ConfigError, match="cpus_per_task"):
        resolve("tiny", "triplet-sonnet", ["exec.cpus_per_task=-1"])


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    return port


@pytest.mark.slow
@pytest.mark.ray
def test_loso_with_an_address_nobody_listens_on_fails_fast_naming_it(tiny_data, tmp_path):
    pytest.importorskip("ray")
    _, cache = tiny_data
    addr = f"127.0.0.1:{_closed_port()}"
    cmd = [sys.executable, "-m", "sonnet_jax.cli", "loso", "--model", "triplet-sonnet", "--preset", "tiny"]
    cmd += ["--cache", str(cache), "--out", str(tmp_path / "run"), "--backend", "ray", "--address", addr]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SONNET_JAX_HUGEPAGES": "0", "RAY_AUTH_MODE": "disabled"}
    t0 = time.time()
    p = subprocess.run(cmd + ["--connect-timeout", "5"], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    assert addr in p.stderr and "cannot reach the Ray cluster" in p.stderr
    assert time.time() - t0 < 60  # jax import and startup included; Ray alone retried for minutes
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.slow
@pytest.mark.ray
def test_an_address_that_accepts_but_never_answers_times_out(tmp_path):
    """A listening socket that is no Ray head: the probe connects, Ray's handshake would retry for
    minutes; ray_init gives up after its timeout with the address in the message."""
    pytest.importorskip("ray")
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    addr = f"127.0.0.1:{srv.getsockname()[1]}"
    code = (
        "import sys, time\n"
        "from sonnet_jax.sweep.ray_loso import ray_init, RayConnectError\n"
        "t0 = time.time()\n"
        "try:\n"
        f"    ray_init({addr!r}, None, True)\n"
        "except RayConnectError as e:\n"
        "    print('ERR', round(time.time() - t0, 1), e)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SONNET_JAX_RAY_TIMEOUT": "4", "RAY_AUTH_MODE": "disabled"}
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    finally:
        srv.close()
    line = next((x for x in p.stdout.splitlines() if x.startswith("ERR")), None)
    assert line is not None, (p.stdout, p.stderr[-2000:])
    _, secs, *msg = line.split(" ", 2)
    assert 3.5 <= float(secs) < 30 and addr in line and "did not answer within 4 s" in line


def test_bad_timeout_setting_is_refused(monkeypatch):
    from sonnet_jax.sweep.ray_loso import connect_timeout

    monkeypatch.setenv("SONNET_JAX_RAY_TIMEOUT", "soon")
    with pytest.raises(ConfigError, match="SONNET_JAX_RAY_TIMEOUT"):
        connect_timeout()
