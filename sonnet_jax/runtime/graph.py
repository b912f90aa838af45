"""Checks of a bundle's ONNX graph that need no ``onnx`` package: its stored tensors, and the check windows.

``graph_tensor_problem(data)`` reads the graph's protobuf wire format with the standard library
and numpy and returns what makes its stored tensors untrustworthy (``None`` when nothing does):

- a floating-point tensor (FLOAT, DOUBLE, FLOAT16, BFLOAT16) holding NaN or infinite values, in
  the graph's initialisers, in a node attribute (``Constant`` values), in a subgraph or in a local
  function;
- a tensor stored as external data (a file next to the graph: a bundle's graph is self-contained);
- bytes that are not an ONNX model.

``check_windows(bundle)`` are the deterministic inputs on which the exporter records the numpy
forward's logits (manifest ``onnx.check_logits``) and on which ``Predictor(backend="onnx")``
compares the graph with the numpy forward at load. They come from a fixed integer hash (no random
generator whose stream could change between numpy versions), with diner values over the bundle's
feature range: the scaler's per-column (or per-frame) min..max for scaled models, 0..200 for
pixel-scale features (an identity scaler says nothing about the range), bite features in their real
ranges. ``range_windows(bundle)`` reach beyond it: one window per factor r of CHECK_REACH (2 to
8192) with every value drawn over [lo - r span, hi + r span] and bite features up to (1 + r) times
their range, so a graph that changes its output only where some input leaves the training range
(``logit + 30 [max(target) > 1500]``) meets a window that sets it off, at a magnitude within a
factor 8 of its trigger; ``fresh_windows`` draws windows anew at each load, at random reaches.
The graph must agree with the numpy forward on all of them (:func:`logit_tolerance` in the range,
:func:`range_tolerance` beyond it).
"""

from __future__ import annotations

import numpy as np

CHECK_WINDOWS = 4  # windows whose logits the manifest records
CHECK_FRESH = 2  # windows drawn anew at each load (a graph cannot be made to recognise them)
# range windows: values reach this many feature ranges beyond the range (below and above), one window each
CHECK_REACH = (2.0, 16.0, 128.0, 1024.0, 8192.0)
# On the range and fresh windows a float32 forward rounds more (large activations cancel; measured at
# paper size: 1.8e-5 for numpy's float32 forward, 1.1e-4 for the graph's): their tolerance is this,
# or CHECK_RANGE_MARGIN times the float32 numpy forward's error there, where that is larger. An edit
# that moves a logit by a few units beyond the range still exceeds it many times over.
CHECK_RANGE_TOL = 1e-3
CHECK_RANGE_MARGIN = 100.0
CHECK_SEED = 0x5EED
CHECK_TOL = 1e-4  # max |z_onnx - z_exact| / (1 + |z_exact|) (float32 graph vs the float64 numpy forward) ...
CHECK_MARGIN = 10.0  # ... or this times the float32 numpy forward's own difference from it, if larger


def logit_error(z, ref) -> float:
    """max |z - ref| / (1 + |ref|) over the windows (inf where z is not finite)."""
    z, ref = np.asarray(z, np.float64), np.asarray(ref, np.float64)
    return float((np.abs(z - ref) / (1.0 + np.abs(ref))).max()) if np.isfinite(z).all() else float("inf")


def logit_tolerance(z32, z64) -> float:
    """How far a float32 forward's logits may be from the exact (float64) ones ``z64``: CHECK_TOL, or
    CHECK_MARGIN times the float32 numpy forward's (``z32``) own error where that is larger. float32
    rounding grows with a model's depth and its activations' range: an untrained paper-size SoNNET
    on pixel-scale inputs has reached 1.2e-4 against numpy's float32 forward."""
    return max(CHECK_TOL, CHECK_MARGIN * logit_error(z32, z64))


def range_tolerance(z32, z64) -> float:
    """:func:`logit_tolerance` on the windows beyond the feature range (CHECK_RANGE_TOL, CHECK_RANGE_MARGIN)."""
    return max(CHECK_RANGE_TOL, CHECK_RANGE_MARGIN * logit_error(z32, z64))


# TensorProto.DataType
_FLOAT, _DOUBLE, _FLOAT16, _BFLOAT16 = 1, 11, 10, 16


class _Bad(Exception):
    pass


def _varint(b: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        if i >= len(b):
            raise _Bad("truncated varint")
        c = b[i]
        i += 1
        out |= (c & 0x7F) << shift
        if not c & 0x80:
            return out, i
        shift += 7
        if shift > 63:
            raise _Bad("varint too long")


def _fields(b: bytes):
    """(field number, wire type, value) of one message: ints for varints, bytes for the rest."""
    i, n = 0, len(b)
    while i < n:
        key, i = _varint(b, i)
        f, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt == 1:
            v, i = b[i : i + 8], i + 8
        elif wt == 5:
            v, i = b[i : i + 4], i + 4
        elif wt == 2:
            ln, i = _varint(b, i)
            if i + ln > n:
                raise _Bad("truncated field")
            v, i = b[i : i + ln], i + ln
        else:
            raise _Bad(f"wire type {wt}")
        if i > n:
            raise _Bad("truncated field")
        yield f, wt, v


def _tensor_problem(t: bytes, where: str) -> str | None:
    dtype, name, raw, packed, location, external = None, "", None, [], 0, False
    for f, wt, v in _fields(t):
        if f == 2 and wt == 0:
            dtype = v
        elif f == 8 and wt == 2:
            name = bytes(v).decode("utf-8", "replace")
        elif f == 9 and wt == 2:
            raw = bytes(v)
        elif f in (4, 5, 10):
            packed.append((f, wt, v))
        elif f == 13:
            external = True
        elif f == 14 and wt == 0:
            location = v
    label = f"tensor {name!r} ({where})" if name else f"a tensor ({where})"
    if external or location == 1:
        return f"{label} is stored as external data (a bundle's graph must hold its own tensors)"
    vals = []
    if dtype == _FLOAT:
        if raw is not None:
            vals.append(np.frombuffer(raw[: len(raw) // 4 * 4], "<f4"))
        for f, _wt, v in packed:
            if f == 4:
                vals.append(np.frombuffer(bytes(v), "<f4"))
    elif dtype == _DOUBLE:
        if raw is not None:
            vals.append(np.frombuffer(raw[: len(raw) // 8 * 8], "<f8"))
        for f, _wt, v in packed:
            if f == 10:
                vals.append(np.frombuffer(bytes(v), "<f8"))
    elif dtype in (_FLOAT16, _BFLOAT16):
        bits = []
        if raw is not None:
            bits.append(np.frombuffer(raw[: len(raw) // 2 * 2], "<u2"))
        for f, wt, v in packed:  # int32_data holds the 16-bit patterns
            if f == 5:
                if wt == 2:
                    j, vv = 0, bytes(v)
                    while j < len(vv):
                        x, j = _varint(vv, j)
                        bits.append(np.array([x & 0xFFFF], np.uint16))
                else:
                    bits.append(np.array([v & 0xFFFF], np.uint16))
        for u in bits:
            exp_all_ones = (u & 0x7C00) == 0x7C00 if dtype == _FLOAT16 else (u & 0x7F80) == 0x7F80
            if exp_all_ones.any():
                return f"{label} holds {int(exp_all_ones.sum())} non-finite value(s) (NaN or Inf)"
        return None
    for a in vals:
        bad = ~np.isfinite(a)
        if bad.any():
            return f"{label} holds {int(bad.sum())} non-finite value(s) (NaN or Inf)"
    return None


def _attribute_problem(a: bytes, where: str) -> str | None:
    for f, wt, v in _fields(a):
        if f in (2, 7) and wt in (2, 5):  # f, floats (e.g. a NaN epsilon or alpha)
            x = np.frombuffer(bytes(v)[: len(v) // 4 * 4], "<f4")
            if (~np.isfinite(x)).any():
                return f"a float attribute ({where}) is not finite"
            continue
        if wt != 2:
            continue
        if f in (5, 10):  # t, tensors
            p = _tensor_problem(v, where)
        elif f in (6, 11):  # g, graphs
            p = _graph_problem(v, f"subgraph of {where}")
        elif f in (22, 23):  # sparse_tensor(s): values (1) and indices (2)
            p = next((_tensor_problem(x, where) for g, w, x in _fields(v) if g in (1, 2) and w == 2), None)
        else:
            p = None
        if p:
            return p
    return None


def _node_problem(node: bytes) -> str | None:
    name = op = ""
    attrs = []
    for f, wt, v in _fields(node):
        if wt != 2:
            continue
        if f == 3:
            name = bytes(v).decode("utf-8", "replace")
        elif f == 4:
            op = bytes(v).decode("utf-8", "replace")
        elif f == 5:
            attrs.append(v)
    for a in attrs:
        p = _attribute_problem(a, f"attribute of {op} node {name!r}")
        if p:
            return p
    return None


def _graph_problem(g: bytes, where: str = "initialiser") -> str | None:
    for f, wt, v in _fields(g):
        if wt != 2:
            continue
        if f == 5:
            p = _tensor_problem(v, where)
        elif f == 15:
            p = next((_tensor_problem(x, where) for h, w, x in _fields(v) if h in (1, 2) and w == 2), None)
        elif f == 1:
            p = _node_problem(v)
        else:
            p = None
        if p:
            return p
    return None


def graph_tensor_problem(data: bytes) -> str | None:
    """What makes the stored tensors of ONNX model bytes ``data`` untrustworthy (module doc), or None."""
    try:
        seen_graph = False
        for f, wt, v in _fields(memoryview(data).tobytes()):
            if wt != 2:
                continue
            if f == 7:
                seen_graph = True
                p = _graph_problem(v)
            elif f == 25:  # local functions: their nodes
                p = next((_node_problem(x) for h, w, x in _fields(v) if h == 7 and w == 2), None)
            else:
                p = None
            if p:
                return p
        return None if seen_graph else "not an ONNX model (no graph)"
    except _Bad as e:
        return f"not an ONNX model (unreadable protobuf: {e})"


# ------------------------------------------------------------------------------------------ check windows


def _unit(n: int, seed: int) -> np.ndarray:
    """``n`` floats in [0, 1) from splitmix64 of (seed, 0 .. n-1): exact integer arithmetic."""
    z = np.arange(n, dtype=np.uint64) + np.uint64(seed) * np.uint64(0x100000001B3)
    with np.errstate(over="ignore"):
        z = z * np.uint64(0x9E3779B97F4A7C15)
        z ^= z >> np.uint64(30)
        z = z * np.uint64(0xBF58476D1CE4E5B9)
        z ^= z >> np.uint64(27)
        z = z * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


def check_windows(bundle, n: int = CHECK_WINDOWS, seed: int = CHECK_SEED, rng=None, reach=0.0):
    """(target, left, right, bite) float32 check inputs of ``bundle`` (module doc); ``rng`` (a numpy
    Generator) draws them instead of the fixed hash. ``reach`` (a number, or one per window): the
    values of a window lie in [lo - reach span, hi + reach span] (0: the feature range itself), its
    bite features in (1 + reach) times their range."""
    T, W = bundle.inputs.frames, bundle.inputs.width
    u = (lambda k, s: rng.random(k)) if rng is not None else (lambda k, s: _unit(k, seed * 8 + s))
    if bundle.scaled:
        lo = np.asarray(bundle.scaler_lo, np.float64)
        span = np.maximum(np.asarray(bundle.scaler_hi, np.float64) - lo, 1.0)
    else:
        lo, span = np.zeros((3, W)), np.full((3, W), 200.0)
    r = np.broadcast_to(np.asarray(reach, np.float64), (n,))
    r3 = r[:, None, None]
    xs = [
        (lo[d] - r3 * span[d] + u(n * T * W, d).reshape(n, T, W) * (1 + 2 * r3) * span[d]).astype(np.float32)
        for d in range(3)
    ]
    bite = np.stack([u(n, 3) * 120.0 * (1 + r), np.floor(u(n, 4) * 60.0 * (1 + r))], axis=1).astype(np.float32)
    return xs[0], xs[1], xs[2], bite


def range_windows(bundle, seed: int = CHECK_SEED + 1):
    """One deterministic check window per reach of CHECK_REACH (module doc)."""
    return check_windows(bundle, n=len(CHECK_REACH), seed=seed, reach=np.asarray(CHECK_REACH))


def fresh_windows(bundle, rng, n: int = CHECK_FRESH):
    """``n`` check windows drawn by ``rng``, at reaches drawn log-uniformly up to the largest of
    CHECK_REACH (a quarter of them, on average, inside the feature range)."""
    top = np.log2(max(CHECK_REACH))
    reach = np.where(rng.random(n) < 0.25, 0.0, 2.0 ** rng.uniform(-2.0, top, n))
    return check_windows(bundle, n=n, rng=rng, reach=reach)
