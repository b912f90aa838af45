"""This machine's conv calibrations: which native formulation "auto" uses per 3x3 conv shape (read only here).

A calibration (``sonnet-jax env --calibrate``, or ``plan`` / ``loso`` before anything is traced:
:mod:`.tuning`) times one forward + backward of a paper-size 3x3 stride-1 conv shape with the native
Winograd kernels against oneDNN's convolution, and stores which one to use in
``$SONNET_JAX_CACHE/conv_calibration.json``, keyed by this machine (:func:`fingerprint`) and the
shape (:func:`shape_key`). Tracing only reads the file (:func:`load_calibration`): it never times anything.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
import tempfile
import time
import warnings
from pathlib import Path

import jax

from sonnet_jax.hostenv import cpu_name

from . import native

CALIBRATION_FILE = "conv_calibration.json"
MARGIN = 0.9  # Winograd must take under 90 % of the other formulation's time to be chosen
FAST = ("winograd_native",)  # what a calibration may choose over the baseline


def fingerprint() -> str:
    """What a calibration holds for: this CPU model and core count, jax, oneDNN and the library built
    on it (its name hashes the native sources), this module."""
    src = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]
    lib = native.library_path().stem if native.loaded() else "none"
    return f"{cpu_name()}|cpus={os.cpu_count()}|jax={jax.__version__}|onednn={native.version()}:{lib}|calibration={src}"


def calibration_path() -> Path:
    return native.cache_dir().parent / CALIBRATION_FILE


def shape_key(hw, cin: int, cout: int) -> str:
    return f"{int(hw[0])}x{int(hw[1])}:{int(cin)}->{int(cout)}"


CALIBRATION_MAX_BYTES = 1 << 20  # a calibration file holds a few records: anything larger is not one
_warned: set = set()  # (file, problem) already warned about in this process


def warn_once(path, problem: str) -> None:
    if (str(path), problem) not in _warned:
        _warned.add((str(path), problem))
        warnings.warn(f"conv calibration file {path}: {problem}", stacklevel=3)


def _read_calibration_file(path) -> tuple[dict, str | None]:
    """(the file's JSON object, None), or ({}, why it is not used): missing, not a regular file (a
    FIFO or a device is never opened for reading, so nothing blocks), too large, not JSON, not an object."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except (FileNotFoundError, NotADirectoryError):  # no calibration file there
        return {}, None
    except OSError as e:
        return {}, f"unreadable ({e.strerror or e}); ignored"
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return {}, "not a regular file; ignored"
        if st.st_size > CALIBRATION_MAX_BYTES:
            return {}, f"{st.st_size} bytes, more than a calibration file holds ({CALIBRATION_MAX_BYTES}); ignored"
        with os.fdopen(fd, "rb") as f:
            fd = None
            raw = f.read(CALIBRATION_MAX_BYTES + 1)
    except OSError as e:
        return {}, f"unreadable ({e.strerror or e}); ignored"
    finally:
        if fd is not None:
            os.close(fd)
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        return {}, f"not JSON ({type(e).__name__}); ignored"
    if not isinstance(data, dict):
        return {}, f"holds a JSON {type(data).__name__}, not an object; ignored"
    return data, None


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0


def record_problem(rec) -> str | None:
    """What makes a calibration record unusable, naming the field, or None. A record is
    {"choice": impl, "baseline": impl, "times": {impl: seconds >= 0}, "batch": int >= 1, "when": text}."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    for field in ("choice", "baseline"):
        if not isinstance(rec.get(field), str):
            return f"'{field}' is {rec.get(field)!r:.40}, not a conv impl name"
    times = rec.get("times")
    if not isinstance(times, dict) or not times:
        return f"'times' is {times!r:.40}, not an object of seconds per impl"
    for k, v in times.items():
        if not _number(v):
            return f"'times.{k:.40}' is {v!r:.40}, not a number of seconds >= 0"
    b = rec.get("batch")
    if not (isinstance(b, int) and not isinstance(b, bool) and b >= 1):
        return f"'batch' is {b!r:.40}, not a whole number >= 1"
    if not isinstance(rec.get("when", ""), str):
        return f"'when' is {rec.get('when')!r:.40}, not text"
    return None


def load_calibration(path=None) -> dict:
    """{shape key: record} measured on this machine (records of other machines are ignored). A record
    that does not fit the schema (:func:`record_problem`) is ignored with one warning naming the file
    and the field; so is a file that is not a regular JSON file (nothing is read from a FIFO)."""
    p = calibration_path() if path is None else path
    data, problem = _read_calibration_file(p)
    if problem:
        warn_once(p, problem)
        return {}
    got = data.get(fingerprint(), {})
    if not isinstance(got, dict):
        warn_once(p, f"this machine's entry is a JSON {type(got).__name__}, not an object of records; ignored")
        return {}
    out, bad = {}, []
    for key, rec in got.items():
        why = record_problem(rec)
        if why is None:
            out[key] = rec
        else:
            bad.append(f"{key!r:.60}: {why}")
    if bad:
        warn_once(p, f"{len(bad)} record(s) ignored ({'; '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})")
    return out


def writable(path) -> bool:
    """Whether a calibration can be stored at ``path`` (a timing whose result cannot be kept is not
    started: one warning naming the folder instead)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            return True
    except OSError as e:
        warn_once(path, f"its folder cannot be written ({e.strerror or e}); conv shapes are not calibrated")
        return False


def _save_record(key: str, rec: dict, path=None) -> None:
    p = calibration_path() if path is None else path
    p.parent.mkdir(parents=True, exist_ok=True)
    data, _ = _read_calibration_file(p)  # what cannot be read is replaced (a FIFO is never read)
    mine = data.get(fingerprint())
    mine = {k: v for k, v in mine.items() if record_problem(v) is None} if isinstance(mine, dict) else {}
    data[fingerprint()] = {**mine, key: rec}
    fd, tmp = tempfile.mkstemp(suffix=".json", dir=p.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, p)  # atomic: concurrent calibrations never leave half a file


def decide(times: dict, baseline: str, margin: float = MARGIN) -> str:
    """The formulation to use from best fwd+bwd times {impl: s}: the fastest Winograd formulation
    measured (FAST), only below margin x the baseline's time; else the baseline."""
    fast = {i: t for i, t in times.items() if i in FAST}
    if fast and baseline in times:
        best = min(fast, key=fast.get)
        if fast[best] < margin * times[baseline]:
            return best
    return baseline


def store_calibration(hw, cin, cout, times: dict, baseline: str, batch: int, path=None) -> dict:
    """Record measured fwd+bwd seconds {impl: s} of a 3x3 conv shape as this machine's calibration
    (the choice by :func:`decide`); returns the record."""
    rec = {
        "choice": decide(times, baseline),
        "baseline": baseline,
        "times": {k: float(v) for k, v in times.items()},
        "batch": int(batch),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    _save_record(shape_key(hw, cin, cout), rec, path)
    return rec
