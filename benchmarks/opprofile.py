"""Where a compiled step's time goes, per XLA op, from a ``jax.profiler`` trace (bench_winograd.py
``--profile DIR``).

The XLA CPU runtime records one trace event per executed op (thunk), named as the op in the compiled
HLO. :func:`profile_compiled` runs a compiled executable under ``jax.profiler.trace`` (the trace
stays in the directory, for Perfetto / TensorBoard, beside the HLO text as ``hlo.txt``),
:func:`hlo_ops` reads each op's opcode, custom-call target and ``op_name`` metadata (the Flax layer
path: ``jvp(SoNNET)/bn_a1/...`` forward, ``transpose(jvp(SoNNET))/...`` backward) from the HLO text,
and :func:`breakdown` sums the op events per category ("3x3 conv, native Winograd", "batch norm",
"ReLU", ...) and per pass. Percentages are of the summed op time (ops on different threads can
overlap, so the sum can exceed the wall time, which is reported beside it).
"""

from __future__ import annotations

import glob
import gzip
import json
import os
import re
import time
from collections import defaultdict

_LINE = re.compile(r"^\s*(?:ROOT )?%?([^\s=]+) = (.*)$")
_OPCODE = re.compile(r"\s([a-z][\w\-]*)\(")
_TARGET = re.compile(r'custom_call_target="([^"]+)"')
_OP_NAME = re.compile(r'op_name="([^"]+)"')
_WINO_PASS = {
    "fwd": "forward",
    "bwd_data": "input gradient",
    "bwd_weights": "kernel gradient",
    "bwd": "input and kernel gradient, one call",
}


def hlo_ops(hlo_text: str) -> dict:
    """{op name: {"opcode", "target" (custom calls, else ""), "op_name" (metadata, else "")}} of HLO text."""
    ops = {}
    for line in hlo_text.splitlines():
        m = _LINE.match(line)
        if not m:
            continue
        rest = m.group(2)
        oc, t, on = _OPCODE.search(rest), _TARGET.search(rest), _OP_NAME.search(rest)
        ops[m.group(1)] = {
            "opcode": oc.group(1) if oc else "",
            "target": t.group(1) if t else "",
            "op_name": on.group(1) if on else "",
        }
    return ops


def pass_of(op_name: str) -> str:
    """ "backward" (a transposed jvp), "forward" (inside the model's jvp) or "update" (outside the model:
    loss, optimizer)."""
    if "transpose(" in op_name:
        return "backward"
    return "forward" if "jvp(" in op_name else "update"


def category(op: dict) -> str:
    """What an op is part of, from its custom-call target, opcode and Flax layer path."""
    t, name, oc = op["target"], op["op_name"], op["opcode"]
    if t.startswith("sonnet_winograd_"):
        return f"3x3 conv, native Winograd: {_WINO_PASS.get(t[len('sonnet_winograd_') :], t)}"
    if t.startswith("sonnet_bnrelu_"):
        return "batch norm + ReLU, native fused (sonnet_jax/ops/bnrelu.py)"
    if t.startswith("sonnet_conv1_"):
        return "1-channel 3x3 conv (a branch's first), native: forward with statistics, backward"
    if t.startswith("sonnet_onednn_conv_"):
        return "other convs (strided, 1x1), oneDNN's handlers (the native strided kernels where they run)"
    if oc == "convolution":
        return "convs, XLA"
    if pass_of(name) == "update":
        return "loss and optimizer update"
    layer = re.findall(r"\w+", name)  # the path's names, out of jit( / jvp( / transpose( wrappers
    if any(p.startswith("bn_") for p in layer):
        return "batch norm"
    if any(p.startswith("dense") or p == "out" for p in layer):
        return "dense layers"
    if "relu" in name or oc in ("reduce-window", "select-and-scatter") or "reduce_window" in name:
        return "ReLU, max pools"
    if "select_n" in name:
        return "ReLU / pool gradients (selects)"
    if re.search(r"/(add|add_any)$", name):
        return "branch and gradient sums"
    return "other"


def trace_events(logdir: str) -> list:
    """The complete ("X") events of the newest Perfetto trace under ``logdir``."""
    paths = sorted(
        glob.glob(os.path.join(logdir, "**", "perfetto_trace.json.gz"), recursive=True), key=os.path.getmtime
    )
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {logdir}")
    with gzip.open(paths[-1], "rt") as f:
        d = json.load(f)
    ev = d["traceEvents"] if isinstance(d, dict) else d
    return [e for e in ev if e.get("ph") == "X" and "dur" in e]


def breakdown(events: list, ops: dict, steps: int = 1) -> list[dict]:
    """Rows {category, forward_ms, backward_ms, update_ms, ms, pct} per step, largest first: the
    events named as an op of ``ops`` (:func:`hlo_ops`), summed per category and pass."""
    acc = defaultdict(lambda: defaultdict(float))
    for e in events:
        op = ops.get(e["name"])
        if op is not None:
            acc[category(op)][pass_of(op["op_name"])] += e["dur"] / 1e3 / steps
    total = sum(sum(v.values()) for v in acc.values()) or float("nan")
    rows = []
    for cat, per in acc.items():
        ms = sum(per.values())
        row = {"category": cat, **{f"{p}_ms": per.get(p, 0.0) for p in ("forward", "backward", "update")}}
        rows.append({**row, "ms": ms, "pct": 100 * ms / total})
    return sorted(rows, key=lambda r: -r["ms"])


def _covered(spans) -> float:
    """The length of the union of (start, end) intervals."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def occupancy(events: list, ops: dict) -> dict:
    """How the traced ops fill the wall time from the first op's start to the last one's end: {"span_ms",
    "native_pct" (some native call, a ``sonnet_*`` custom call, running), "xla_only_pct" (only XLA's own ops),
    "idle_pct" (no op)}. The native calls are the step's chain (each block's conv, then its batch norm, forward
    and backward); XLA runs its ops beside them, so time with only XLA ops running is where the chain waits."""
    spans = [
        (e["ts"], e["ts"] + e["dur"], ops[e["name"]]["target"].startswith("sonnet_"))
        for e in events
        if e["name"] in ops
    ]
    if not spans:
        return {"span_ms": 0.0, "native_pct": float("nan"), "xla_only_pct": float("nan"), "idle_pct": float("nan")}
    span = max(b for _, b, _ in spans) - min(a for a, _, _ in spans)
    native = _covered([(a, b) for a, b, n in spans if n])
    busy = _covered([(a, b) for a, b, _ in spans])
    pct = lambda v: 100 * v / span if span else float("nan")  # noqa: E731
    return {
        "span_ms": span / 1e3,
        "native_pct": pct(native),
        "xla_only_pct": pct(busy - native),
        "idle_pct": pct(span - busy),
    }


def profile_compiled(compiled, run, logdir: str, steps: int = 1, per_call: int = 1) -> dict:
    """``run()`` (one call of ``compiled``, blocking, ``per_call`` training steps) ``steps`` times under
    ``jax.profiler.trace(logdir)``, after one untimed call (so the traced calls follow one of their own, as
    in training) -> {"logdir", "wall_s" (per step), "op_ms" (summed op time per step), "rows"
    (:func:`breakdown`, per step), "occupancy" (:func:`occupancy` of the traced calls)}."""
    import jax

    os.makedirs(logdir, exist_ok=True)
    run()
    with jax.profiler.trace(logdir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(steps):
            run()
        wall = (time.perf_counter() - t0) / (steps * per_call)
    hlo = compiled.as_text()
    with open(os.path.join(logdir, "hlo.txt"), "w") as f:  # the op names the trace's events refer to
        f.write(hlo)
    events, ops = trace_events(logdir), hlo_ops(hlo)
    rows = breakdown(events, ops, steps * per_call)
    return {
        "logdir": logdir,
        "wall_s": wall,
        "op_ms": sum(r["ms"] for r in rows),
        "rows": rows,
        "occupancy": occupancy(events, ops),
    }


def render(prof: dict, title: str, min_pct: float = 0.0) -> str:
    """A markdown table of :func:`profile_compiled`'s rows at or above ``min_pct`` % of the op time."""
    L = [
        f"{title}: {prof['wall_s']:.2f} s/step wall, {prof['op_ms'] / 1e3:.2f} s of op time per step "
        f"(trace: {prof['logdir']})",
    ]
    occ = prof.get("occupancy")
    if occ:
        L.append(
            f"Of the traced wall time: native calls running {occ['native_pct']:.0f} %, only XLA's ops "
            f"{occ['xla_only_pct']:.0f} %, no op {occ['idle_pct']:.0f} %."
        )
    L += [
        "",
        "| part of the step | forward ms | backward ms | update ms | ms | % of op time |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for r in prof["rows"]:
        if r["pct"] >= min_pct:
            L.append(
                f"| {r['category']} | {r['forward_ms']:.0f} | {r['backward_ms']:.0f} | {r['update_ms']:.0f} | "
                f"{r['ms']:.0f} | {r['pct']:.1f}% |"
            )
    return "\n".join(L)
