"""Shared fixtures and helpers: a small hand-made sessions directory (independent of the generator),
its 5 fps window cache and tiny-preset run settings (tiny_cache, tiny_run), the tiny synthetic
sessions and cache of one test module (tiny_data); and the CI guard: with CI=true a skip of a test
of an optional part that CI must run (ONNX, oneDNN, Keras / TensorFlow / keras-tcn, Ray) is a
failure, naming the test and the skip's reason."""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile

# The test session compiles its XLA programs with LLVM's optimisation off and XLA:CPU's older loop
# emitters (--xla_cpu_use_fusion_emitters=false: half the compile time of a tiny SoNNET's training
# step on the 2-core Zen 5 box, 0.7 s against 1.5 s): the tests check what the programs compute,
# compiling is most of their time, and XLA:CPU's arithmetic is the same IEEE arithmetic under
# either (it does not use fast-math). Set here, before any test initialises a JAX backend; xdist
# workers and test subprocesses inherit it. The benchmarks, the demo and every user command compile
# at XLA's defaults, and so does `tasks.py test-prod` (SONNET_JAX_TESTS_XLA_OPT=default), which runs
# the parity and oracle tests that way. An optimisation level of your own in XLA_FLAGS keeps both
# defaults.
if os.environ.get("SONNET_JAX_TESTS_XLA_OPT", "0") != "default" and "xla_backend_optimization_level" not in (
    os.environ.get("XLA_FLAGS", "")
):
    _flags = os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    if "xla_cpu_use_fusion_emitters" not in _flags:
        _flags += " --xla_cpu_use_fusion_emitters=false"
    os.environ["XLA_FLAGS"] = _flags.strip()
# No test times conv formulations behind its own back (`plan` and `loso` would otherwise calibrate a
# paper-size conv shape this machine has no record of, sonnet_jax.ops.tuning.wants_calibration); the
# calibration tests set the variable themselves.
os.environ.setdefault("SONNET_JAX_CONV_CALIBRATE", "0")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402

from sonnet_jax.data.labels import derive_labels  # noqa: E402
from sonnet_jax.data.session import Session, write_sessions_dir  # noqa: E402
from sonnet_jax.spec import FRAME_WIDTH, group_slices  # noqa: E402


def tiny_cache(root):
    """A window cache at 5 fps of four small synthetic sessions under `root`."""
    from sonnet_jax.data.windows import build_windows

    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


def tiny_run(model="triplet-sonnet", **sets):
    """(RunConfig, ExecConfig) of the tiny preset at the tiny cache's 5 fps, with `sets` applied."""
    from sonnet_jax.presets import resolve

    return resolve("tiny", model, {"data.fps": 5.0, **sets})


def make_sessions(root, *, n_sessions=4, minutes=1.5, fps=10.0, seed=0, no_speaking=("03",)):
    """Random features (with NaN gaps) and regular food_lifted events; returns (root, sessions, events)."""
    rng = np.random.default_rng(seed)
    sessions, rows = [], []
    sl = group_slices()
    for i in range(1, n_sessions + 1):
        sid = f"{i:02d}"
        n = int(minutes * 60 * fps)
        f = rng.normal(100, 20, size=(3, n, FRAME_WIDTH)).astype(np.float32)
        f[..., sl["speaking"]] = rng.random((3, n, 1)) < 0.3
        f[0, 10:15, sl["gaze"]] = np.nan  # RT-GENE gap
        f[1, 20:25, : sl["face"].stop] = np.nan  # OpenPose miss
        has_sp = sid not in no_speaking
        if not has_sp:
            f[..., sl["speaking"]] = np.nan
        sessions.append(Session(sid, fps, f, has_speaking=has_sp))
        for pos in (1, 2, 3):
            t = 8.0 + rng.uniform(0, 3)
            while t < minutes * 60 - 1:
                ms = int(t * 1000)
                rows.append((sid, f"{sid}_{pos}", "food_lifted", ms, ms + 500, "fork"))
                t += rng.choice([4.0, 7.0, 25.0, 31.0]) + rng.uniform(0, 2)
    events = pd.DataFrame(rows, columns=["session", "diner", "tier", "start_ms", "end_ms", "value"])
    n30 = {s.session: int(s.n_frames * 30 / fps) for s in sessions}
    labels = derive_labels(events, n_frames=n30)
    write_sessions_dir(root, sessions, events, labels, source="test", params={"seed": seed})
    return root, sessions, events


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """Tiny synthetic sessions (15 fps) and their 5 fps window cache (one per test module)."""
    from sonnet_jax.data.synth import write_synth
    from sonnet_jax.data.synth_config import SynthConfig
    from sonnet_jax.data.windows import build_windows

    root = tmp_path_factory.mktemp("tiny")
    sess = write_synth(root / "sessions", SynthConfig.preset("tiny", seed=3))
    cache = build_windows(sess, root / "cache", fps=5.0)
    return sess, cache


@pytest.fixture
def sessions_dir(tmp_path):
    return make_sessions(tmp_path / "sessions")


# ---------------------------------------------------------------------------------------------------- CI guard

# A skip whose reason names one of these is a missing part that CI must have (README, "CI").
CI_REQUIRED = re.compile(
    r"\b(onnx|onnxruntime|jax2onnx|onednn|keras|tensorflow|tcn|ray|tensorboard|tensorboardX)\b", re.IGNORECASE
)
# Skips that depend on the CPU, not on the install: allowed in CI too.
CI_ALLOWED = ("native bf16",)


def ci_enabled() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def _skip_reason(rep) -> str:
    lr = rep.longrepr
    text = lr[2] if isinstance(lr, tuple) and len(lr) == 3 else str(lr)
    return text.removeprefix("Skipped: ")


def required_skip(rep) -> str | None:
    """The reason of a skip that CI may not have, or None."""
    if not (ci_enabled() and rep.skipped) or hasattr(rep, "wasxfail"):
        return None
    reason = _skip_reason(rep)
    if not CI_REQUIRED.search(reason) or any(a in reason for a in CI_ALLOWED):
        return None
    return reason


def _ci_message(reason: str) -> str:
    return f"CI=true: skipped ({reason}), but CI must run this test (README, 'CI')"


# Test files in the order the xdist workers take them (tasks.py runs them with --dist loadfile
# --no-loadscope-reorder): the longest first, so that no long file starts last and leaves the other
# workers idle at the end. Test-seconds of each file in a full run on the 2-core Zen 5 box
# (`tasks.py test --durations=0`); files not named keep their collection order after these. A stale
# figure only costs balance, never a test.
FILE_SECONDS = {
    "test_ray_cluster.py": 167,
    "test_resume.py": 151,
    "test_config.py": 137,
    "test_sweep.py": 94,
    "test_benchmarks.py": 83,
    "test_models.py": 78,
    "test_grid_batch.py": 75,
    "test_trainer.py": 69,
    "test_bnrelu.py": 69,
    "test_winograd.py": 65,
    "test_tensorboard.py": 52,
    "test_onednn.py": 46,
    "test_remat.py": 44,
    "test_native_build.py": 43,
    "test_plan.py": 35,
}


def pytest_collection_modifyitems(session, config, items):
    items.sort(key=lambda it: -FILE_SECONDS.get(it.path.name, 0))  # stable: each file keeps its order


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    reason = required_skip(rep)
    if reason is not None:
        rep.outcome = "failed"
        rep.longrepr = _ci_message(reason)


class _CollectSkips:
    """Whole modules skipped at collection (pytest.importorskip), per session: recorded, and the
    session fails at its end (collection goes on, so every other test still runs)."""

    def __init__(self):
        self.skips: dict[str, str] = {}  # node id -> reason (each xdist worker reports the module)

    def pytest_collectreport(self, report):
        reason = required_skip(report)
        if reason is not None:
            self.skips[report.nodeid] = reason

    def pytest_terminal_summary(self, terminalreporter):
        for nodeid, reason in self.skips.items():
            terminalreporter.write_line(f"FAILED {nodeid} - {_ci_message(reason)}", red=True)

    def pytest_sessionfinish(self, session):
        if self.skips and session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


def _share_xla_cache() -> None:
    """One persistent XLA compilation cache for the whole test session: the pytest process, its
    xdist workers (started after this) and every subprocess a test starts inherit it from the
    environment, so a program that many tests compile (the tiny models' epochs) is compiled once.
    A cache the caller chose is kept; one made here is removed at the end (pytest_unconfigure)."""
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sonnet-jax-tests-xla-")
        os.environ["SONNET_JAX_TESTS_XLA_CACHE_OWNER"] = str(os.getpid())
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    if "jax" in sys.modules:  # imported already: jax read its environment before this
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")),
        )


def pytest_configure(config):
    _share_xla_cache()
    config.pluginmanager.register(_CollectSkips(), "sonnet-jax-ci-collect-skips")


def pytest_unconfigure(config):
    """The process that made the session's XLA cache (not an xdist worker) removes it."""
    if os.environ.get("SONNET_JAX_TESTS_XLA_CACHE_OWNER") == str(os.getpid()):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
