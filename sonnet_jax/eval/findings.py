"""The paper's findings, each checked by the paired test over test sessions (eval/stats.py):
one line per finding for report.md (findings, PAPER_FINDINGS), and the short rows the terminal
prints (finding_rows: finding, paper, here, paired p, verdict; one paired test a row)."""

from __future__ import annotations

import math

from sonnet_jax.eval.facts import with_reasons
from sonnet_jax.eval.paper import NEURAL, PAPER_TABLE2, paper_name, paper_row
from sonnet_jax.eval.stats import ALPHA, MIN_SESSIONS, paired_verdict

FINDING_COLUMNS = ("finding", "paper", "here", "p", "verdict")
FINDING_HEADS = ("finding", "paper", "here", "paired p", "verdict")


def _p_text(v: dict) -> str:
    if math.isnan(v["p"]):
        return f"no test: {v['n']} paired session{'s' if v['n'] != 1 else ''}"
    few = f"; fewer than {MIN_SESSIONS} sessions cannot reach p < {ALPHA:g}" if v["n"] < MIN_SESSIONS else ""
    return f"Wilcoxon p = {v['p']:.2g} over {v['n']} sessions{few}"


def _combine(outcomes) -> str:
    """A finding of several paired claims: reproduced when all are, reversed when any is."""
    outcomes = list(outcomes)
    if all(o == "reproduced" for o in outcomes):
        return "reproduced"
    return "reversed" if "reversed" in outcomes else "not distinguishable"


def _scores(f: dict, metric: str) -> dict:
    return f.get("sessions", {}).get(metric, {})


def _beats(facts, a, b, metric):
    """(outcome, text) for the claim "a beats b in metric", by the paired test over sessions
    (paired_verdict); None where either is not measured."""
    if a not in facts or b not in facts:
        return None
    va, vb = facts[a][metric], facts[b][metric]
    v = paired_verdict(_scores(facts[a], metric), _scores(facts[b], metric))
    text = f"{paper_name(a)} {va:.3f} vs {paper_name(b)} {vb:.3f}, {_p_text(v)}"
    if v["outcome"] != "reproduced":
        extra = []
        auc_a, auc_b = facts[a].get("auc", math.nan), facts[b].get("auc", math.nan)
        if not (math.isnan(auc_a) or math.isnan(auc_b)):
            extra.append(
                f"AUC {auc_a:.3f} vs {auc_b:.3f}"
                + (" (the ranking agrees with the paper; the 0.5 threshold does not)" if auc_a > auc_b else "")
            )
        extra += [t for t in (with_reasons(a, facts[a]),) if t]
        text += "".join(f"; {t}" for t in extra)
    return v["outcome"], text


def _finding_best_nmcc(facts):
    if "triplet-sonnet" not in facts:
        return None
    rivals = sorted((m for m in facts if m != "triplet-sonnet" and m in PAPER_TABLE2), key=lambda m: -facts[m]["nmcc"])
    if not rivals:
        return None
    res = [_beats(facts, "triplet-sonnet", m, "nmcc") for m in rivals]
    return _combine(o for o, _ in res), "against each: " + " | ".join(t for _, t in res)


def _finding_neural_accuracy(facts):
    if "always-feed" not in facts:
        return None
    neural = [m for m in NEURAL if m in facts]
    if not neural:
        return None
    base = facts["always-feed"]["accuracy"]
    parts, outcomes = [], []
    for m in neural:
        f = facts[m]
        v = paired_verdict(_scores(f, "accuracy"), _scores(facts["always-feed"], "accuracy"))
        outcomes.append(v["outcome"])
        extra = [_p_text(v)]
        if v["outcome"] != "reproduced":
            extra += [f"predicts {f['pred_pos_rate']:.0%} positive"] if "pred_pos_rate" in f else []
            if not math.isnan(f.get("auc", math.nan)):
                extra.append(f"AUC {f['auc']:.3f}")
        parts.append(f"{paper_name(m)} {f['accuracy']:.3f} ({', '.join(extra)})")
    rate = facts["always-feed"].get("test_pos_rate")
    cws = sorted({str(facts[m].get("class_weight")) for m in neural})
    return _combine(outcomes), (
        f"Always Feed {base:.3f}"
        + (f", {rate:.0%} of test windows positive" if rate else "")
        + f"; {'; '.join(parts)}; class_weight {'/'.join(cws)}"
    )


def _finding_pairs(facts, pairs):
    res = [r for r in (_beats(facts, a, b, "nmcc") for a, b in pairs) if r is not None]
    if not res:
        return None
    return _combine(o for o, _ in res), " | ".join(t for _, t in res) + (
        "" if len(res) == len(pairs) else " (one pair not measured)"
    )


# (key, the paper's finding, function of {model: facts} -> (outcome, text) or None = not measured)
PAPER_FINDINGS = (
    ("best-nmcc", "Triplet-SoNNET has the best nMCC (paper 0.77; next Triplet-TCN 0.72)", _finding_best_nmcc),
    (
        "neural-accuracy",
        "the neural models beat Always Feed in accuracy (paper 0.73-0.82 vs 0.72)",
        _finding_neural_accuracy,
    ),
    (
        "triplet-couplet",
        "Triplet beats Couplet in nMCC, for SoNNET (0.77 vs 0.66) and TCN (0.72 vs 0.55)",
        lambda f: _finding_pairs(f, [("triplet-sonnet", "couplet-sonnet"), ("triplet-tcn", "couplet-tcn")]),
    ),
    (
        "sonnet-tcn",
        "SoNNET beats TCN in nMCC, Triplet (0.77 vs 0.72) and Couplet (0.66 vs 0.55)",
        lambda f: _finding_pairs(f, [("triplet-sonnet", "triplet-tcn"), ("couplet-sonnet", "couplet-tcn")]),
    ),
    (
        "svm-nmcc",
        "the linear SVM beats Always Feed in nMCC (paper 0.64 vs 0.5)",
        lambda f: _beats(f, "svm", "always-feed", "nmcc"),
    ),
)


def findings(facts: dict[str, dict], audit: dict[str, dict] | None = None) -> list[str]:
    """One line per paper finding: reproduced / not distinguishable / reversed by the paired test over
    test sessions (paired_verdict), with p and the measured reasons, or not measured; then, given an
    audit, which models the bite features alone match."""
    lines = []
    for _, claim, fn in PAPER_FINDINGS:
        r = fn(facts)
        if r is None:
            lines.append(f"- {claim}: not measured (model missing)")
        else:
            outcome, text = r
            lines.append(f"- {claim}: {outcome} ({text})")
    if audit and "bite-boosting" in audit:
        a = audit["bite-boosting"]["mean"]["nmcc"]
        at_or_below = [m for m in facts if m in PAPER_TABLE2 and m != "always-feed" and facts[m]["nmcc"] <= a]
        lines.append(
            f"- label placement: the bite features alone (bite-boosting) reach nMCC {a:.3f}; "
            + (
                f"at or below it: {', '.join(paper_name(m) for m in at_or_below)}"
                if at_or_below
                else "every measured model is above it"
            )
        )
    return lines


def p_short(v: dict) -> str:
    """A paired verdict's p as a table cell: "<0.001", two significant digits, or "—" (no test)."""
    if math.isnan(v["p"]):
        return "—"
    return "<0.001" if v["p"] < 0.001 else f"{v['p']:.2g}"


def _pair_row(facts, label: str, a: str, b: str, metric: str = "nmcc") -> dict:
    """One finding-table row for the claim "a beats b in metric": the paper's pair, the measured
    pair, the paired test's p and outcome (paired_verdict)."""
    pa, pb = paper_row(a), paper_row(b)
    row = {"finding": label, "paper": f"{pa[metric]:g} vs {pb[metric]:g}" if pa and pb else "—"}
    if a not in facts or b not in facts:
        return {**row, "here": "not measured", "p": "—", "verdict": "—"}
    v = paired_verdict(_scores(facts[a], metric), _scores(facts[b], metric))
    here = f"{facts[a][metric]:.3f} vs {facts[b][metric]:.3f}"
    return {**row, "here": here, "p": p_short(v), "verdict": v["outcome"], "n": v["n"]}


def finding_rows(facts: dict[str, dict], audit: dict[str, dict] | None = None) -> tuple[list[dict], list[str]]:
    """The paper's findings as short rows {finding, paper, here, p, verdict} (one paired test a row;
    a finding of two pairs has a row per pair), and the notes that the rows need."""
    rows, notes = [], []
    rivals = sorted((m for m in facts if m != "triplet-sonnet" and m in PAPER_TABLE2), key=lambda m: -facts[m]["nmcc"])
    if "triplet-sonnet" in facts and rivals:
        paper_next = max((m for m in PAPER_TABLE2 if m != "triplet-sonnet"), key=lambda m: PAPER_TABLE2[m][4])
        r = _pair_row(facts, "Triplet-SoNNET has the best nMCC", "triplet-sonnet", rivals[0])
        r["paper"] = _pair_row({}, "", "triplet-sonnet", paper_next)["paper"]
        r["verdict"] = _finding_best_nmcc(facts)[0]
        rows.append(r)
        notes.append(
            f"best nMCC: here and p against the strongest rival ({paper_name(rivals[0])}; "
            f"paper: {paper_name(paper_next)}); the verdict covers every rival."
        )
    else:
        rows.append(_pair_row(facts, "Triplet-SoNNET has the best nMCC", "triplet-sonnet", "triplet-tcn"))
    neural = [m for m in NEURAL if m in facts]
    acc = [PAPER_TABLE2[m][0] for m in NEURAL if m in PAPER_TABLE2]
    row = {
        "finding": "neural beat Always Feed, accuracy",
        "paper": f"{min(acc):g}-{max(acc):g} vs {PAPER_TABLE2['always-feed'][0]:g}",
    }
    if neural and "always-feed" in facts:
        vs = [paired_verdict(_scores(facts[m], "accuracy"), _scores(facts["always-feed"], "accuracy")) for m in neural]
        got = [facts[m]["accuracy"] for m in neural]
        ps = [v["p"] for v in vs if not math.isnan(v["p"])]
        row["here"] = f"{min(got):.3f}-{max(got):.3f} vs {facts['always-feed']['accuracy']:.3f}"
        row["p"] = ("≤ " + p_short({"p": max(ps)}).lstrip("<")) if len(ps) > 1 else (p_short(vs[0]))
        row["verdict"] = _combine(v["outcome"] for v in vs)
        if len(neural) > 1:
            notes.append(f"neural accuracy: the range over {len(neural)} models; p the largest of their tests.")
    else:
        row.update(here="not measured", p="—", verdict="—")
    rows.append(row)
    for name, a, b in (
        ("Triplet beats Couplet, nMCC: SoNNET", "triplet-sonnet", "couplet-sonnet"),
        ("Triplet beats Couplet, nMCC: TCN", "triplet-tcn", "couplet-tcn"),
        ("SoNNET beats TCN, nMCC: Triplet", "triplet-sonnet", "triplet-tcn"),
        ("SoNNET beats TCN, nMCC: Couplet", "couplet-sonnet", "couplet-tcn"),
        ("linear SVM beats Always Feed, nMCC", "svm", "always-feed"),
    ):
        rows.append(_pair_row(facts, name, a, b))
    if audit and "bite-boosting" in audit:
        a = audit["bite-boosting"]["mean"]["nmcc"]
        trained = [m for m in facts if m in PAPER_TABLE2 and m != "always-feed"]
        below = [m for m in trained if facts[m]["nmcc"] <= a]
        rows.append(
            {
                "finding": "bite features alone (audit), nMCC",
                "paper": "—",
                "here": f"{a:.3f}",
                "p": "—",
                "verdict": f"≥ {len(below)} of {len(trained)} models",
            }
        )
    n = sorted({r["n"] for r in rows if "n" in r})
    if n:
        notes.insert(0, f"p: two-sided Wilcoxon signed-rank test over {'/'.join(map(str, n))} paired test sessions.")
    if audit and "bite-boosting" in audit:
        notes.append("bite features alone: how many trained models its nMCC reaches or passes (docs/audit.md).")
    return rows, notes
