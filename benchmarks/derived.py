"""Figures derived from the measured cases, added to the suite's results in place: per-case ratios
(vs sequential, vs Keras, vs the default epoch driver), useful GFLOP/s and roofline fractions, the
compile-time growth with K, and the headline.

Fields added: on each timed ``loso`` row ``useful_gflop_per_s``, ``roofline_fraction``,
``vs_sequential`` with ``vs_sequential_method`` ("paired" | "separate runs" | None), ``vs_keras``
and, for a forced driver, ``vs_default_driver``; on each ``keras`` row ``useful_gflop_per_s`` and
``roofline_fraction``; top level ``compile_growth`` (list) and ``headline`` (dict of lists:
``vs_keras``, ``vmap_vs_sequential``, ``roofline``, ``loop_vs_scan``).
"""

from __future__ import annotations

import numpy as np


def add_derived(res: dict) -> None:
    """Ratios (vs sequential, vs Keras), useful GFLOP/s and roofline fractions, compile growth, headline."""
    roof = res["roofline_gflops"] or float("nan")
    ok = [r for r in res["loso"] if "fold_windows_per_s" in r]
    scan = [r for r in ok if r["case"].get("driver", "auto") == "auto"]  # the trainer as it runs by default
    seq = {(r["case"]["model"], r["case"]["shapes"]): r for r in scan if r["case"]["strategy"] == "sequential"}
    ker = {(r["case"]["model"], r["case"]["shapes"]): r for r in res["keras"]}
    one = {}
    for r in ok:  # single-fold step flops: the useful work per fold and step (same for both strategies)
        key = (r["case"]["model"], r["case"]["shapes"])
        if r["case"]["strategy"] == "sequential" or (r["case"]["folds"] == 1 and key not in one):
            one[key] = r["xla_gflop_per_step"]
    for r in ok:
        c = r["case"]
        key = (c["model"], c["shapes"])
        K = c["folds"] if c["strategy"] == "vmap" else 1
        g1 = one.get(key, float("nan"))
        r["useful_gflop_per_s"] = g1 * K * c["steps"] / r["epoch_s"]
        r["roofline_fraction"] = r["useful_gflop_per_s"] / roof
        s = seq.get(key)
        paired = r.get("paired_seq_call_s")
        if paired and c["strategy"] == "vmap" and len(paired) == len(r["call_s"]):
            # the sequential twin timed right after each call: per-fold time ratio, median over rounds
            per_fold = [t * r["n_chunks"] / K for t in r["call_s"]]
            r["vs_sequential"] = float(np.median([p / v for p, v in zip(paired, per_fold)]))
            r["vs_sequential_method"] = "paired"
        else:
            r["vs_sequential"] = r["fold_windows_per_s"] / s["fold_windows_per_s"] if s else None
            r["vs_sequential_method"] = "separate runs" if s else None
        k = ker.get(key)
        r["vs_keras"] = r["fold_windows_per_s"] / k["windows_per_s"] if k else None
    for k in res["keras"]:
        g1 = one.get((k["case"]["model"], k["case"]["shapes"]), float("nan"))
        k["useful_gflop_per_s"] = g1 * k["windows_per_s"] / k["batch"]
        k["roofline_fraction"] = k["useful_gflop_per_s"] / roof

    # compile seconds against K, per (model, shapes, strategy)
    comp = []
    for key in dict.fromkeys((r["case"]["model"], r["case"]["shapes"]) for r in scan):
        rows = sorted(
            (r for r in scan if (r["case"]["model"], r["case"]["shapes"]) == key and r["case"]["strategy"] == "vmap"),
            key=lambda r: r["case"]["folds"],
        )
        s = seq.get(key)
        if len(rows) >= 2:
            comp.append(
                {
                    "model": key[0],
                    "shapes": key[1],
                    "sequential_s": s["compile_s"] if s else None,
                    "by_k": {r["case"]["folds"]: r["compile_s"] for r in rows},
                    "growth": rows[-1]["compile_s"] / rows[0]["compile_s"],
                    "k_range": [rows[0]["case"]["folds"], rows[-1]["case"]["folds"]],
                }
            )
    res["compile_growth"] = comp

    head = {"vs_keras": [], "vmap_vs_sequential": [], "roofline": [], "loop_vs_scan": []}
    for r in ok:
        c = r["case"]
        if c.get("driver", "auto") != "auto":
            twin = next(
                (
                    q
                    for q in scan
                    if q["case"]["model"] == c["model"]
                    and q["case"]["shapes"] == c["shapes"]
                    and q["case"]["strategy"] == c["strategy"]
                    and q["case"]["folds"] == c["folds"]
                ),
                None,
            )
            if twin and twin.get("driver") != r.get("driver"):
                r["vs_default_driver"] = r["fold_windows_per_s"] / twin["fold_windows_per_s"]
                head["loop_vs_scan"].append(
                    {
                        "label": r["label"],
                        "driver": r.get("driver"),
                        "default": twin.get("driver"),
                        "ratio": r["vs_default_driver"],
                    }
                )
    for key, s in seq.items():
        vm = [r for r in scan if (r["case"]["model"], r["case"]["shapes"]) == key and r["case"]["strategy"] == "vmap"]
        loops = [
            r
            for r in ok
            if (r["case"]["model"], r["case"]["shapes"]) == key and r["case"].get("driver", "auto") != "auto"
        ]
        best_trainer = max([s] + vm, key=lambda r: r["fold_windows_per_s"])
        best = max([s] + vm + loops, key=lambda r: r["fold_windows_per_s"])
        if vm:
            top = max(vm, key=lambda r: r["case"]["folds"])
            head["vmap_vs_sequential"].append(
                {
                    "model": key[0],
                    "shapes": key[1],
                    "K": top["case"]["folds"],
                    "ratio": top["vs_sequential"],
                    "method": top.get("vs_sequential_method"),
                }
            )
        k = ker.get(key)
        if k:
            head["vs_keras"].append(
                {
                    "model": key[0],
                    "shapes": key[1],
                    "best": best_trainer["label"],
                    "ratio": best_trainer["fold_windows_per_s"] / k["windows_per_s"],
                    "sequential_ratio": s["fold_windows_per_s"] / k["windows_per_s"],
                    "best_any": best["label"],
                    "best_any_ratio": best["fold_windows_per_s"] / k["windows_per_s"],
                }
            )
        head["roofline"].append(
            {
                "model": key[0],
                "shapes": key[1],
                "best": best["label"],
                "gflops": best["useful_gflop_per_s"],
                "fraction": best["roofline_fraction"],
            }
        )
    res["headline"] = head
