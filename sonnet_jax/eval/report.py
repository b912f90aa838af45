"""Paper-style Markdown tables and plots from run directories."""
from __future__ import annotations

import json
from pathlib import Path

from sonnet_jax.eval.metrics import METRIC_NAMES

PAPER_NAMES = {"always-feed": "Always Feed", "svm": "Linear SVM (SGD)", "triplet-tcn": "Triplet-TCN",
               "triplet-sonnet": "Triplet-SoNNET", "couplet-tcn": "Couplet-TCN", "couplet-sonnet": "Couplet-SoNNET"}
TABLE2_ORDER = ("always-feed", "svm", "triplet-tcn", "triplet-sonnet", "couplet-tcn", "couplet-sonnet")
HEAD = ("Accuracy", "Precision", "Recall", "F1", "nMCC")
ABLATION_NAMES = {"": "all features", "speaking": "- speaking status", "gaze": "- gaze and head pose",
                  "body_face": "- body and face", "bite": "- bite features"}


def summary_table(rows: dict[str, dict]) -> str:
    """Markdown table: one row per name, mean +- std over folds of each metric."""
    out = ["| model | folds | " + " | ".join(HEAD) + " |", "|---|---|" + "---|" * len(HEAD)]
    for name, s in rows.items():
        cells = [f"{s['mean'][m]:.3f} ± {s['std'][m]:.3f}" for m in METRIC_NAMES]
        out.append(f"| {name} | {s['folds']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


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


def report_runs(paths: list[Path], plot: str | None = None, title: str = "LOSO results") -> str:
    runs = [load_run(p) for p in paths]
    full = [r for r in runs if not r["config"].get("drop")]
    abl = [r for r in runs if r["config"].get("drop")]
    full.sort(key=lambda r: TABLE2_ORDER.index(r["config"].get("model")) if r["config"].get("model") in TABLE2_ORDER else 99)
    parts = [f"## {title}", ""]
    if full:
        parts += ["Table 2 layout (LOSO; mean ± std over test sessions):", "",
                  summary_table({_label(r): r["summary"] for r in full}), ""]
    if abl:
        base = [r for r in full if r["config"].get("model") == abl[0]["config"].get("model")]
        parts += ["Table 1 layout (ablations):", "", summary_table({_label(r): r["summary"] for r in base + abl}), ""]
    if plot:
        plot_per_fold(runs, plot)
        parts.append(f"Per-fold plot: {plot}")
    return "\n".join(parts)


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
