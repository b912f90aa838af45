"""Paper-style Markdown tables and plots from run directories, beside the paper's own numbers.

`report_runs` prints, for finished `loso` run directories:
- the Table 2 layout: each measured row (mean ± std over test sessions) with the paper's row
  beside it (PAPER_TABLE2, the one place the paper's numbers live), and, given a shortcut audit
  (sonnet_jax.eval.audit), the bite-features-only rows below them;
- one line per finding of the paper (PAPER_FINDINGS): reproduced, not distinguishable or reversed
  by a two-sided Wilcoxon signed-rank test over the per-session score pairs (p < 0.05 in the
  paper's direction / p >= 0.05 / p < 0.05 against it; paired_verdict), with p; where it is not
  reproduced, the measured facts that bear on it (model width against the paper's, epochs run
  against the cap, the share of test windows predicted positive against the share that is positive, threshold-free AUC);
- the Table 1 layout for ablation runs.

`build_report` also returns what a terminal prints (the demo, `sonnet-jax report`): Table 2 and the
findings as a short table (finding_rows: finding, paper, here, paired p, verdict; one paired test a
row), every line but Table 2's rows under LINE_LIMIT characters, and the path of the full report.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from sonnet_jax.eval.metrics import METRIC_NAMES

PAPER_NAMES = {
    "always-feed": "Always Feed",
    "svm": "Linear SVM (SGD)",
    "logistic-sgd": "Logistic regression (SGD)",
    "triplet-tcn": "Triplet-TCN",
    "triplet-sonnet": "Triplet-SoNNET",
    "couplet-tcn": "Couplet-TCN",
    "couplet-sonnet": "Couplet-SoNNET",
}
TABLE2_ORDER = ("always-feed", "svm", "logistic-sgd", "triplet-tcn", "triplet-sonnet", "couplet-tcn", "couplet-sonnet")
NEURAL = ("triplet-tcn", "triplet-sonnet", "couplet-tcn", "couplet-sonnet")
HEAD = ("Accuracy", "Precision", "Recall", "F1", "nMCC")
ABLATION_NAMES = {
    "": "all features",
    "speaking": "- speaking status",
    "gaze": "- gaze and head pose",
    "body_face": "- body and face",
    "bite": "- bite features",
}

# The paper's Table 2 ("Model comparison on LOSO cross-validation over 29 sessions"): mean over test
# sessions of accuracy, precision, recall, F1, nMCC. Its "Linear SVM (SGD)" row is keyed "svm".
PAPER_TABLE2_SOURCE = "the paper's Table 2 (LOSO over 29 sessions)"
PAPER_TABLE2 = {
    "always-feed": (0.72, 0.72, 1.0, 0.83, 0.5),
    "svm": (0.68, 0.82, 0.77, 0.74, 0.64),
    "triplet-tcn": (0.82, 0.82, 0.96, 0.88, 0.72),
    "triplet-sonnet": (0.82, 0.86, 0.87, 0.86, 0.77),
    "couplet-tcn": (0.73, 0.73, 0.98, 0.83, 0.55),
    "couplet-sonnet": (0.76, 0.78, 0.96, 0.85, 0.66),
}
AUDIT_NAMES = {
    "always-feed": "Always Feed (audit folds)",
    "bite-logistic": "bite-logistic (bite features only)",
    "bite-boosting": "bite-boosting (bite features only)",
}


def paper_row(model: str) -> dict[str, float] | None:
    """The paper's Table 2 row of `model` as {metric: value}, or None where the paper has none."""
    row = PAPER_TABLE2.get(model)
    return None if row is None else dict(zip(METRIC_NAMES, row))


def summary_table(rows: dict[str, dict]) -> str:
    """Markdown table: one row per name, mean +- std over folds of each metric."""
    out = ["| model | folds | " + " | ".join(HEAD) + " |", "|---|---|" + "---|" * len(HEAD)]
    for name, s in rows.items():
        cells = [f"{s['mean'][m]:.3f} ± {s['std'][m]:.3f}" for m in METRIC_NAMES]
        out.append(f"| {name} | {s['folds']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def audit_table(audit: dict[str, dict]) -> str:
    """The shortcut audit as a Markdown table (sonnet_jax.eval.audit's {model: summary})."""
    return summary_table({AUDIT_NAMES.get(m, m): s for m, s in audit.items()})


def _paper_cell(model: str | None) -> str:
    row = paper_row(model) if model else None
    return " / ".join(f"{row[m]:g}" for m in METRIC_NAMES) if row else "—"


def table2(runs: list[dict], audit: dict[str, dict] | None = None) -> str:
    """Measured Table 2 rows, each with the paper's row beside it; then the audit's rows."""
    out = [
        "| model | folds | " + " | ".join(HEAD) + " | paper: " + " / ".join(HEAD) + " |",
        "|---|---|" + "---|" * (len(HEAD) + 1),
    ]

    def row(name, s, model):
        cells = [f"{s['mean'][m]:.3f} ± {s['std'][m]:.3f}" for m in METRIC_NAMES]
        out.append(f"| {name} | {s['folds']} | " + " | ".join(cells) + f" | {_paper_cell(model)} |")

    for r in runs:
        row(_label(r), r["summary"], r["config"].get("model"))
    for m, s in (audit or {}).items():
        row(AUDIT_NAMES.get(m, m), s, None)
    return "\n".join(out)


def _setting(run: dict, dotted: str):
    section, key = dotted.split(".")
    return run.get(section, {}).get(key)


def as_ran_line(runs: list[dict]) -> str:
    """One line: which of the reference code's hidden behaviours (presets.AS_RAN) these runs
    reproduce, per model kind, and where each is measured."""
    from sonnet_jax.presets import AS_RAN, AS_RAN_DOC, as_ran_settings

    on: dict[str, list[str]] = {}
    for r in runs:
        run = r["config"].get("run") or {}
        for k, v in as_ran_settings(r["config"].get("model", "")).items():
            if _setting(run, k) == v:
                on.setdefault(k, []).append(PAPER_NAMES.get(r["config"]["model"], r["config"]["model"]))
    every = list(dict.fromkeys(k for part in AS_RAN.values() for k in part))
    off = [AS_RAN_DOC[k] for k in every if k not in on]
    have = [f"{AS_RAN_DOC[k]} (`{k}`: {', '.join(on[k])})" for k in every if k in on]
    return (
        'The reference code\'s hidden behaviours (README "Differences from the reference pipeline"; '
        "`--preset reference-as-ran` turns all on, `sweeps/errata.toml` measures each, docs/audit.md): "
        + (f"on in these runs: {'; '.join(have)}" if have else "none is on in these runs")
        + (f"; off: {', '.join(off)}." if off else ".")
    )


def load_run(path: Path) -> dict:
    path = Path(path)
    if not (path / "summary.json").exists():
        raise ValueError(f"{path}: no summary.json (not a finished run directory)")
    cfg = json.loads((path / "config.json").read_text()) if (path / "config.json").exists() else {}
    run = cfg.get("run", {})
    # the paper's ablations a run makes ("face" alone is the small presets' speed setting, not one)
    ablation = sorted(set(run.get("data", {}).get("drop", [])) & {"speaking", "gaze", "body_face", "bite"})
    view = {"model": run.get("model", {}).get("name", path.name), "drop": ablation}
    return {"path": path, "config": {**cfg, **view}, "summary": json.loads((path / "summary.json").read_text())}


def _label(run: dict) -> str:
    cfg = run["config"]
    model = cfg.get("model", run["path"].name)
    name = PAPER_NAMES.get(model, model)
    drop = ",".join(cfg.get("drop", []))
    return f"{name} ({ABLATION_NAMES.get(drop, '- ' + drop)})" if drop else name


# --------------------------------------------------------------------------- measured facts of a run


def _param_counts(cfg: dict) -> tuple[int, int] | None:
    """(trainable parameters at the run's model config, at the paper preset's widths on the run's
    inputs), or None."""
    if not cfg.get("run") or not cfg.get("feature_spec"):
        return None
    try:
        from sonnet_jax.config import RunConfig
        from sonnet_jax.models.registry import abstract_variables, model_config, param_count
        from sonnet_jax.spec import FeatureSpec

        spec = FeatureSpec.from_dict(cfg["feature_spec"])
        mcfg = RunConfig.from_dict(cfg["run"]).model
        paper = model_config(mcfg.name, "paper")
        return param_count(abstract_variables(mcfg, spec)), param_count(abstract_variables(paper, spec))
    except (KeyError, TypeError, ValueError):
        return None


def _session_auc(pred) -> float:
    """Mean over test sessions of the ROC AUC of the predicted probability (sessions with one class skipped)."""
    from sklearn.metrics import roc_auc_score

    aucs = [
        roc_auc_score(g["label"], g["probability"]) for _, g in pred.groupby("session") if g["label"].nunique() == 2
    ]
    return float(sum(aucs) / len(aucs)) if aucs else float("nan")


def run_facts(run: dict) -> dict:
    """Measured facts of a finished run that explain its operating point and training:
    params / paper_params (neural models), epochs_mean / folds_at_cap / max_epochs, pred_pos_rate
    and test_pos_rate (shares of test windows predicted positive / labelled positive, pooled over
    sessions), auc (threshold-free, mean over sessions), class_weight, preset."""
    import pandas as pd

    cfg = run["config"]
    tc = cfg.get("run", {}).get("train") or {}
    neural = cfg.get("model") in NEURAL  # the baselines ignore the trainer's class weighting
    facts = {
        "model": cfg.get("model"),
        "class_weight": tc.get("class_weight") if neural else None,
        "max_epochs": tc.get("max_epochs"),
        "nmcc": run["summary"]["mean"]["nmcc"],
        "nmcc_std": run["summary"]["std"]["nmcc"],
        "accuracy": run["summary"]["mean"]["accuracy"],
        "sessions": {  # per-session scores, the pairs of the verdicts' paired tests
            m: {str(r["session"]): r[m] for r in run["summary"].get("per_fold", []) if "session" in r}
            for m in ("nmcc", "accuracy")
        },
    }
    pc = _param_counts(cfg) if neural else None
    if pc:
        facts["params"], facts["paper_params"] = pc
    pf_path, pr_path = run["path"] / "per_fold.csv", run["path"] / "predictions.csv"
    if pf_path.exists():
        pf = pd.read_csv(pf_path, dtype={"session": str})
        if "epochs" in pf.columns and facts["max_epochs"]:
            facts["epochs_mean"] = float(pf["epochs"].mean())
            facts["folds_at_cap"] = int((pf["epochs"] >= facts["max_epochs"]).sum())
            facts["n_folds"] = len(pf)
    if pr_path.exists():
        pr = pd.read_csv(pr_path, dtype={"session": str})
        facts["pred_pos_rate"] = float((pr["probability"] >= 0.5).mean())
        facts["test_pos_rate"] = float(pr["label"].mean())
        if cfg.get("model") != "always-feed":
            facts["auc"] = _session_auc(pr)
    return facts


def _name(model: str) -> str:
    return PAPER_NAMES.get(model, model)


def facts_table(facts: dict[str, dict]) -> str:
    """Markdown table of the measured facts of each run (run_facts)."""
    out = [
        (
            "| model | trainable params (paper widths, same inputs) | epochs run (cap; folds at cap) "
            "| predicted positive / positive | AUC |"
        ),
        "|---|---|---|---|---|",
    ]
    for m, f in facts.items():
        params = f"{f['params']:,} ({f['paper_params']:,})" if "params" in f else "—"
        ep = (
            f"{f['epochs_mean']:.1f} ({f['max_epochs']}; {f['folds_at_cap']}/{f['n_folds']})"
            if "epochs_mean" in f
            else "—"
        )
        cw = f", class_weight={f['class_weight']}" if f.get("class_weight") not in (None, "none") else ""
        rate = f"{f['pred_pos_rate']:.0%} / {f['test_pos_rate']:.0%}{cw}" if "pred_pos_rate" in f else "—"
        auc = f"{f['auc']:.3f}" if not math.isnan(f.get("auc", math.nan)) else "—"
        out.append(f"| {_name(m)} | {params} | {ep} | {rate} | {auc} |")
    return "\n".join(out)


def reasons(f: dict) -> list[str]:
    """The measured facts of one run that depart from the paper's setting (short phrases):
    fewer parameters than at the paper preset, most folds stopped by the epoch cap, an operating
    point 10 points or more away from the test positive rate."""
    out = []
    if f.get("params") and f.get("paper_params", 0) > f["params"]:
        out.append(
            f"{f['paper_params'] / f['params']:.0f}x fewer parameters than the paper's widths have on the same inputs"
        )
    if "folds_at_cap" in f and 2 * f["folds_at_cap"] >= f["n_folds"]:
        out.append(f"stopped by the {f['max_epochs']}-epoch cap in {f['folds_at_cap']}/{f['n_folds']} folds")
    if "pred_pos_rate" in f and abs(f["pred_pos_rate"] - f["test_pos_rate"]) >= 0.1:
        cw = f"; class_weight={f['class_weight']}" if f.get("class_weight") not in (None, "none") else ""
        out.append(
            f"predicts positive for {f['pred_pos_rate']:.0%} of test windows ({f['test_pos_rate']:.0%} "
            f"are positive{cw})"
        )
    return out


def _with_reasons(model: str, f: dict) -> str:
    r = reasons(f)
    return f"{_name(model)}: " + ", ".join(r) if r else ""


# --------------------------------------------------------------------------- the paper's findings


ALPHA = 0.05  # a finding is reproduced / reversed when its paired test's two-sided p is below this
MIN_SESSIONS = 6  # the exact two-sided signed-rank p of n pairs is at least 2 / 2**n: 0.0625 for n = 5


def paired_verdict(a: dict, b: dict) -> dict:
    """The verdict on a claim "a beats b" from per-session scores ({session: score}, paired over the
    sessions both have): the two-sided Wilcoxon signed-rank test (sweep.report.wilcoxon_p, zero
    differences dropped). outcome: "reproduced" (p < ALPHA, a above b), "reversed" (p < ALPHA, b above
    a) or "not distinguishable"; with p (NaN below 2 pairs), n (paired sessions), diff (mean a - b)."""
    from sonnet_jax.sweep.report import wilcoxon_p

    common = sorted(set(a) & set(b))
    xa, xb = [float(a[s]) for s in common], [float(b[s]) for s in common]
    p = wilcoxon_p(xa, xb) if common else math.nan
    outcome = "not distinguishable"
    if not math.isnan(p) and p < ALPHA:
        above = wilcoxon_p(xa, xb, "greater") < wilcoxon_p(xa, xb, "less")
        outcome = "reproduced" if above else "reversed"
    diff = sum(x - y for x, y in zip(xa, xb)) / len(common) if common else math.nan
    return {"outcome": outcome, "p": p, "n": len(common), "diff": diff}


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
    text = f"{_name(a)} {va:.3f} vs {_name(b)} {vb:.3f}, {_p_text(v)}"
    if v["outcome"] != "reproduced":
        extra = []
        auc_a, auc_b = facts[a].get("auc", math.nan), facts[b].get("auc", math.nan)
        if not (math.isnan(auc_a) or math.isnan(auc_b)):
            extra.append(
                f"AUC {auc_a:.3f} vs {auc_b:.3f}"
                + (" (the ranking agrees with the paper; the 0.5 threshold does not)" if auc_a > auc_b else "")
            )
        extra += [t for t in (_with_reasons(a, facts[a]),) if t]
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
        parts.append(f"{_name(m)} {f['accuracy']:.3f} ({', '.join(extra)})")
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
                f"at or below it: {', '.join(_name(m) for m in at_or_below)}"
                if at_or_below
                else "every measured model is above it"
            )
        )
    return lines


# --------------------------------------------------------------------------- the terminal's findings table


LINE_LIMIT = 120  # every line the terminal report prints but Table 2's rows is shorter than this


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
            f"best nMCC: here and p against the strongest rival ({_name(rivals[0])}; paper: {_name(paper_next)}); "
            "the verdict covers every rival."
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


def text_table(rows: list[dict], cols: tuple[str, ...], heads: tuple[str, ...]) -> str:
    """A Markdown table with its columns padded to their widths (readable as plain text)."""
    cells = [list(heads)] + [[str(r.get(c, "")) for c in cols] for r in rows]
    w = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    line = lambda row: "| " + " | ".join(x.ljust(w[i]) for i, x in enumerate(row)) + " |"  # noqa: E731
    return "\n".join([line(cells[0]), "|" + "|".join("-" * (x + 2) for x in w) + "|", *map(line, cells[1:])])


FINDING_COLUMNS = ("finding", "paper", "here", "p", "verdict")
FINDING_HEADS = ("finding", "paper", "here", "paired p", "verdict")


def report_runs(
    paths: list[Path], plot: str | None = None, title: str = "LOSO results", audit: dict[str, dict] | None = None
) -> str:
    """Markdown report of finished run directories (module docstring); `audit` is a shortcut audit
    ({model: summary}, sonnet_jax.eval.audit) printed beside Table 2 and used in the findings."""
    return build_report(paths, plot, title, audit)[1]


def build_report(
    paths: list[Path],
    plot: str | None = None,
    title: str = "LOSO results",
    audit: dict[str, dict] | None = None,
    details: str | None = None,
) -> tuple[str, str]:
    """(what the terminal prints, the full report). The terminal's: Table 2 and the findings as a short
    table (finding, paper, here, paired p, verdict), every line but Table 2's rows under LINE_LIMIT
    characters, and where the details are (``details``: the full report's path). The full report
    (report.md): everything, each finding with every pairwise comparison, AUC, parameter counts."""
    runs = [load_run(p) for p in paths]
    full = [r for r in runs if not r["config"].get("drop")]
    abl = [r for r in runs if r["config"].get("drop")]
    full.sort(
        key=lambda r: TABLE2_ORDER.index(r["config"].get("model")) if r["config"].get("model") in TABLE2_ORDER else 99
    )
    parts = [f"## {title}", ""]
    if full or audit:
        parts += [
            f"Table 2 layout (LOSO; mean ± std over test sessions), beside {PAPER_TABLE2_SOURCE}"
            + ("; the audit rows see the two bite features only" if audit else "")
            + ":",
            "",
            table2(full, audit),
            "",
            as_ran_line(full),
            "",
        ]
    facts = {r["config"]["model"]: run_facts(r) for r in full if r["config"].get("model") in TABLE2_ORDER}
    if any(m in PAPER_TABLE2 for m in facts):
        parts += [
            "The paper's findings, each checked by a two-sided Wilcoxon signed-rank test over the per-session "
            f"pairs (p < {ALPHA:g}: reproduced, or reversed when against the paper):",
            "",
            *findings(facts, audit),
            "",
            (
                "Measured facts of each run (predictions at threshold 0.5, pooled over test sessions; AUC "
                "threshold-free, mean over sessions):"
            ),
            "",
            facts_table(facts),
            "",
        ]
    short = [f"## {title}", ""]
    if full or audit:
        short += [
            "Table 2 (LOSO; mean ± std over test sessions), the paper's row on the right"
            + ("; audit rows: bite features only" if audit else "")
            + ":",
            "",
            table2(full, audit),
            "",
        ]
    if any(m in PAPER_TABLE2 for m in facts):
        rows, notes = finding_rows(facts, audit)
        short += [
            "The paper's findings (p < 0.05 in the paper's direction: reproduced; against it: reversed):",
            "",
            text_table(rows, FINDING_COLUMNS, FINDING_HEADS),
            "",
            *notes,
            "",
        ]
    if abl:
        base = [r for r in full if r["config"].get("model") == abl[0]["config"].get("model")]
        t1 = ["Table 1 layout (ablations):", "", summary_table({_label(r): r["summary"] for r in base + abl}), ""]
        parts += t1
        short += t1
    if plot:
        plot_per_fold(runs, plot)
        parts.append(f"Per-fold plot: {plot}")
        short.append(f"Per-fold plot: {plot}")
    if details:
        short += ["The details (every paired test, AUC, parameter counts, epochs run):", f"  {details}"]
    return "\n".join(short).rstrip(), "\n".join(parts)


def plot_per_fold(runs: list[dict], out: str, metrics=("accuracy", "f1", "nmcc")) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.6), squeeze=False)
    labels = [_label(r) for r in runs]
    for ax, m in zip(axes[0], metrics):
        data = [[f[m] for f in r["summary"]["per_fold"]] for r in runs]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=35, ha="right", fontsize=8)
        ax.set_title(m)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
