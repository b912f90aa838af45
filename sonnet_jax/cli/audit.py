"""`sonnet-jax audit`: the shortcut audit (bite-features-only models under LOSO; eval/audit.py)."""

from __future__ import annotations

from sonnet_jax.cli.common import csv_list


def cmd_audit(a) -> int:
    from sonnet_jax.eval.audit import audit_cache, audit_labels, write_audit
    from sonnet_jax.eval.report import audit_table

    if bool(a.cache) == bool(a.labels):
        raise SystemExit(
            "error: audit needs a window cache (sonnet-jax audit CACHE) or a label table "
            "(sonnet-jax audit --labels LABELS.csv), not both"
        )
    excl = csv_list(a.exclude_sessions)
    if a.cache:
        result = audit_cache(a.cache, exclude_sessions=excl, seed=a.seed)
        source = f"window cache {a.cache}"
    else:
        result = audit_labels(a.labels, exclude_sessions=excl, seed=a.seed)
        source = f"label table {a.labels} (bites approximated by its lifts)"
    if a.json:
        write_audit(result, a.json)
    print(
        f"Shortcut audit: bite features only, LOSO over {next(iter(result.values()))['folds']} test sessions; {source}"
    )
    print(audit_table(result))
    return 0


def register(sub) -> None:
    s = sub.add_parser(
        "audit",
        help="shortcut audit: how far the bite features alone predict the labels (LOSO)",
        description="Train bite-features-only models (always-feed, bite-logistic, bite-boosting) "
        "under the LOSO folds of `loso`, from a window cache's bite array or from a "
        "label table alone (its positives mark the lifts).",
    )
    s.add_argument("cache", nargs="?", help="window cache directory")
    s.add_argument(
        "--labels", help="label table CSV instead of a cache (Name, Session Number, Person Number, Start Frame, label)"
    )
    s.add_argument("--exclude-sessions", default="", help="sessions left out entirely (comma-separated, e.g. 09)")
    s.add_argument("--seed", type=int, default=0, help="random_state of the boosting model")
    s.add_argument("--json", help="write {model: summary} here (the layout of a loso summary.json)")
    s.set_defaults(fn=cmd_audit)
