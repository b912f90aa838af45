"""The report writer: the suite's results as ``report.json`` (every field, NaN as null) and
``report.md`` (Markdown, one section per job of the suite).

The Markdown report is the header plus the sections of :data:`SECTIONS` in order, each a function
``results -> list of lines`` (a new benchmark adds its section there). A ``gpu_report.json`` in the
output folder (written by benchmarks/gpu.sh in its own run) is shown with its own date and device.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from benchmarks.cases import auto_driver, shapes_text


def jsonable(o):
    """`o` with numpy scalars as Python numbers, non-finite floats as None and keys as text."""
    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating, float)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def write_report(res: dict, out_dir: str | os.PathLike) -> Path:
    """Write OUT/report.json and OUT/report.md (attaching OUT/gpu_report.json when present); returns OUT."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gpu = out / "gpu_report.json"
    if gpu.exists():  # written by benchmarks/gpu.sh in its own run: shown with its own date and device
        try:
            res["gpu_report"] = json.loads(gpu.read_text())
        except ValueError:
            res["gpu_report"] = None
    (out / "report.json").write_text(json.dumps(jsonable(res), indent=2))
    (out / "report.md").write_text(render_report(res))
    return out


def _f(v, fmt="{:.2f}", dash="-"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return dash
    return fmt.format(v)


def _mib(b):
    return _f(None if b is None else b / 2**20, "{:,.0f}")


def _pct(frac):
    return _f(100 * frac if frac is not None else None, "{:.1f}")


def _peak_line(m: dict) -> str:
    pk = m.get("fma_peak") or {}
    if "gflops" not in pk:
        return f"fp32 FMA peak: not measured ({pk.get('error', 'not recorded')})."
    return (
        f"fp32 FMA peak of this CPU, measured at the start (`sonnet_jax.ops.onednn.fma_peak`: independent "
        f"{pk['isa']} FMA chains on {pk['threads']} threads): {pk['gflops']:.0f} GFLOP/s, the ceiling of any "
        "direct convolution."
    )


def _header(res: dict) -> list[str]:
    m = res["machine"]
    load0, load1 = (m.get("loadavg_start") or [None])[0], (m.get("loadavg_end") or [None])[0]
    cpu = m.get("cpu_line") or m["cpu"]
    return [
        f"# sonnet-jax benchmark report (`--size {res['size']}`)",
        "",
        (
            f"Measured {res['started']} in {_f(res.get('wall_s'), '{:.0f}')} s on {m['cpus_usable']} of "
            f"{m['cpus']} CPUs ({cpu}, {_f(m['mem_total_gib'], '{:.0f}')} GiB), jax {m['jax']} "
            f"({m['backend']}), Python {m['python']}; load average at start "
            f"{_f(load0, '{:.1f}')}, at end {_f(load1, '{:.1f}')}; "
            f"GLIBC_TUNABLES={m.get('glibc_tunables', '')!r} (sonnet_jax/hostenv.py)."
        ),
        _peak_line(m),
        (
            "Every figure below was measured in this run (medians of repeated calls after a warm-up); on a shared "
            "machine absolute times drift, so compare the ratios, which were measured side by side."
        ),
        "",
    ]


def _headline(res: dict) -> list[str]:
    roof = res["roofline_gflops"]
    h = res.get("headline", {})
    L = ["## Headline", ""]
    if h.get("vs_keras"):
        for x in h["vs_keras"]:
            L.append(
                f"- **vs Keras 3/TF, one fold after another** ({x['model']}, {x['shapes']} shapes): "
                f"**{x['ratio']:.2f}x** the reference's fold-windows/s with the trainer (best: {x['best']}); "
                f"sequential trainer alone {x['sequential_ratio']:.2f}x"
                + (
                    f"; with the other epoch driver ({x['best_any']}) {x['best_any_ratio']:.2f}x"
                    if x["best_any"] != x["best"]
                    else ""
                )
                + "."
            )
    else:
        L.append("- vs Keras 3/TF: **not measured** (see Missing parts).")
    for x in h.get("vmap_vs_sequential", []):
        L.append(
            f"- **vmap over K={x['K']} folds vs sequential** ({x['model']}, {x['shapes']}): "
            f"**{_f(x['ratio'])}x** fold-windows/s"
            + (
                " (paired: the sequential case timed right after each call, median of the per-call ratios)."
                if x.get("method") == "paired"
                else "."
            )
        )
    for x in h.get("loop_vs_scan", []):
        L.append(
            f"- **epoch driver {x['driver']} vs the default {x['default']}** ({x['label']}): "
            f"**{_f(x['ratio'])}x** fold-windows/s (same step, same shapes)."
        )
    for x in h.get("roofline", []):
        L.append(
            f"- **roofline** ({x['model']}, {x['shapes']}): {_f(x['gflops'], '{:.1f}')} GFLOP/s useful "
            f"= **{_pct(x['fraction'])} %** of the "
            f"{roof:.1f} GFLOP/s matmul roofline (best: {x['best']})."
        )
    L.append("")
    return L


def _loso(res: dict) -> list[str]:
    L = [
        "## Training throughput: one LOSO epoch call",
        "",
        (
            "Synthetic random windows; one `Engine.run_epoch` call (S steps for K fold slots). "
            "Sequential = one fold's epoch call; K folds take K calls, so its fold-windows/s holds for any K. "
            "Driver = the trainer's epoch driver (`exec.epoch_driver`): scan = the whole epoch in one "
            "program, loop = the jitted step called once per batch; rows marked forced override the default "
            f"of this backend ({auto_driver()}) as a side-by-side check. vs sequential (vmap rows) = per-fold time "
            "of the sequential case with the same model, shapes and driver, which is timed again right after "
            "each of this row's calls (paired, so both see the same machine load), over this row's per-fold "
            "time, median over the calls; > 1: batching the folds is faster. "
            f"Shapes: {shapes_text()}. A quick epoch has about 29 steps per fold, a paper one about 55: S here is "
            "a few steps of it. GFLOP/s: XLA cost-analysis flops of one single-fold step x K x S / time (useful work, "
            "the same for both strategies). Memory: XLA's planned temp bytes of the epoch program plus 3x the train "
            'state (per fold chunk), and the process peak RSS during the case. Strategy "remat M" = '
            "`exec.remat=M` (the SoNNET blocks recomputed in the backward pass): beside the rows without it, what "
            "a fold's memory costs in step time."
        ),
        "",
        (
            "| model | shapes | strategy | driver | K | chunk | S | s / call | fold-windows/s | vs sequential | "
            "vs Keras | compile s | XLA MiB / chunk | peak RSS MiB | GFLOP/s | % roofline |"
        ),
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res["loso"]:
        c = r["case"]
        K = c["folds"] if c["strategy"] == "vmap" else 1
        forced = "" if c.get("driver", "auto") == "auto" else " (forced)"
        remat = f", remat {c['remat']}" if c.get("remat", "off") != "off" else ""  # exec.remat
        lead = (
            f"| {c['model']} | {c['shapes']} | {c['strategy']}{remat} | {r.get('driver', c.get('driver'))}{forced} | "
            f"{K} | "
        )
        if "fold_windows_per_s" not in r:
            note = r.get("error") or (
                f"compile only ({_f(r.get('xla_gflop_per_step'), '{:.0f}')} GFLOP per step"
                + (f"; {r['memory_note']}" if r.get("memory_note") else "")
                + ")"
                if c.get("compile_only")
                else ""
            )
            L.append(
                lead + f"{r.get('chunk', '')} | {c['steps']} | {note} | | | | "
                f"{_f(r.get('compile_s'), '{:.1f}')} | {_mib(r.get('xla_epoch_bytes'))} | "
                f"{_mib(r.get('peak_rss_bytes'))} | | |"
            )
            continue
        L.append(
            lead + f"{r['chunk']} | {c['steps']} | {r['call_median_s']:.2f} | {r['fold_windows_per_s']:.1f} | "
            f"{_f(r.get('vs_sequential'), '{:.2f}x')} | {_f(r.get('vs_keras'), '{:.2f}x')} | "
            f"{r['compile_s']:.1f} | {_mib(r['xla_epoch_bytes'])} | {_mib(r['peak_rss_bytes'])} | "
            f"{_f(r.get('useful_gflop_per_s'), '{:.2f}')} | {_pct(r.get('roofline_fraction'))} |"
        )
    L.append("")
    return L


def _compile_growth(res: dict) -> list[str]:
    L = ["## Compile time against the number of folds", ""]
    if not res.get("compile_growth"):
        return L + ["(fewer than two K measured for any model)", ""]
    L += ["| model | shapes | sequential | vmap compile s by K | K_max / K_min |", "|---|---|---:|---|---:|"]
    for x in res["compile_growth"]:
        by = ", ".join(f"K={k}: {v:.1f}" for k, v in x["by_k"].items())
        L.append(f"| {x['model']} | {x['shapes']} | {_f(x['sequential_s'], '{:.1f}')} | {by} | {x['growth']:.2f}x |")
    return L + [
        "",
        (
            "One compile per (model, shapes, K); the sequential strategy compiles once for any number of "
            "folds. A K_max / K_min near 1 means compile time does not grow with the folds. Conv formulation "
            f'(`conv_impl="auto"` on this backend): `{res["machine"].get("conv_impl_auto", "?")}`.'
        ),
        "",
    ]


def _keras(res: dict) -> list[str]:
    L = ["## Keras 3 / TensorFlow reference (one fold after another)", ""]
    if not res["keras"]:
        return L + ["Not measured (see Missing parts).", ""]
    L += [
        (
            "| model | shapes | S | B | s / epoch (fit) | windows/s | first fit s (trace) | GFLOP/s | % roofline "
            "| params |"
        ),
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k in res["keras"]:
        c = k["case"]
        L.append(
            f"| {c['model']} | {c['shapes']} | {c['steps']} | {k['batch']} | {k['epoch_s']:.2f} | "
            f"{k['windows_per_s']:.1f} | {k['first_fit_s']:.1f} | {_f(k.get('useful_gflop_per_s'))} | "
            f"{_pct(k.get('roofline_fraction'))} | {k['params']:,} |"
        )
    return L + [
        "",
        (
            f"Keras {res['keras'][0]['keras']}, `model.fit(epochs=1)` on S x B windows, `jit_compile=False` "
            "(the reference trained without XLA); same layer sizes (benchmarks/keras_ref.py)."
        ),
        "",
    ]


def _demo(res: dict) -> list[str]:
    L = ["## End-to-end demo", ""]
    d = res.get("demo")
    if not d:
        return L + ["Not run in this report.", ""]
    L += [
        (
            f"`run_demo(preset={d['preset']!r})`, models {', '.join(d['models'])}: **{d['wall_s']:.1f} s** wall "
            f"(synthetic data generation, window cache, LOSO of each model, report). {d['note']}."
        ),
        "",
        "| model | compile s | train s | evaluate s | total s | fold-windows trained |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for mname, t in d["per_model"].items():
        L.append(
            f"| {mname} | {_f(t.get('compile_seconds'), '{:.1f}')} | {_f(t.get('train_seconds'), '{:.1f}')} | "
            f"{_f(t.get('evaluate_seconds'), '{:.1f}')} | {_f(t.get('total_seconds'), '{:.1f}')} | "
            f"{t.get('fold_windows_trained', '-')} |"
        )
    return L + [""]


def _roofline(res: dict) -> list[str]:
    return [
        "## Machine roofline",
        "",
        (
            f"fp32 2048 x 2048 matmul under jax.jit: **{_f(res['roofline_gflops'], '{:.1f}')} GFLOP/s** (median of 3 "
            "best-of-5 measurements, benchmarks/bench_models.py `matmul_roofline`)."
        ),
        "",
    ]


def _missing(res: dict) -> list[str]:
    L = ["## Missing parts", ""]
    miss = list(res["skipped"])
    ks = res.get("keras_status")
    if ks:
        for mod in ("tensorflow", "keras", "tcn"):
            if not ks.get(mod):
                miss.insert(0, {"label": f"{mod} (optional, [keras] extra)", "why": ks.get(f"{mod}_error", "missing")})
    if not miss and not res["errors"]:
        L.append("None: every planned case ran.")
    for s in miss:
        L.append(f"- {s['label']}: {s['why']}")
    for e in res["errors"]:
        L.append(f"- ERROR {e['label']}: {e['error']}")
    return L + [""]


def _gpu(res: dict) -> list[str]:
    L = ["## GPU (benchmarks/gpu.sh)", ""]
    g = res.get("gpu_report")
    if not g:
        return L + [
            (
                "Not measured: no GPU on this machine; run `bash benchmarks/gpu.sh` on one (it writes "
                "benchmarks/gpu_report.json, which this report then shows with its own date and device)."
            ),
            "",
        ]
    L += [
        (
            f"From `benchmarks/gpu_report.json`, written by `benchmarks/gpu.sh` on {g.get('started')} on "
            f"{g.get('device')} (jax {g.get('jax')}), **not in this run**: Triplet-SoNNET w={g['model']['w']:g}, "
            f"T={g['frames']}, F={g['features']}, B={g['batch']}, {g['folds']} folds x {g['steps']} steps."
        ),
        "",
        "| precision | chunk | epoch s | fold-windows/s | TFLOP/s | peak TFLOP/s | % of peak | compile s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in g.get("runs", []):
        extra = " (extrapolated)" if r.get("extrapolated") else ""
        L.append(
            f"| {r['precision']} | {r['chunk']} | {r['epoch_s']:.1f}{extra} "
            f"| {r['fold_windows_per_s']:,.0f} | {r['tflops']:.1f} | {_f(r.get('peak_tflops'), '{:g}')} | "
            f"{_pct(r.get('peak_fraction'))} | {r['compile_s']:.1f} |"
        )
    if g.get("agreement"):
        a = g["agreement"]
        L.append(
            f"\n{a['other']} vs {a['reference']}: per-fold epoch loss within "
            f"{100 * a['max_rel_loss_diff']:.2f} %, decisions agree on {100 * a['decision_agreement']:.2f} % "
            "of held-out windows."
        )
    return L + [""]


# the report's sections, in order (each: results -> Markdown lines)
def _latency(res: dict) -> list[str]:
    out = ["## Robot-side latency: one window, one thread (benchmarks/bench_latency.py)", ""]
    if res.get("latency"):
        from benchmarks.bench_latency import render as render_latency

        return out + [render_latency(res["latency"]), ""]
    return out + ["Not measured in this report (see Missing parts).", ""]


def _paper_scale(res: dict) -> list[str]:
    from benchmarks.paper_scale import paper_scale_section

    return paper_scale_section(res)


def _winograd(res: dict) -> list[str]:
    out = ["## Winograd convolutions at the paper window (benchmarks/bench_winograd.py)", ""]
    if res.get("winograd"):
        from benchmarks.bench_winograd import render as render_winograd

        return out + [render_winograd(res["winograd"]), ""]
    return out + ["Not measured in this report (see Missing parts).", ""]


SECTIONS = (
    _headline,
    _loso,
    _compile_growth,
    _keras,
    _paper_scale,
    _demo,
    _latency,
    _winograd,
    _roofline,
    _missing,
    _gpu,
)


def render_report(res: dict) -> str:
    L = _header(res)
    for section in SECTIONS:
        L += section(res)
    return "\n".join(L)
