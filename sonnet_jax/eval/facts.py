"""The measured facts of a finished run that explain its operating point and training (run_facts):
parameter counts against the paper's widths, epochs run against the cap, the share of test windows
predicted positive, AUC; and the ones that depart from the paper's setting (reasons)."""

from __future__ import annotations

import math

import pandas as pd
from sklearn.metrics import roc_auc_score

from sonnet_jax.config import RunConfig
from sonnet_jax.eval.paper import NEURAL, paper_name
from sonnet_jax.models.registry import abstract_variables, model_config, param_count
from sonnet_jax.spec import FeatureSpec


def _param_counts(cfg: dict) -> tuple[int, int] | None:
    """(trainable parameters at the run's model config, at the paper preset's widths on the run's
    inputs), or None."""
    if not cfg.get("run") or not cfg.get("feature_spec"):
        return None
    try:
        spec = FeatureSpec.from_dict(cfg["feature_spec"])
        mcfg = RunConfig.from_dict(cfg["run"]).model
        paper = model_config(mcfg.name, "paper")
        return param_count(abstract_variables(mcfg, spec)), param_count(abstract_variables(paper, spec))
    except (KeyError, TypeError, ValueError):
        return None


def _session_auc(pred) -> float:
    """Mean over test sessions of the ROC AUC of the predicted probability (sessions with one class skipped)."""
    aucs = [
        roc_auc_score(g["label"], g["probability"]) for _, g in pred.groupby("session") if g["label"].nunique() == 2
    ]
    return float(sum(aucs) / len(aucs)) if aucs else float("nan")


def run_facts(run: dict) -> dict:
    """Measured facts of a finished run that explain its operating point and training:
    params / paper_params (neural models), epochs_mean / folds_at_cap / max_epochs, pred_pos_rate
    and test_pos_rate (shares of test windows predicted positive / labelled positive, pooled over
    sessions), auc (threshold-free, mean over sessions), class_weight, preset."""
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
        out.append(f"| {paper_name(m)} | {params} | {ep} | {rate} | {auc} |")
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


def with_reasons(model: str, f: dict) -> str:
    r = reasons(f)
    return f"{paper_name(model)}: " + ", ".join(r) if r else ""
