"""The paper's findings are judged by a paired test: a two-sided Wilcoxon signed-rank test over the
per-session score pairs (the sweep report's test), with three outcomes, and p printed."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from scipy.stats import wilcoxon

from sonnet_jax.eval import findings as F
from sonnet_jax.eval import report as R
from sonnet_jax.eval import stats as S
from sonnet_jax.eval.metrics import METRIC_NAMES
from sonnet_jax.eval.stats import wilcoxon_p

SESSIONS = [f"{i:02d}" for i in range(1, 13)]


def _pairs(diffs, base=0.6):
    """Per-session scores {session: score} of a and b with a - b = diffs (b varies by session)."""
    rng = np.random.default_rng(1)
    b = base + rng.uniform(-0.1, 0.1, len(diffs))
    ids = SESSIONS[: len(diffs)]
    return dict(zip(ids, b + np.asarray(diffs, float))), dict(zip(ids, b))


def test_three_outcomes_from_constructed_pairs():
    up = [0.05, 0.08, 0.02, 0.11, 0.04, 0.07, 0.03, 0.09, 0.06, 0.01]
    a, b = _pairs(up)
    v = S.paired_verdict(a, b)
    assert v["outcome"] == "reproduced" and v["n"] == 10 and v["p"] < 0.05 and v["diff"] > 0
    assert v["p"] == pytest.approx(wilcoxon(list(a.values()), list(b.values())).pvalue)
    a, b = _pairs([-d for d in up])
    v = S.paired_verdict(a, b)
    assert v["outcome"] == "reversed" and v["p"] < 0.05 and v["diff"] < 0
    # a mean gap in the paper's direction that the sessions do not support
    a, b = _pairs([0.30, -0.02, 0.03, -0.04, 0.01, -0.05, 0.02, -0.01, 0.04, -0.03])
    v = S.paired_verdict(a, b)
    assert v["diff"] > 0 and v["p"] >= 0.05 and v["outcome"] == "not distinguishable"


def test_pairing_follows_the_session_ids_not_the_order():
    up = [0.05, 0.08, 0.02, 0.11, 0.04, 0.07, 0.03, 0.09]
    a, b = _pairs(up)
    shuffled = dict(reversed(list(b.items())))
    assert S.paired_verdict(a, shuffled) == S.paired_verdict(a, b)
    # a session only one side has is left out of the pairs
    v = S.paired_verdict({**a, "99": 0.0}, b)
    assert v["n"] == len(up) and v["outcome"] == "reproduced"


def test_ties_and_zero_differences_do_not_crash():
    # equal |differences| (ties) and zero differences (dropped, scipy zero_method "wilcox")
    a, b = _pairs([0.05, 0.05, 0.05, 0.0, 0.0, 0.05, 0.05, 0.05, 0.05, 0.05])
    v = S.paired_verdict(a, b)
    assert v["outcome"] == "reproduced" and 0 < v["p"] < 0.05
    assert v["p"] == pytest.approx(wilcoxon(list(a.values()), list(b.values()), zero_method="wilcox").pvalue)
    v = S.paired_verdict(*_pairs([0.0] * 8))  # every pair equal: nothing to tell apart
    assert v["outcome"] == "not distinguishable" and v["p"] == 1.0
    # Always Feed's nMCC is 0.5 in every session: a constant side is fine
    same = dict.fromkeys(SESSIONS[:8], 0.5)
    assert S.paired_verdict(same, dict(same))["outcome"] == "not distinguishable"
    assert S.paired_verdict({**same, "01": 0.7}, same)["outcome"] == "not distinguishable"  # one non-zero pair


def test_fewer_sessions_than_a_test_needs():
    a, b = _pairs([0.1, 0.2, 0.15, 0.12, 0.3])  # 5 sessions all one way: exact p = 2/32 = 0.0625
    v = S.paired_verdict(a, b)
    assert v["outcome"] == "not distinguishable" and v["p"] == pytest.approx(0.0625)
    assert "fewer than 6 sessions cannot reach p < 0.05" in F._p_text(v)
    a6, b6 = _pairs([0.1, 0.2, 0.15, 0.12, 0.3, 0.11])  # 6 sessions: 2/64 < 0.05
    assert S.paired_verdict(a6, b6)["outcome"] == "reproduced"
    v = S.paired_verdict({"01": 0.9}, {"01": 0.1})
    assert v["n"] == 1 and math.isnan(v["p"]) and v["outcome"] == "not distinguishable"
    assert F._p_text(v) == "no test: 1 paired session"
    v = S.paired_verdict({"01": 0.9}, {"02": 0.1})
    assert v["n"] == 0 and v["outcome"] == "not distinguishable" and math.isnan(v["diff"])
    assert math.isnan(wilcoxon_p([0.5], [0.6])) and wilcoxon_p([0.5, 0.6], [0.5, 0.6]) == 1.0


def test_one_sided_p_of_the_shared_test():
    a, b = _pairs([0.05, 0.08, 0.02, 0.11, 0.04, 0.07, 0.03, 0.09])
    xa, xb = list(a.values()), list(b.values())
    assert wilcoxon_p(xa, xb, "greater") == pytest.approx(wilcoxon(xa, xb, alternative="greater").pvalue)
    assert wilcoxon_p(xa, xb, "greater") < 0.05 < wilcoxon_p(xa, xb, "less")


# --------------------------------------------------------------------------- the report's lines


def _run_dir(root, model, nmcc, acc):
    """A finished run directory whose per-session nMCC / accuracy are the given lists."""
    d = root / model
    d.mkdir(parents=True)
    ids = SESSIONS[: len(nmcc)]
    per = [
        {"session": s, **dict.fromkeys(METRIC_NAMES, 0.5), "accuracy": ac, "nmcc": nm}
        for s, nm, ac in zip(ids, nmcc, acc)
    ]
    summary = {
        "folds": len(ids),
        "mean": {**dict.fromkeys(METRIC_NAMES, 0.5), "accuracy": float(np.mean(acc)), "nmcc": float(np.mean(nmcc))},
        "std": {**dict.fromkeys(METRIC_NAMES, 0.0), "nmcc": float(np.std(nmcc))},
        "per_fold": per,
    }
    (d / "summary.json").write_text(json.dumps(summary))
    from sonnet_jax.presets import resolve

    run, _ = resolve("quick", model)
    (d / "config.json").write_text(json.dumps({"format": "sonnet-jax-run/1", "run": run.to_dict()}))
    pd.DataFrame({"session": ids, "epochs": [3] * len(ids)}).to_csv(d / "per_fold.csv", index=False)
    return d


def test_report_lines_carry_the_outcome_and_p(tmp_path):
    rng = np.random.default_rng(0)
    base = 0.65 + rng.uniform(-0.1, 0.1, 10)
    up = np.array([0.05, 0.08, 0.02, 0.11, 0.04, 0.07, 0.03, 0.09, 0.06, 0.01])
    noise = np.array([0.30, -0.02, 0.03, -0.04, 0.01, -0.05, 0.02, -0.01, 0.04, -0.03])
    acc = np.full(10, 0.8)
    runs = [
        _run_dir(tmp_path, "always-feed", np.full(10, 0.5), np.full(10, 0.95)),  # above every neural model
        _run_dir(tmp_path, "svm", base, acc),
        _run_dir(tmp_path, "triplet-tcn", base + noise, acc + up),
        _run_dir(tmp_path, "triplet-sonnet", base + noise + up, acc),
        _run_dir(tmp_path, "couplet-sonnet", base + noise - up, acc),
        _run_dir(tmp_path, "couplet-tcn", base + noise - up / 2, acc),
    ]
    text = R.report_runs(runs)
    found = {k: next(t for t in text.splitlines() if t.startswith(f"- {claim}")) for k, claim, _ in F.PAPER_FINDINGS}
    assert "Wilcoxon" in text.split("- ")[0]  # the heading names the test
    # Triplet-SoNNET is above each rival session by session
    assert ": reproduced (against each: " in found["best-nmcc"] and found["best-nmcc"].count("Wilcoxon p = ") == 5
    assert ": reproduced (" in found["triplet-couplet"]
    # SoNNET above TCN for the Triplets, below it for the Couplets: reversed
    assert ": reversed (" in found["sonnet-tcn"]
    p = wilcoxon(base + noise - up, base + noise - up / 2).pvalue  # Couplet-SoNNET vs Couplet-TCN: a loss
    assert f"p = {p:.2g}" in found["sonnet-tcn"]
    # SVM vs Always Feed: the outcome and p of the paired test
    svm = S.paired_verdict(dict(zip(SESSIONS, base)), dict.fromkeys(SESSIONS[:10], 0.5))
    assert found["svm-nmcc"].startswith(
        f"- the linear SVM beats Always Feed in nMCC (paper 0.64 vs 0.5): {svm['outcome']} ("
    )
    assert f"p = {svm['p']:.2g} over 10 sessions" in found["svm-nmcc"]
    # every neural model's accuracy below Always Feed's in every session
    assert ": reversed (" in found["neural-accuracy"] and found["neural-accuracy"].count("Wilcoxon p = ") == 4


def test_the_report_of_too_few_sessions_is_not_distinguishable(tmp_path):
    runs = [
        _run_dir(tmp_path, "triplet-sonnet", [0.8, 0.7, 0.75], [0.9] * 3),
        _run_dir(tmp_path, "triplet-tcn", [0.6, 0.5, 0.55], [0.8] * 3),
    ]
    line = next(t for t in R.report_runs(runs).splitlines() if t.startswith("- Triplet-SoNNET has the best nMCC"))
    assert ": not distinguishable (" in line and "over 3 sessions; fewer than 6 sessions" in line


def test_report_line_names_the_reference_behaviours_each_run_reproduces():
    """The line beside Table 2 reads each run's own settings: a reference-as-ran TCN shows the TCN
    switches on for that model, a default SoNNET none, and every switch is named either way."""
    from sonnet_jax.presets import AS_RAN, AS_RAN_DOC, resolve

    def fake(preset, model, sets=()):
        return {"config": {"model": model, "run": resolve(preset, model, sets)[0].to_dict()}}

    line = R.as_ran_line([fake("quick", "triplet-sonnet"), fake("quick", "svm")])
    assert "none is on in these runs" in line
    assert all(AS_RAN_DOC[k] in line for part in AS_RAN.values() for k in part)
    line = R.as_ran_line([fake("reference-as-ran", "triplet-tcn"), fake("reference", "couplet-sonnet")])
    on, off = line.split("; off: ")
    for k in [*AS_RAN["common"], *AS_RAN["tcn"]]:
        assert f"`{k}`: Triplet-TCN)" in on, k
    assert AS_RAN_DOC["data.bite_alignment"] in off and "Couplet-SoNNET" not in line
    # one switch alone, on a SoNNET
    line = R.as_ran_line([fake("reference", "couplet-sonnet", {"data.bite_alignment": "reference"})])
    assert "(`data.bite_alignment`: Couplet-SoNNET)" in line.split("; off: ")[0]
    assert AS_RAN_DOC["train.validation"] in line.split("; off: ")[1]


# --------------------------------------------------------------------------- what the terminal prints


def _table2_rows(lines: list[str]) -> set[int]:
    """Indices of the Table 2 block's lines (its header, rule and rows): the one exemption from the limit."""
    start = next(i for i, t in enumerate(lines) if t.startswith("| model | folds |") and "paper:" in t)
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("|"))
    return set(range(start, end))


@pytest.mark.slow
def test_terminal_report_is_a_short_table_and_the_details_are_in_the_full_one(tmp_path):
    rng = np.random.default_rng(1)
    base = 0.6 + rng.uniform(-0.1, 0.1, 10)
    up = np.linspace(0.01, 0.1, 10)
    acc = np.full(10, 0.8)
    runs = [
        _run_dir(tmp_path, "always-feed", np.full(10, 0.5), np.full(10, 0.9)),
        _run_dir(tmp_path, "svm", base, acc),
        _run_dir(tmp_path, "triplet-tcn", base + up, acc),
        _run_dir(tmp_path, "triplet-sonnet", base + 2 * up, acc),
        _run_dir(tmp_path, "couplet-sonnet", base + up / 2, acc),
        _run_dir(tmp_path, "couplet-tcn", base - up, acc),
    ]
    short, full = R.build_report(runs, details="DETAILS.md")
    assert full == R.report_runs(runs)
    lines = short.splitlines()
    exempt = _table2_rows(lines)
    assert len(exempt) == 2 + 6
    assert [t for i, t in enumerate(lines) if i not in exempt and len(t) >= R.LINE_LIMIT] == []
    assert max(len(t) for t in full.splitlines()) > 300  # the full findings (pairwise tests, AUC) stay there
    head = next(t for t in lines if t.startswith("| finding "))
    assert [c.strip() for c in head.strip("|").split("|")] == ["finding", "paper", "here", "paired p", "verdict"]
    rows = {
        t.split("|")[1].strip(): [c.strip() for c in t.strip("|").split("|")]
        for t in lines[lines.index(head) + 2 :]
        if t.startswith("|")
    }
    # Triplet-SoNNET above every rival in every session: reproduced; its p against Triplet-TCN, the next
    best = rows["Triplet-SoNNET has the best nMCC"]
    v = S.paired_verdict(dict(zip(SESSIONS, base + 2 * up)), dict(zip(SESSIONS, base + up)))
    assert best[1:] == [
        "0.77 vs 0.72",
        f"{np.mean(base + 2 * up):.3f} vs {np.mean(base + up):.3f}",
        F.p_short(v),
        "reproduced",
    ]
    assert rows["SoNNET beats TCN, nMCC: Couplet"][4] == "reproduced"
    assert rows["linear SVM beats Always Feed, nMCC"][4] == "reproduced"
    assert rows["neural beat Always Feed, accuracy"][4] == "reversed"
    assert lines[-2:] == ["The details (every paired test, AUC, parameter counts, epochs run):", "  DETAILS.md"]
    # what the terminal leaves out is in the full report: every finding's line with its pairwise tests
    for _, claim, _ in F.PAPER_FINDINGS:
        assert any(t.startswith(f"- {claim}: ") for t in full.splitlines())
        assert not any(t.startswith(f"- {claim}") for t in lines)


def test_report_command_prints_the_short_report_and_writes_the_details(tmp_path, capsys):
    from sonnet_jax.cli import main

    acc = np.full(8, 0.8)
    runs = [
        _run_dir(tmp_path, "always-feed", np.full(8, 0.5), acc),
        _run_dir(tmp_path, "svm", np.linspace(0.5, 0.7, 8), acc),
    ]
    assert main(["report", *map(str, runs)]) == 0
    out = capsys.readouterr().out.splitlines()
    exempt = _table2_rows(out)
    assert [t for i, t in enumerate(out) if i not in exempt and len(t) >= R.LINE_LIMIT] == []
    md = (tmp_path / "report.md").read_text()
    assert md == R.report_runs(runs) + "\n" and out[-1].endswith(str(tmp_path / "report.md"))
    line = next(t for t in md.splitlines() if t.startswith("- the linear SVM beats Always Feed in nMCC"))
    assert "Wilcoxon p = " in line and line not in out


@pytest.mark.slow
def test_demo_prints_short_lines_and_writes_the_details(tmp_path, monkeypatch, capsys):
    """`sonnet-jax demo` (tiny preset, two baselines and Triplet-SoNNET): every line it prints is under
    the limit but Table 2's rows; the findings' details and the reference line are in report.md."""
    from sonnet_jax.cli import main

    monkeypatch.chdir(tmp_path)  # the demo's data_cache/ goes here
    models = "always-feed,svm,triplet-sonnet"
    assert main(["demo", "--preset", "tiny", "--models", models, "--out", "runs/demo", "--quiet"]) == 0
    out = capsys.readouterr().out.splitlines()
    exempt = _table2_rows(out)
    assert len(exempt) == 2 + 3 + 3  # three models, three audit rows
    assert [t for i, t in enumerate(out) if i not in exempt and len(t) >= R.LINE_LIMIT] == []
    assert any(t.startswith("| Triplet-SoNNET has the best nMCC ") for t in out)
    md = (tmp_path / "runs" / "demo" / "report.md").read_text().splitlines()
    assert any(t.startswith("- Triplet-SoNNET has the best nMCC") and "Wilcoxon" in t for t in md)
    assert any(t.startswith("The reference code's hidden behaviours") for t in md)
    assert not any(t.startswith("The reference code's hidden behaviours") for t in out)
    assert "  runs/demo/report.md" in out
