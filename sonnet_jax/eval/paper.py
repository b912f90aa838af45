"""The paper's numbers and names, the one place they live: the model names of its tables, its Table 2
(PAPER_TABLE2) and the ablation and audit row names. eval/report.py, eval/findings.py and the sweep
report (sweep/report.py) read them from here."""

from __future__ import annotations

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


def paper_name(model: str) -> str:
    """The paper's name of `model` ("triplet-sonnet" -> "Triplet-SoNNET"), or `model` where it has none."""
    return PAPER_NAMES.get(model, model)
