"""Reports over a sweep directory: the paper's table layouts (nested selection), the optimistic
best-on-test view, a gamma x lr heatmap, per-fold box plots and Wilcoxon signed-rank tests."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from sonnet_jax.eval.paper import ABLATION_NAMES, PAPER_NAMES, TABLE2_ORDER
from sonnet_jax.eval.report import summary_table
from sonnet_jax.eval.stats import wilcoxon_p
from sonnet_jax.io.tensorboard import TB_DIR, write_hparams
from sonnet_jax.sweep.results import is_sweep_dir, read_results
from sonnet_jax.sweep.select import best_on_test, nested_select, variant_columns

METRIC_LABEL = {"accuracy": "Accuracy", "precision": "Precision", "recall": "Recall", "f1": "F1", "nmcc": "nMCC"}


def _isnan(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or v == ""


def _fmt(v) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def variant_label(variant: dict, show: tuple[str, ...] | None = None, ablation: bool = False) -> str:
    """Paper name of the model, ablation suffix (with `ablation`, "all features" too), then the other
    axes in `show` (default: all set)."""
    model = variant.get("model", "?")
    name = PAPER_NAMES.get(model, model)
    drop = variant.get("drop", "")
    drop = "" if _isnan(drop) else str(drop).replace("+", ",")
    if drop or ablation:
        name = f"{name} ({ABLATION_NAMES.get(drop, '- ' + drop)})"
    extra = [
        f"{k} {_fmt(v)}"
        for k, v in variant.items()
        if k not in ("model", "drop") and not _isnan(v) and (show is None or k in show)
    ]
    return f"{name} [{', '.join(extra)}]" if extra else name


def _labels(items: dict, keys: list, ablation: bool = False) -> dict:
    """Labels naming only the axes (besides model and drop) that differ between the rows."""
    cols = {c for k in keys for c in items[k]["variant"]}
    vary = tuple(
        c
        for c in cols
        if len({str(items[k]["variant"].get(c)) for k in keys if not _isnan(items[k]["variant"].get(c))}) > 1
    )
    return {k: variant_label(items[k]["variant"], vary, ablation) for k in keys}


def paired_tests(selected: dict, keys: list, metric: str = "nmcc") -> tuple[object, dict]:
    """Best variant among `keys` (highest mean `metric`) and each one's Wilcoxon p-value against it,
    paired over the test sessions both have."""
    if not keys:
        return None, {}
    best = max(keys, key=lambda k: selected[k]["summary"]["mean"][metric])
    bf = {r["session"]: r[metric] for r in selected[best]["summary"]["per_fold"]}
    out = {}
    for k in keys:
        if k == best:
            out[k] = None
            continue
        f = {r["session"]: r[metric] for r in selected[k]["summary"]["per_fold"]}
        common = sorted(set(f) & set(bf))
        out[k] = wilcoxon_p([f[s] for s in common], [bf[s] for s in common])
    return best, out


def _chosen_text(ch: pd.DataFrame, over: list[str]) -> str:
    cols = [c for c in over if c in ch.columns and ch[c].notna().any()]
    if not cols:
        return "—"
    combos = ch[cols].apply(lambda r: ", ".join(_fmt(r[c]) for c in cols), axis=1).value_counts()
    txt = "; ".join(f"({k}) ×{n}" for k, n in combos.items())
    if (ch["selected_by"] == "grid-order").any():
        txt += " (no validation score: grid order)"
    return txt


def _with_columns(table: str, cols: list[list[str]], heads: list[str]) -> str:
    """Append columns to a summary_table (its rows in the same order)."""
    lines = table.split("\n")
    lines[0] += " " + " | ".join(heads) + " |"
    lines[1] += "---|" * len(heads)
    for i, cells in enumerate(cols):
        lines[2 + i] += " " + " | ".join(cells) + " |"
    return "\n".join(lines)


def _order(keys, selected):
    def k(key):
        v = selected[key]["variant"]
        m = v.get("model")
        return (TABLE2_ORDER.index(m) if m in TABLE2_ORDER else 99, str(v))

    return sorted(keys, key=k)


TEST_SELECTION = "TEST-SET SELECTION"


def points_validated_on_test(sweep_dir: Path) -> set[str]:
    """The names of the sweep's points whose runs validated on their test session
    (``train.validation = "test-session"`` in the run's config.json): their validation scores are test
    scores, so a selection over them is a selection on test data."""
    out = set()
    for cfg in sorted(Path(sweep_dir).glob("points/*/config.json")):
        try:
            train = json.loads(cfg.read_text())["run"]["train"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if isinstance(train, dict) and train.get("validation") == "test-session":
            out.add(cfg.parent.name)
    return out


def _nested_table(selected, keys, over, metric, ablation: bool = False, on_test: frozenset = frozenset()) -> str:
    best, ps = paired_tests(selected, keys, metric)
    lab = _labels(selected, keys, ablation)
    lab = {k: f"{v} — {TEST_SELECTION}" if k in on_test else v for k, v in lab.items()}
    table = summary_table({lab[k]: selected[k]["summary"] for k in keys})
    cells = [
        ["best" if ps[k] is None else ("—" if math.isnan(ps[k]) else f"{ps[k]:.3g}")]
        + ([_chosen_text(selected[k]["chosen"], over)] if over else [])
        for k in keys
    ]
    return _with_columns(
        table,
        cells,
        [f"p vs best ({METRIC_LABEL[metric]}, Wilcoxon)"]
        + (["chosen (" + ", ".join(over) + ") per fold"] if over else []),
    )


def report_sweep(
    sweep_dir: str | Path,
    *,
    criterion: str | None = None,
    metric: str | None = None,
    plots: bool = True,
    write: bool = True,
) -> str:
    """Markdown report of a sweep directory; with `plots`, writes heatmap_gamma_lr.png and
    per_fold_box.png next to results.csv (and report.md with `write`)."""
    sweep_dir = Path(sweep_dir)
    if not is_sweep_dir(sweep_dir):
        raise ValueError(f"{sweep_dir}: not a sweep directory (no sweep.json and points/)")
    meta = json.loads((sweep_dir / "sweep.json").read_text())
    sel = meta.get("select", {})
    criterion = criterion or sel.get("criterion", "val_loss")
    metric = metric or sel.get("metric", "nmcc")
    over = list(sel.get("over", ["gamma", "lr"]))
    df = read_results(sweep_dir)
    n_points = df["point"].nunique() if len(df) else 0
    parts = [f"## Sweep {meta.get('name', sweep_dir.name)} ({meta.get('preset')} preset)", ""]
    if meta.get("description"):
        parts += [meta["description"], ""]
    parts += [
        f"{n_points} of {len(meta.get('points', []))} grid points finished; "
        f"{df['session'].nunique() if len(df) else 0} test sessions.",
        "",
    ]
    if not len(df):
        parts.append("No finished grid point yet.")
        return _finish(sweep_dir, parts, write)
    over = [c for c in over if c in df.columns]
    selected = nested_select(df, criterion, over)
    crit_txt = "lowest validation loss" if criterion == "val_loss" else "highest validation F1"
    keys = list(selected)
    tested = points_validated_on_test(sweep_dir)
    on_test = frozenset(k for k in keys if tested & set(selected[k]["points"])) if over else frozenset()
    if over:
        axes = ", ".join(over)
        if on_test and len(on_test) == len(keys):
            where = (
                f'**{TEST_SELECTION}: every point ran with train.validation = "test-session", so each '
                f"fold's validation windows are its test session and the ({axes}) was chosen on the test "
                "session: these scores are optimistic, not a fair estimate.** "
            )
        elif on_test:
            where = (
                "The validation windows are drawn from the fold's training sessions only, except in the "
                f'rows marked {TEST_SELECTION}: their points ran with train.validation = "test-session", '
                f"so their ({axes}) was chosen on the test session and their scores are optimistic, not a "
                "fair estimate. "
            )
        else:
            where = "The validation windows are drawn from the fold's training sessions only. "
        parts += [
            f"Nested selection: for each test session, the ({axes}) with the {crit_txt} on the validation "
            f"windows of that fold; the fold's score is that point's test score. {where}"
            "Mean ± std (population) over test sessions.",
            "",
        ]
    else:
        parts += ["One grid point per row (nothing to select). Mean ± std (population) over test sessions.", ""]
    if "variant" in df.columns and (df["variant"] == "reference").any():
        parts += errata_section(selected, keys)
    full = _order([k for k in keys if _isnan(selected[k]["variant"].get("drop", ""))], selected)
    abl_models = {selected[k]["variant"]["model"] for k in keys if not _isnan(selected[k]["variant"].get("drop", ""))}
    if full:
        parts += [
            "### Table 2 layout (nested selection)",
            "",
            _nested_table(selected, full, over, metric, on_test=on_test),
            "",
        ]
    for m in sorted(abl_models):
        rows = [k for k in keys if selected[k]["variant"]["model"] == m]
        rows.sort(
            key=lambda k: (
                list(ABLATION_NAMES).index(selected[k]["variant"].get("drop", ""))
                if selected[k]["variant"].get("drop", "") in ABLATION_NAMES
                else 99
            )
        )
        parts += [
            f"### Table 1 layout: {PAPER_NAMES.get(m, m)} ablations (nested selection)",
            "",
            _nested_table(selected, rows, over, metric, ablation=True, on_test=on_test),
            "",
        ]
    opt = best_on_test(df, metric, over)
    okeys = _order(list(opt), {k: v for k, v in opt.items()})
    if any(opt[k]["n_points"] > 1 for k in okeys):
        lab = _labels(opt, okeys)
        table = summary_table({lab[k]: opt[k]["summary"] for k in okeys})
        cells = [
            [", ".join(f"{c} {_fmt(v)}" for c, v in opt[k]["params"].items() if not _isnan(v)) or "—"] for k in okeys
        ]
        parts += [
            f"### Best on test (OPTIMISTIC: the point with the best mean test {METRIC_LABEL[metric]}, "
            "chosen by looking at the test sessions; not a fair estimate)",
            "",
            _with_columns(table, cells, ["point chosen on test"]),
            "",
        ]
    if write:
        write_hparams(sweep_dir / TB_DIR, hparams_sessions(df, selected, over, metric))
    if plots:
        hm = plot_heatmap(df, sweep_dir / "heatmap_gamma_lr.png", metric, over)
        bx = plot_boxes(selected, _order(keys, selected), sweep_dir / "per_fold_box.png")
        if hm:
            parts.append(f"Heatmap of mean test {METRIC_LABEL[metric]} over gamma x lr: {hm.name}")
        parts.append(f"Per-fold box plots (nested selection): {bx.name}")
    return _finish(sweep_dir, parts, write)


def hparams_sessions(df: pd.DataFrame, selected: dict, over: list[str], metric: str = "nmcc") -> list[dict]:
    """One TensorBoard hparams session per grid point (sonnet_jax/io/tensorboard.py write_hparams):
    hparams gamma, lr and the variant (its report label); metrics the point's mean test `metric`
    over its folds, its variant's nested-selection `metric`, the mean validation loss and the number of
    folds whose nested selection chose the point."""
    vcols = variant_columns(df, over)
    labels = _labels(selected, list(selected))
    out = []
    for name, g in df.groupby("point", sort=False):
        first = g.iloc[0]
        vk = next(k for k, v in selected.items() if all(str(v["variant"][c]) == str(_key_of(first, c)) for c in vcols))
        chosen = selected[vk]["chosen"]  # nested_select groups every point into its variant
        hp = {c: float(first[c]) for c in ("gamma", "lr") if c in g.columns and not _isnan(first[c])}
        vl = pd.to_numeric(g["val_loss"], errors="coerce") if "val_loss" in g.columns else pd.Series(dtype=float)
        out.append(
            {
                "name": str(name),
                "hparams": {**hp, "variant": labels[vk]},
                "metrics": {
                    f"hparam/{metric}": float(g[metric].mean()),
                    f"hparam/nested_{metric}": float(selected[vk]["summary"]["mean"][metric]),
                    "hparam/val_loss": float(vl.mean()) if vl.notna().any() else math.nan,
                    "hparam/chosen_folds": float((chosen["point"] == name).sum()),
                },
            }
        )
    return out


def _key_of(row, c):
    v = row[c]
    return "" if _isnan(v) else v


def errata_section(selected: dict, keys: list) -> list[str]:
    """Report lines "What the reference's deviations do": per model, every variant's nMCC and accuracy
    and its paired per-session difference from the variant ``reference`` (mean over the test sessions
    both have, two-sided Wilcoxon signed-rank p)."""
    out = [
        "### What the reference's deviations do",
        "",
        "Each variant is the sweep's preset with the named reference-code behaviours switched on "
        '(README "Differences from the reference pipeline"); Δ is the mean over test sessions of the '
        "variant's score minus `reference`'s on the same session, p the two-sided Wilcoxon signed-rank "
        "p-value of those paired differences.",
        "",
    ]
    models = [m for m in TABLE2_ORDER if any(selected[k]["variant"].get("model") == m for k in keys)]
    models += sorted({selected[k]["variant"].get("model") for k in keys} - set(models))
    for m in models:
        mine = {
            selected[k]["variant"].get("variant"): selected[k] for k in keys if selected[k]["variant"]["model"] == m
        }
        if "reference" not in mine:
            continue
        ref = {r["session"]: r for r in mine["reference"]["summary"]["per_fold"]}
        order = ["reference", "reference-as-ran"] + sorted(set(mine) - {"reference", "reference-as-ran"})
        out += [
            f"**{PAPER_NAMES.get(m, m)}**",
            "",
            "| variant | sessions | nMCC | accuracy | Δ nMCC | p (nMCC) | Δ accuracy | p (accuracy) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for v in [v for v in order if v in mine]:
            summ = mine[v]["summary"]
            rows = {r["session"]: r for r in summ["per_fold"]}
            common = sorted(set(rows) & set(ref))
            cells = [v, str(len(rows))]
            for met in ("nmcc", "accuracy"):
                cells.append(f"{summ['mean'][met]:.3f} ± {summ['std'][met]:.3f}")
            for met in ("nmcc", "accuracy"):
                if v == "reference":
                    cells += ["—", "—"]
                    continue
                a = [rows[s][met] for s in common]
                b = [ref[s][met] for s in common]
                p = wilcoxon_p(a, b)
                cells += [f"{np.mean(np.subtract(a, b)):+.3f}", "—" if math.isnan(p) else f"{p:.3g}"]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return out


def _finish(sweep_dir, parts, write) -> str:
    text = "\n".join(parts).rstrip() + "\n"
    if write:
        (sweep_dir / "report.md").write_text(text)
    return text


def heatmap_grids(df: pd.DataFrame, metric: str = "nmcc", over=("gamma", "lr")) -> dict:
    """{variant label: DataFrame (rows gamma, columns lr) of each point's mean test metric}."""
    if "gamma" not in df.columns:
        return {}
    over = [c for c in over if c in df.columns]
    vcols = variant_columns(df, over)
    means = df.groupby("point", sort=False).agg(
        {metric: "mean", **{c: "first" for c in df.columns if c in ("gamma", "lr", *vcols)}}
    )
    out = {}
    groups = [g for _, g in means.groupby(vcols, sort=False, dropna=False) if not g["gamma"].isna().all()]
    items = {i: {"variant": {c: g.iloc[0][c] for c in vcols}} for i, g in enumerate(groups)}
    lab = _labels(items, list(items))
    for i, g in enumerate(groups):
        lr = g["lr"] if "lr" in g.columns else pd.Series(np.nan, index=g.index)
        t = pd.DataFrame({"gamma": g["gamma"].astype(float), "lr": lr.astype(float).fillna(-1.0), metric: g[metric]})
        grid = t.pivot_table(index="gamma", columns="lr", values=metric, aggfunc="mean")
        out[lab[i]] = grid
    return out


def plot_heatmap(df: pd.DataFrame, path: Path, metric: str = "nmcc", over=("gamma", "lr")) -> Path | None:
    grids = heatmap_grids(df, metric, over)
    if not grids:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(grids)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.4 * rows), squeeze=False)
    vals = np.concatenate([g.to_numpy().ravel() for g in grids.values()])
    vmin, vmax = np.nanmin(vals), np.nanmax(vals)
    im = None
    for ax, (name, g) in zip(axes.ravel(), grids.items()):
        a = g.to_numpy()
        im = ax.imshow(
            a, cmap="viridis", vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1e-6, aspect="auto", origin="lower"
        )
        ax.set_xticks(range(a.shape[1]), ["—" if c < 0 else f"{c:g}" for c in g.columns])
        ax.set_yticks(range(a.shape[0]), [f"{r:g}" for r in g.index])
        ax.set_xlabel("learning rate")
        ax.set_ylabel("gamma")
        ax.set_title(name, fontsize=9)
        if np.isfinite(a).any():
            bi = np.unravel_index(np.nanargmax(a), a.shape)
            ax.add_patch(plt.Rectangle((bi[1] - 0.5, bi[0] - 0.5), 1, 1, fill=False, ec="red", lw=2))
        for i in range(a.shape[0]):
            for j in range(a.shape[1]):
                if np.isfinite(a[i, j]):
                    ax.text(
                        j,
                        i,
                        f"{a[i, j]:.3f}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if a[i, j] < (vmin + vmax) / 2 else "black",
                    )
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.8, label=f"mean test {METRIC_LABEL.get(metric, metric)}")
    fig.suptitle(f"mean test {METRIC_LABEL.get(metric, metric)} per grid point (red: best on test)", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def plot_boxes(selected: dict, keys: list, path: Path, metrics=("accuracy", "f1", "nmcc")) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.8), squeeze=False)
    lab = _labels(selected, keys)
    labels = [lab[k] for k in keys]
    for ax, m in zip(axes[0], metrics):
        data = [[f[m] for f in selected[k]["summary"]["per_fold"]] for k in keys]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(labels) + 1), labels, rotation=35, ha="right", fontsize=8)
        ax.set_title(f"{METRIC_LABEL.get(m, m)} per test session")
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
