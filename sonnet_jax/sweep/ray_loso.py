"""One LOSO run across the nodes of a Ray cluster: `sonnet-jax loso ... --backend ray [--address A]`.

The folds not yet done are split into chunks of the run's fold chunk (``exec.fold_chunk``, or what
fits this machine's memory when 0); each chunk is one Ray task running the same fold-batched job the
local run does (sonnet_jax/train/runners.py: train_fold_chunk), on one node. The driver saves each
task's fold results into the run directory as they arrive (checkpoints/fold-SS: a killed driver
resumes from them, re-running only unfinished chunks), then evaluates and writes every result file
exactly as a local run does (same config.json and run key, same report). A task whose node dies is
re-run elsewhere (Ray's ``max_retries``). Workers read the window cache at the driver's path (a
shared filesystem, or the same path on every node); nothing else is shared.
"""

from __future__ import annotations

import ctypes
import json
import os
import resource
import socket
import sys
import threading
import time
import warnings
from pathlib import Path

import jax

from sonnet_jax.config import ConfigError, ExecConfig, RunConfig
from sonnet_jax.io.atomic import write_json
from sonnet_jax.ops import native
from sonnet_jax.train.memory import size_tasks, task_memory_bytes
from sonnet_jax.train.runners import run_loso, train_fold_chunk

CONNECT_TIMEOUT_S = 30.0  # how long connecting to a Ray cluster (--address) may take before it fails
TIMEOUT_ENV = "SONNET_JAX_RAY_TIMEOUT"  # seconds; overrides CONNECT_TIMEOUT_S
TASKS_DIR = "ray_tasks"  # under the run directory: one JSON record per finished Ray task


class RayConnectError(ValueError):
    """The Ray cluster at an address could not be reached or did not answer in time."""


def connect_timeout(timeout: float | None = None) -> float:
    """Seconds a connection may take: ``timeout``, else $SONNET_JAX_RAY_TIMEOUT, else CONNECT_TIMEOUT_S."""
    if timeout is None:
        raw = os.environ.get(TIMEOUT_ENV, "")
        try:
            timeout = float(raw) if raw.strip() else CONNECT_TIMEOUT_S
        except ValueError:
            raise ConfigError(f"${TIMEOUT_ENV} must be a number of seconds, got {raw!r}") from None
    if not timeout > 0:
        raise ConfigError(f"the Ray connect timeout must be > 0 seconds, got {timeout}")
    return float(timeout)


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of "host:port" or "ray://host:port"; None for "auto" and other forms Ray resolves."""
    a = address.strip()
    if a.startswith("ray://"):
        a = a[len("ray://") :]
    host, sep, port = a.rpartition(":")
    if not sep or not host or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def probe_address(address: str, timeout: float) -> None:
    """RayConnectError naming ``address`` unless a TCP connection to it opens within ``timeout`` s."""
    hp = _host_port(address)
    if hp is None:
        return
    try:
        socket.create_connection(hp, timeout=timeout).close()
    except OSError as e:
        raise RayConnectError(
            f"cannot reach the Ray cluster at {address} (within {timeout:g} s): {e.strerror or e}; "
            "is its head node up (`ray start --head`) and is the address its GCS host:port?"
        ) from None


def _init_within(kw: dict, address: str, timeout: float) -> None:
    """ray.init(**kw) in a helper thread: RayConnectError naming ``address`` when it raises or has not
    returned after ``timeout`` s (Ray itself retries for minutes)."""
    import ray

    box: dict = {}

    def go():
        try:
            ray.init(**kw)
        except BaseException as e:  # noqa: BLE001 - reported below, in the caller's thread
            box["error"] = e

    th = threading.Thread(target=go, name="sonnet-jax-ray-init", daemon=True)
    th.start()
    th.join(timeout)
    if th.is_alive():
        raise RayConnectError(
            f"the Ray cluster at {address} did not answer within {timeout:g} s (${TIMEOUT_ENV} sets the "
            "timeout); is it a Ray head node's GCS address of this Ray version?"
        )
    if "error" in box:
        e = box["error"]
        raise RayConnectError(f"connecting to the Ray cluster at {address} failed: {type(e).__name__}: {e}") from e


def ray_init(address: str | None, num_cpus: int | None, quiet: bool, timeout: float | None = None) -> bool:
    """Connect to (``address``) or start a Ray instance unless one is up; True when this call started it.
    Connecting fails with RayConnectError, naming the address, within ``timeout`` seconds
    (default: $SONNET_JAX_RAY_TIMEOUT or CONNECT_TIMEOUT_S) for each of the probe and the handshake."""
    import ray

    if ray.is_initialized():
        return False
    env = {}
    if not address:  # a local instance: workers import sonnet_jax from this checkout
        pkg_root = str(Path(__file__).resolve().parent.parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(x for x in (pkg_root, os.environ.get("PYTHONPATH", "")) if x)
    kw = {"runtime_env": {"env_vars": env}, "logging_level": "ERROR", "log_to_driver": not quiet}
    if address:
        t = connect_timeout(timeout)
        probe_address(address, t)
        _init_within({"address": address, **kw}, address, t)
    else:
        # address="local": a new instance of this process's own, never one another process started
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, **kw)
    return True


# ---------------------------------------------------------------------------------------------------
# tasks sized to their node
# ---------------------------------------------------------------------------------------------------
def node_resources() -> list[dict]:
    """Every alive node of the connected cluster: {"node_id", "cpus", "memory" (bytes Ray schedules)}."""
    import ray

    out = []
    for n in ray.nodes():
        if n.get("Alive"):
            r = n.get("Resources", {})
            out.append({"node_id": n["NodeID"], "cpus": int(r.get("CPU", 0)), "memory": int(r.get("memory", 0))})
    return [n for n in out if n["cpus"] > 0]


def set_task_threads(cpus: int) -> None:
    """Before JAX starts its CPU client or the native convolutions load OpenMP: both use ``cpus``
    threads (XLA's intra-op pool reads PJRT_NPROC, libgomp OMP_NUM_THREADS)."""
    os.environ["OMP_NUM_THREADS"] = str(int(cpus))
    os.environ["PJRT_NPROC"] = str(int(cpus))


def xla_threads() -> int:
    """Threads of XLA's intra-op (Eigen) pool in this process, counted by name (/proc/self/task); starts
    JAX's CPU client. Count before a native convolution runs: OpenMP threads started from an XLA thread
    inherit its name."""
    jax.devices()
    n = 0
    try:
        for t in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{t}/comm") as f:
                    n += "XLAEigen" in f.read()
            except OSError:
                continue
    except OSError:
        return -1
    return n


def conv_threads() -> int | None:
    """The OpenMP threads a native convolution started now would run with (None: not loaded here). Asked
    from a new thread, as XLA's threads that run the convolutions are."""
    if not native.loaded():  # with or without oneDNN: the Winograd kernels run OpenMP teams too
        return None
    try:
        gomp = ctypes.CDLL("libgomp.so.1", mode=os.RTLD_NOLOAD)
    except OSError:
        return None
    box = {}
    th = threading.Thread(target=lambda: box.setdefault("n", int(gomp.omp_get_max_threads())))
    th.start()
    th.join()
    return box.get("n")


def _peak_rss_bytes() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # KiB on Linux


def _chunk_task(
    cache: str, run: RunConfig, exe: ExecConfig, fold_ids: list[int], hook=None, points=None, folded=False, cpus=1
):
    """Ray task body (a fresh worker process each: ``max_calls=1``): XLA's and OpenMP's threads set to
    the task's ``cpus``, the chunk trained; returns (FoldResults, the task's record). ``hook(fold_ids)``
    runs first (tests: to hold or crash a task)."""
    set_task_threads(cpus)
    t0, started = time.perf_counter(), time.time()
    n_xla = xla_threads()
    if hook is not None:
        hook(fold_ids)
    import ray

    results = train_fold_chunk(cache, run, exe, fold_ids, points=points, folded=folded)
    ctx = ray.get_runtime_context()
    record = {
        "folds": [int(f) for f in fold_ids],
        "points": len(points) if points else 1,
        "node_id": ctx.get_node_id(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpus_given": cpus,
        "cpus_assigned": {k: float(v) for k, v in ctx.get_assigned_resources().items()},
        "xla_threads": n_xla,
        "conv_threads": conv_threads(),
        "omp_num_threads_env": os.environ.get("OMP_NUM_THREADS"),
        "peak_rss_bytes": _peak_rss_bytes(),
        "started_unix": started,
        "finished_unix": time.time(),
        "seconds": time.perf_counter() - t0,
    }
    return results, record


def write_task_record(record_dir: Path, record: dict) -> Path:
    """RUN/ray_tasks/task-<folds>-<pid>.json (atomic)."""
    name = f"task-{'-'.join(map(str, record['folds']))}-p{record['points']}-{record['pid']}.json"
    path = Path(record_dir) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, record)
    return path


def read_task_records(record_dir) -> list[dict]:
    """Every task record under ``record_dir`` (RUN/ray_tasks), oldest first."""
    recs = [json.loads(p.read_text()) for p in sorted(Path(record_dir).glob("task-*.json"))]
    return sorted(recs, key=lambda r: r.get("started_unix", 0.0))


def ray_fold_runner(
    cache, run: RunConfig, exe: ExecConfig, *, cpus_per_task=None, max_retries=3, hook=None, quiet=True, record_dir=None
):
    """A ``remote`` for run_loso: the folds in chunks of ``n_slots``, one Ray task each, each task asking
    for its CPUs and memory (:func:`size_tasks`: ``cpus_per_task``, else ``exec.cpus_per_task``, else
    derived from the chunk's memory estimate and the nodes). Each finished task's record goes to
    ``record_dir`` (RUN/ray_tasks)."""
    import ray

    task = ray.remote(max_retries=max_retries, max_calls=1)(_chunk_task)

    def remote(plans, n_slots, save, points=None, folded=False, run_=None, engine=None):
        r = run if run_ is None else run_
        ids = [p.fold_id for p in plans]
        if not ids:
            return
        step = max(1, n_slots)
        chunks = [ids[i : i + step] for i in range(0, len(ids), step)]
        sizing = task_request(engine, exe, step * (len(points) if points else 1), plans, cpus_per_task)
        opts = {"num_cpus": sizing["cpus_per_task"]}
        if sizing["memory"]:
            opts["memory"] = sizing["memory"]
        pending = {
            task.options(**opts).remote(str(cache), r, exe, c, hook, points, folded, sizing["cpus_per_task"]): c
            for c in chunks
        }
        if not quiet:
            print(
                f"[ray] {len(ids)} folds in {len(chunks)} tasks of up to {n_slots}, each asking for "
                f"{sizing['cpus_per_task']} CPUs and {sizing['memory'] / 2**30:.1f} GiB "
                f"(tasks per node {sizing['tasks_per_node']})",
                file=sys.stderr,
            )
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            chunk = pending.pop(done[0])
            results, record = ray.get(done[0])  # a task that failed after its retries raises here: the run stops
            for res in results:
                save(res)
            if record_dir is not None:
                write_task_record(record_dir, {**record, "requested": {**opts}})
            if not quiet:
                print(f"[ray] folds {chunk} done; {len(pending)} tasks left", file=sys.stderr)

    return remote


def task_request(engine, exe: ExecConfig, slots: int, plans, cpus_per_task=None, nodes=None) -> dict:
    """:func:`size_tasks` for one task of ``slots`` slots on ``nodes`` (default: the connected cluster's):
    CPUs from ``cpus_per_task`` or exec.cpus_per_task, memory from exec.task_memory_gib or the
    engine's estimate (:func:`task_memory_bytes`)."""
    cpus = int(exe.cpus_per_task if cpus_per_task is None else cpus_per_task)
    need = int(exe.task_memory_gib * 2**30)
    if need <= 0:
        try:
            need = task_memory_bytes(engine, slots, max(len(p.train_idx) for p in plans)) if engine else 0
        except Exception as e:  # noqa: BLE001 - memory analysis is best effort on some backends
            warnings.warn(
                f"no memory estimate for the Ray tasks ({type(e).__name__}: {e}); none requested", stacklevel=2
            )
            need = 0
    nodes = node_resources() if nodes is None else nodes
    if need <= 0:
        s = size_tasks(1, [{**n, "memory": 0} for n in nodes], cpus if cpus > 0 else 1)
        return {**s, "memory": 0}
    s = size_tasks(need, nodes, cpus)
    if s["capped"]:
        warnings.warn(
            f"a Ray task needs about {need / 2**30:.1f} GiB, more than any node offers Ray "
            f"({max(n['memory'] for n in nodes) / 2**30:.1f} GiB): it asks for the largest node's; lower "
            "exec.fold_chunk or turn on exec.remat to fit",
            stacklevel=2,
        )
    return s


def run_loso_ray(
    cache,
    run: RunConfig,
    out,
    exe: ExecConfig = ExecConfig(),
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_task: int | None = None,
    max_retries: int = 3,
    quiet: bool = False,
    overwrite: bool = False,
    hook=None,
    timeout: float | None = None,
) -> dict:
    """`run_loso` with the training spread over Ray tasks of fold chunks; returns summary.json's content.
    ``cpus_per_task`` (None: ``exec.cpus_per_task``) as in :func:`ray_fold_runner`; each task's record
    goes to OUT/ray_tasks/; ``timeout``: connecting to ``address`` (:func:`ray_init`)."""
    import ray

    started = ray_init(address, num_cpus, quiet, timeout)
    try:
        remote = ray_fold_runner(
            Path(cache).absolute(),
            run,
            exe,
            cpus_per_task=cpus_per_task,
            max_retries=max_retries,
            hook=hook,
            quiet=quiet,
            record_dir=Path(out).absolute() / TASKS_DIR,
        )
        return run_loso(cache, run, out, exe, quiet=quiet, overwrite=overwrite, remote=remote)
    finally:
        if started:
            ray.shutdown()
