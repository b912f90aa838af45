"""Paper-style Markdown tables and plots from run directories, beside the paper's own numbers.

`report_runs` prints, for finished `loso` run directories:
- the Table 2 layout: each measured row (mean ± std over test sessions) with the paper's row
  beside it (eval/paper.py's PAPER_TABLE2, the one place the paper's numbers live), and, given a shortcut audit
  (sonnet_jax.eval.audit), the bite-features-only rows below them;
- one line per finding of the paper (eval/findings.py's PAPER_FINDINGS): reproduced, not distinguishable or reversed
  by a two-sided Wilcoxon signed-rank test over the per-session score pairs (p < 0.05 in the
  paper's direction / p >= 0.05 / p < 0.05 against it; eval/stats.py's paired_verdict), with p; where
  it is not reproduced, the measured facts that bear on it (eval/facts.py: model width against the paper's, epochs run
  against the cap, the share of test windows predicted positive against the share that is positive, threshold-free AUC);
- the Table 1 layout for ablation runs.

`build_report` also returns what a terminal prints (the demo, `sonnet-jax report`): Table 2 and the
findings as a short table (finding_rows: finding, paper, here, paired p, verdict; one paired test a
row), every line but Table 2's rows under LINE_LIMIT characters, and the path of the full report.
"""

from __future__ import annotations

import json
from pathlib import Path

from sonnet_jax.eval.facts import facts_table, run_facts
from sonnet_jax.eval.findings import FINDING_COLUMNS, FINDING_HEADS, finding_rows, findings
from sonnet_jax.eval.metrics import METRIC_NAMES
from sonnet_jax.eval.paper import (
    ABLATION_NAMES,
    AUDIT_NAMES,
    PAPER_NAMES,
    PAPER_TABLE2,
    PAPER_TABLE2_SOURCE,
    TABLE2_ORDER,
    paper_row,
)
from sonnet_jax.eval.stats import ALPHA
from sonnet_jax.presets import AS_RAN, AS_RAN_DOC, as_ran_settings

HEAD = ("Accuracy", "Precision", "Recall", "F1", "nMCC")
LINE_LIMIT = 120  # every line the terminal report prints but Table 2's rows is shorter than this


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


def text_table(rows: list[dict], cols: tuple[str, ...], heads: tuple[str, ...]) -> str:
    """A Markdown table with its columns padded to their widths (readable as plain text)."""
    cells = [list(heads)] + [[str(r.get(c, "")) for c in cols] for r in rows]
    w = [max(len(row[i]) for row in cells) for i in range(len(cols))]
    line = lambda row: "| " + " | ".join(x.ljust(w[i]) for i, x in enumerate(row)) + " |"  # noqa: E731
    return "\n".join([line(cells[0]), "|" + "|".join("-" * (x + 2) for x in w) + "|", *map(line, cells[1:])])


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
