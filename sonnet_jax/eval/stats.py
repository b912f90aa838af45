"""The paired test behind every verdict: the Wilcoxon signed-rank test over per-session scores
(wilcoxon_p), and the verdict on a claim "a beats b" it gives (paired_verdict). The sweep report
(sweep/report.py) and the paper's findings (eval/findings.py) use the same test."""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.stats import wilcoxon


def wilcoxon_p(a, b, alternative: str = "two-sided") -> float:
    """Wilcoxon signed-rank p-value of paired per-session scores a vs b (scipy, zero_method "wilcox":
    zero differences are dropped; ties of |a - b| get the normal approximation's tie correction).
    `alternative` "greater" tests a > b, "less" a < b. 1.0 when every difference is zero (nothing to
    tell apart), NaN with fewer than 2 pairs. The sweep report's and the paper verdicts' one test."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) != len(b):
        raise ValueError(f"wilcoxon_p: {len(a)} and {len(b)} scores are not paired")
    d = a - b
    if len(d) < 2:
        return float("nan")
    if np.all(np.abs(d) < 1e-12):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return float(wilcoxon(a, b, zero_method="wilcox", alternative=alternative).pvalue)
        except ValueError:
            return float("nan")


ALPHA = 0.05  # a finding is reproduced / reversed when its paired test's two-sided p is below this
MIN_SESSIONS = 6  # the exact two-sided signed-rank p of n pairs is at least 2 / 2**n: 0.0625 for n = 5


def paired_verdict(a: dict, b: dict) -> dict:
    """The verdict on a claim "a beats b" from per-session scores ({session: score}, paired over the
    sessions both have): the two-sided Wilcoxon signed-rank test (wilcoxon_p, zero
    differences dropped). outcome: "reproduced" (p < ALPHA, a above b), "reversed" (p < ALPHA, b above
    a) or "not distinguishable"; with p (NaN below 2 pairs), n (paired sessions), diff (mean a - b)."""
    common = sorted(set(a) & set(b))
    xa, xb = [float(a[s]) for s in common], [float(b[s]) for s in common]
    p = wilcoxon_p(xa, xb) if common else math.nan
    outcome = "not distinguishable"
    if not math.isnan(p) and p < ALPHA:
        above = wilcoxon_p(xa, xb, "greater") < wilcoxon_p(xa, xb, "less")
        outcome = "reproduced" if above else "reversed"
    diff = sum(x - y for x, y in zip(xa, xb)) / len(common) if common else math.nan
    return {"outcome": outcome, "p": p, "n": len(common), "diff": diff}
