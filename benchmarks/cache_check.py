"""Cost of the window cache's integrity check at the paper's size (docs/formats.md, section 7).

    python -m benchmarks cache-check [--dir DIR] [--windows 9297]

Writes a synthetic cache shaped like HHCD's at 15 fps (9,316 label rows less the 19 that start
before the recording; 3 diners x 90 frames x 173 columns, float32: 1.74 GB of x.npy) with its
manifest, then times, in one process: the checks that read no array data, a full check (every
file's sha256 and finite values, what the first use and `--verify` do) and a load that
verified.json vouches for. The page cache is warm (the file was just written).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from sonnet_jax.data import cache as C
from sonnet_jax.data import integrity as I
from sonnet_jax.spec import FeatureSpec

PAPER_WINDOWS = 9316 - 19


def make_cache(root: Path, n: int) -> Path:
    spec = FeatureSpec(fps=15.0)
    cache = root / "cache"
    cache.mkdir()
    x = np.lib.format.open_memmap(cache / "x.npy", mode="w+", dtype=np.float32, shape=(n, 3, spec.frames, spec.width))
    rng = np.random.default_rng(0)
    block = rng.normal(0, 100, (256, 3, spec.frames, spec.width)).astype(np.float32)
    for i in range(0, n, 256):
        x[i : i + 256] = block[: min(256, n - i)]
    x.flush()
    del x
    sessions = np.array([f"{1 + i * 30 // n:02d}" for i in range(n)])
    np.save(cache / "bite.npy", rng.uniform(0, 60, (n, 2)).astype(np.float32))
    np.save(cache / "label.npy", (rng.random(n) < 0.73).astype(np.int8))
    np.save(cache / "session.npy", sessions.astype("<U2"))
    np.save(cache / "diner.npy", np.char.add(sessions, "_1").astype("<U4"))
    np.save(cache / "start_frame.npy", np.arange(n, dtype=np.int64))
    key = {"key": "0" * 64, "source": {"kind": "synthetic"}}
    info = {"sessions_without_speaking": [], "source_fps": 30.0}
    info.update(nonfinite_per_session={}, diners_without_bites=[])
    C.write_manifest(cache, Path("synthetic"), key, spec, info, time.perf_counter())
    (cache / I.STAMP).unlink()  # as a cache that was copied or edited: no valid stamp
    return cache


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks cache-check", description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=None, help="where to write the synthetic cache (default: a temporary folder)")
    ap.add_argument("--windows", type=int, default=PAPER_WINDOWS)
    a = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(dir=a.dir, prefix="cache-check-"))
    try:
        cache = make_cache(root, a.windows)
        gb = sum(p.stat().st_size for p in cache.glob("*.npy")) / 1e9
        time.sleep(2.5)  # older than the file system's tick: a stamp written now vouches for the files
        m = C.read_manifest(cache)

        def cheap():
            mm = C.read_manifest(cache)
            C._check_layout(cache, mm)
            C._check_contents(cache, mm, C._open_arrays(cache, mm, True))

        rows = []
        for name, fn in (
            ("checks without array data", cheap),
            ("full check (first use, --verify)", lambda: I.check_integrity(cache, m, C.ARRAYS, verify=True)),
            ("stamp-vouched check", lambda: I.check_integrity(cache, m, C.ARRAYS, verify=False)),
            ("load_windows (stamp valid)", lambda: C.load_windows(cache)),
        ):
            best = min(_time(fn) for _ in range(3))
            rows.append((name, best))
        print(f"{a.windows} windows, {gb:.2f} GB of arrays")
        for name, t in rows:
            print(f"  {name:34s} {t * 1000:9.1f} ms")
        full = rows[1][1]
        print(f"  full check reads {gb / full:.2f} GB/s")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return 0


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t
