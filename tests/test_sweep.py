"""Sweeps: grid expansion, nested selection, resume, locks, the report, the configs, Ray.

Mostly the baselines (always-feed, svm) run here: they exercise the whole sweep machinery in seconds.
`test_gamma_lr_runs_tiny_as_one_batched_job` and `test_paper_table1_runs_tiny` run the neural configs (gamma_lr
batched per model, two of paper_table1's ablations) at the tiny preset; tests/test_grid_batch.py checks the batching
itself.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sonnet_jax import sweep as S
from sonnet_jax.data.windows import build_windows
from sonnet_jax.eval.stats import wilcoxon_p
from sonnet_jax.sweep import report as R
from tests.conftest import make_sessions
from tests.hooks import crash_once

ROOT = Path(__file__).resolve().parent.parent
SWEEPS = ROOT / "sweeps"
BASE = {"name": "t", "preset": "tiny", "grid": {"model": ["always-feed", "svm"], "gamma": [1, 100]}}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweepdata")
    make_sessions(root / "sessions", n_sessions=4)
    return build_windows(root / "sessions", root / "cache", fps=5.0)


def _cfg(cache, **kw):
    raw = json.loads(json.dumps(BASE))
    raw["data"] = {"source": str(cache), "fps": 5.0}
    raw.update(kw)
    return S.sweep_from_dict(raw)


# ------------------------------------------------------------------------------------------------
# configuration and grid
# ------------------------------------------------------------------------------------------------
def test_configs_parse_and_expand():
    sizes = {}
    for name in ("paper_table2", "paper_table1", "gamma_lr", "quick"):
        cfg = S.load_sweep(SWEEPS / f"{name}.toml")
        assert cfg.preset in ("quick", "paper")
        sizes[name] = S.expand_grid(cfg)
    t2 = sizes["paper_table2"]
    assert [p.params["model"] for p in t2] == [
        "always-feed",
        "svm",
        "triplet-tcn",
        "triplet-sonnet",
        "couplet-tcn",
        "couplet-sonnet",
    ]
    neural = [p for p in t2 if p.params["model"] not in ("svm", "always-feed")]
    assert all(p.axis_values()["gamma"] == 100 and p.axis_values()["lr"] == 1e-4 for p in neural)
    assert "lr" not in t2[1].axis_values() and t2[1].axis_values()["gamma"] == 100  # svm has no lr
    assert "gamma" not in t2[0].axis_values() and "lr" not in t2[0].axis_values()  # always-feed has neither
    t1 = sizes["paper_table1"]
    assert sorted(tuple(p.axis_values().get("drop", ())) for p in t1) == [
        (),
        ("bite",),
        ("body_face",),
        ("gaze",),
        ("speaking",),
    ]
    g = sizes["gamma_lr"]
    assert len(g) == 4 * 4 * 3
    assert {(p.axis_values()["gamma"], p.axis_values()["lr"]) for p in g if p.params["model"] == "triplet-sonnet"} == {
        (a, b) for a in (1, 25, 50, 100) for b in (1e-4, 3e-4, 1e-3)
    }
    assert len({p.name for p in g}) == len(g)
    assert len(sizes["quick"]) == 7


def test_names_stable_and_sensitive(cache):
    a = S.expand_grid(_cfg(cache), "k")
    b = S.expand_grid(_cfg(cache), "k")
    assert [p.name for p in a] == [p.name for p in b]
    # always-feed ignores gamma: one point, not two; svm: one per gamma
    assert [p.params["model"] for p in a] == ["always-feed", "svm", "svm"]
    tiny = S.expand_grid(_cfg(cache), "other-data")
    assert {p.name for p in tiny}.isdisjoint({p.name for p in a})
    paper = S.expand_grid(_cfg(cache, preset="paper"), "k")
    assert {p.name for p in paper}.isdisjoint({p.name for p in a})


def test_per_model_overrides(cache):
    cfg = _cfg(
        cache,
        grid={"model": ["svm", "always-feed"], "gamma": [1, 25, 100], "seed": [0, 1]},
        models={"svm": {"gamma": [100], "seed": []}},
    )
    pts = S.expand_grid(cfg)
    assert [{"model": p.model, **p.axis_values()} for p in pts] == [
        {"model": "svm", "gamma": 100},
        {"model": "always-feed"},
    ]


@pytest.mark.parametrize(
    "raw, msg",
    [
        ({"grid": {"model": ["nope"]}}, "unknown model"),
        ({"grid": {"model": ["svm"], "gama": [1]}}, "gama"),
        ({"grid": {"model": ["svm"], "gamma": 100}}, "non-empty list"),
        ({"grid": {"model": ["svm"], "gamma": [-1]}}, "gamma >= 0"),
        ({"grid": {"model": ["svm"], "lr": ["fast"]}}, "train.lr: expected a number"),
        ({"grid": {"model": ["svm"], "data.fps": [5, 15]}}, "cannot be a grid axis"),
        ({"name": "../../x", "grid": {"model": ["svm"]}}, "plain name"),
        ({"grid": {"model": ["svm"], "drop": ["ears"]}}, "ears"),
        ({"preset": "huge", "grid": {"model": ["svm"]}}, "preset"),
        ({"grid": {"model": ["svm"]}, "select": {"criterion": "test_f1"}}, "criterion"),
        ({"grid": {"model": ["triplet-tcn"], "name": ["svm"]}}, "model.name is not a setting"),
        ({"grid": {"model": ["triplet-tcn"]}, "options": {"model.name": "svm"}}, "model.name is not a setting"),
    ],
)
def test_bad_configs(tmp_path, raw, msg):
    f = tmp_path / "bad.toml"
    lines = []
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
        else:
            lines.insert(0, f"{k} = {json.dumps(v)}")
    f.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=msg) as e:
        S.load_sweep(f)
    assert "bad.toml" in str(e.value)


def test_preset_tables_apply_at_their_preset(cache, tmp_path):
    t2 = S.load_sweep(SWEEPS / "paper_table2.toml")  # file preset: paper
    quick = S.sweep_from_dict(t2.raw, t2.source, preset="quick")
    by = lambda cfg: {p.model: p.axis_values() for p in S.expand_grid(cfg)}  # noqa: E731
    paper_p, quick_p = by(t2), by(quick)
    assert paper_p["triplet-sonnet"]["gamma"] == 100 and paper_p["triplet-sonnet"]["lr"] == 1e-4
    assert "batch_size" not in paper_p["triplet-sonnet"]
    assert quick_p["triplet-sonnet"]["gamma"] == 10 and quick_p["triplet-sonnet"]["lr"] == 1e-3
    assert quick_p["svm"]["gamma"] == 10
    # the batch and epoch cap come from the quick preset itself, not from the file
    ts = {p.model: p.resolve("quick")[0] for p in S.expand_grid(quick)}
    assert (ts["triplet-sonnet"].train.batch_size, ts["triplet-sonnet"].train.max_epochs) == (32, 60)
    assert ts["triplet-tcn"].train.batch_size == 32
    # run_sweep(preset=...) re-resolves the file at that preset (tiny: no table, the paper values)
    res = S.run_sweep(t2, tmp_path / "t2", preset="tiny", data=str(cache), models=("svm",), quiet=True)
    assert [p.axis_values()["gamma"] for p in res["points"]] == [100]
    with pytest.raises(ValueError, match="presets.huge"):
        S.sweep_from_dict({"grid": {"model": ["svm"]}, "presets": {"huge": {"grid": {"gamma": [1]}}}})
    with pytest.raises(ValueError, match="allowed: grid, options, models"):
        S.sweep_from_dict({"grid": {"model": ["svm"]}, "presets": {"quick": {"data": {}}}})


# ------------------------------------------------------------------------------------------------
# nested selection
# ------------------------------------------------------------------------------------------------
def _table(rows):
    from sonnet_jax.sweep.config import FOLD_COLUMNS

    cols = ["point", "model", "gamma", "lr", *FOLD_COLUMNS]
    out = []
    for point, gamma, lr, session, nmcc, val_loss, val_f1 in rows:
        out.append(
            [point, "triplet-sonnet", gamma, lr, session, 0.5, 0.5, 0.5, nmcc, nmcc, 1, 2, val_loss, val_f1, 10, 2, 5]
        )
    return pd.DataFrame(out, columns=cols)


def test_nested_selection_uses_validation_not_test():
    # point A: good validation, poor test; point B: poor validation, excellent test.
    df = _table(
        [
            ("A", 1, 1e-3, "01", 0.60, 0.20, 0.8),
            ("A", 1, 1e-3, "02", 0.55, 0.30, 0.7),
            ("A", 1, 1e-3, "03", 0.52, 0.90, 0.1),
            ("B", 100, 1e-4, "01", 0.90, 0.50, 0.3),
            ("B", 100, 1e-4, "02", 0.95, 0.60, 0.2),
            ("B", 100, 1e-4, "03", 0.80, 0.40, 0.9),
        ]
    )
    sel = S.nested_select(df, "val_loss", ["gamma", "lr"])
    (only,) = sel.values()
    ch = only["chosen"].set_index("session")
    assert ch.loc["01", "point"] == "A" and ch.loc["02", "point"] == "A" and ch.loc["03", "point"] == "B"
    assert only["summary"]["mean"]["nmcc"] == pytest.approx((0.60 + 0.55 + 0.80) / 3)
    assert only["summary"]["folds"] == 3
    # val_f1 (higher is better) picks differently
    sel_f1 = S.nested_select(df, "val_f1", ["gamma", "lr"])
    ch = next(iter(sel_f1.values()))["chosen"].set_index("session")
    assert list(ch["point"]) == ["A", "A", "B"]
    df2 = df.copy()
    df2.loc[(df2.point == "B") & (df2.session == "01"), "val_f1"] = 0.99
    ch = next(iter(S.nested_select(df2, "val_f1", ["gamma", "lr"]).values()))["chosen"].set_index("session")
    assert ch.loc["01", "point"] == "B"
    # the optimistic view picks B (best mean test score) for every fold
    opt = next(iter(S.best_on_test(df, "nmcc", ["gamma", "lr"]).values()))
    assert opt["point"] == "B"
    assert opt["summary"]["mean"]["nmcc"] == pytest.approx((0.90 + 0.95 + 0.80) / 3)
    assert opt["summary"]["mean"]["nmcc"] > only["summary"]["mean"]["nmcc"]


def test_nested_selection_variants_and_missing_validation():
    df = _table([("A", 1, 1e-3, "01", 0.6, 0.2, 0.5), ("B", 100, 1e-3, "01", 0.7, 0.1, 0.5)])
    df = pd.concat(
        [df, df.assign(model="couplet-sonnet", point=lambda d: d.point + "c", val_loss=[0.1, 0.2])], ignore_index=True
    )
    svm = df.iloc[:2].assign(
        model="svm", point=["s1", "s2"], lr=np.nan, val_loss=np.nan, val_f1=np.nan, nmcc=[0.3, 0.9]
    )
    sel = S.nested_select(pd.concat([df, svm], ignore_index=True), "val_loss", ["gamma", "lr"])
    picks = {k[0]: v["chosen"]["point"].tolist() for k, v in sel.items()}
    assert picks == {"triplet-sonnet": ["B"], "couplet-sonnet": ["Ac"], "svm": ["s1"]}
    assert sel[("svm",)]["chosen"]["selected_by"].tolist() == ["grid-order"]
    assert sel[("triplet-sonnet",)]["chosen"]["selected_by"].tolist() == ["val_loss"]


# ------------------------------------------------------------------------------------------------
# running, resuming, locks
# ------------------------------------------------------------------------------------------------
def test_sweep_runs_table_and_resume(cache, tmp_path, monkeypatch):
    out = tmp_path / "sw"
    res = S.run_sweep(_cfg(cache), out, quiet=True)
    assert len(res["ran"]) == 3 and not res["failed"] and res["skipped"] == 0
    df = S.read_results(out)
    sessions = sorted(df["session"].unique())
    assert sessions == ["01", "02", "04"]  # session 03 has no speaking status: left out
    assert len(df) == 3 * len(sessions)
    assert list(df.columns[:4]) == ["point", "model", "gamma", "session"]
    # each row matches its run directory's per_fold.csv
    for name, g in df.groupby("point"):
        pf = pd.read_csv(out / "points" / name / "per_fold.csv", dtype={"session": str})
        np.testing.assert_allclose(g.sort_values("session")["nmcc"], pf.sort_values("session")["nmcc"])
    assert df.loc[df.model == "svm", "gamma"].tolist() == [1] * 3 + [100] * 3
    assert S.is_sweep_dir(out) and not S.is_sweep_dir(tmp_path)

    # kill simulation: one point lost its summary; a restart runs exactly that point
    victim = res["points"][2]
    (out / "points" / victim.name / "summary.json").unlink()
    import sonnet_jax.sweep.runners as run_mod  # the sweep calls run_loso through its own module

    calls = []
    real = run_mod.run_loso

    def spy(cache_, run, out_, *a, **kw):
        calls.append((run.model.name, Path(out_).name))
        return real(cache_, run, out_, *a, **kw)

    monkeypatch.setattr(run_mod, "run_loso", spy)
    res2 = S.run_sweep(_cfg(cache), out, quiet=True)
    assert calls == [("svm", victim.name)]
    assert res2["skipped"] == 2 and res2["ran"] == [victim.name]
    pd.testing.assert_frame_equal(S.read_results(out), df)
    # nothing left to do: no call at all
    calls.clear()
    S.run_sweep(_cfg(cache), out, quiet=True)
    assert calls == []


def test_locks_busy_and_stale(cache, tmp_path):
    out = tmp_path / "sw"
    cfg = _cfg(cache, grid={"model": ["always-feed", "svm"], "gamma": [100]})
    S.run_sweep(cfg, out, quiet=True, models=("always-feed",))  # prepares the dir
    pts = S.expand_grid_from_disk(out)
    svm = S.expand_grid(cfg, json.loads((out / "sweep.json").read_text())["data_key"])[1]
    lock = out / "points" / f"{svm.name}.lock"
    # a live holder: another process holds the point's lock
    hold = (
        f"import sys, time; from sonnet_jax.io.locks import FileLock; l = FileLock({str(lock)!r}); "
        "assert l.try_acquire(); print('held', flush=True); time.sleep(60)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", hold], stdout=subprocess.PIPE, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}
    )
    try:
        assert holder.stdout.readline().strip() == b"held"
        res = S.run_sweep(cfg, out, quiet=True, wait_busy=False)
        assert res["busy"] == [svm.name] and res["ran"] == []  # a live holder: left alone
        assert not S.is_done(out, svm)
    finally:
        holder.kill()
        holder.wait()
    # the holder died (kill -9): its lock file is left behind, and nobody holds it any more
    assert lock.exists()
    res = S.run_sweep(cfg, out, quiet=True, wait_busy=False)
    assert res["ran"] == [svm.name] and not lock.exists()
    assert len(pts) == 1 and S.read_results(out)["point"].nunique() == 2


@pytest.mark.slow
def test_two_sweeps_same_dir(cache, tmp_path):
    """Two processes on one sweep directory: every point run by exactly one of them, full table."""
    out = tmp_path / "sw"
    toml = tmp_path / "s.toml"
    toml.write_text(
        textwrap.dedent(f"""
        name = "two"
        preset = "tiny"
        [data]
        source = "{cache}"
        [grid]
        model = ["svm"]
        gamma = [1, 2, 3, 4, 5, 6]
    """)
    )
    code = (
        "import json, sys; from sonnet_jax.sweep import run_sweep; "
        f"r = run_sweep({str(toml)!r}, {str(out)!r}, quiet=True); "
        "assert 'ray' not in sys.modules, 'the local backend imported ray'; print(json.dumps(r['ran']))"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1].decode()[-2000:] for o in outs]
    ran = [json.loads(o[0].decode().strip().splitlines()[-1]) for o in outs]
    assert sorted(ran[0] + ran[1]) == sorted({*ran[0], *ran[1]})  # nobody ran a point twice
    assert len(ran[0]) + len(ran[1]) == 6
    df = S.read_results(out)
    assert sorted(df["gamma"].unique()) == [1, 2, 3, 4, 5, 6] and len(df) == 6 * 3
    assert not list((out / "points").glob("*.lock"))


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------
def test_wilcoxon():
    assert wilcoxon_p([0.5, 0.6, 0.7], [0.5, 0.6, 0.7]) == 1.0  # all differences zero
    assert np.isnan(wilcoxon_p([0.5], [0.6]))
    from scipy.stats import wilcoxon

    a, b = [0.61, 0.72, 0.55, 0.80, 0.66, 0.70], [0.50, 0.52, 0.57, 0.51, 0.49, 0.50]
    assert wilcoxon_p(a, b) == pytest.approx(wilcoxon(a, b).pvalue)
    assert wilcoxon_p(a, b) < 0.2


def _fake_sweep(out: Path, df: pd.DataFrame, over=("gamma", "lr")):
    (out / "points").mkdir(parents=True)
    (out / "sweep.json").write_text(
        json.dumps(
            {
                "name": "fake",
                "preset": "tiny",
                "points": [{"name": n} for n in df["point"].unique()],
                "select": {"criterion": "val_loss", "metric": "nmcc", "over": list(over)},
            }
        )
    )
    df.to_csv(out / "results.csv", index=False)


@pytest.mark.slow
def test_report_layouts_and_pngs(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    sessions = [f"{i:02d}" for i in range(1, 7)]
    for model, base in (("always-feed", 0.5), ("triplet-sonnet", 0.7), ("couplet-sonnet", 0.6)):
        grid = [(np.nan, np.nan)] if model == "always-feed" else [(g, lr) for g in (1, 100) for lr in (1e-4, 1e-3)]
        for g, lr in grid:
            for s in sessions:
                nm = base if model == "always-feed" else base + 0.01 * (g == 100) + rng.normal(0, 0.02)
                rows.append(
                    {
                        "point": f"{model}-{g}-{lr}",
                        "model": model,
                        "gamma": g,
                        "lr": lr,
                        "drop": "",
                        "session": s,
                        "accuracy": nm,
                        "precision": nm,
                        "recall": nm,
                        "f1": nm,
                        "nmcc": nm,
                        "val_loss": np.nan if model == "always-feed" else rng.random(),
                        "val_f1": np.nan,
                    }
                )
    for drop, d in (("speaking", -0.05), ("bite", -0.15)):
        for s in sessions:
            nm = 0.7 + d + rng.normal(0, 0.01)
            rows.append(
                {
                    "point": f"abl-{drop}",
                    "model": "triplet-sonnet",
                    "gamma": 100,
                    "lr": 1e-4,
                    "drop": drop,
                    "session": s,
                    "accuracy": nm,
                    "precision": nm,
                    "recall": nm,
                    "f1": nm,
                    "nmcc": nm,
                    "val_loss": 0.5,
                    "val_f1": 0.5,
                }
            )
    df = pd.DataFrame(rows)
    _fake_sweep(tmp_path / "sw", df)
    md = R.report_sweep(tmp_path / "sw")
    assert (tmp_path / "sw" / "report.md").read_text() == md
    t2 = md.split("### Table 2 layout")[1].split("###")[0]
    assert t2.index("Always Feed") < t2.index("Triplet-SoNNET") < t2.index("Couplet-SoNNET")
    tri = next(line for line in t2.splitlines() if line.startswith("| Triplet-SoNNET |"))
    assert "| best |" in tri  # the highest mean nMCC
    af = next(line for line in t2.splitlines() if line.startswith("| Always Feed |"))
    p = float(af.split("|")[-3])
    assert 0 < p < 0.05  # 6 folds all lower: p = 2/64
    assert "0.500 ± 0.000" in af
    t1 = md.split("### Table 1 layout")[1].split("###")[0]
    assert "- speaking status" in t1 and "- bite features" in t1 and "all features" not in t2
    assert "| Triplet-SoNNET (all features) |" in t1 and "Couplet" not in t1
    assert "OPTIMISTIC" in md
    for png in ("heatmap_gamma_lr.png", "per_fold_box.png"):
        data = (tmp_path / "sw" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    grids = R.heatmap_grids(df[df["drop"] == ""])
    g = grids["Triplet-SoNNET"]
    assert g.shape == (2, 2)
    exp = df[(df.model == "triplet-sonnet") & (df.gamma == 100) & (df.lr == 1e-3)]["nmcc"].mean()
    assert g.loc[100.0, 1e-3] == pytest.approx(exp)


def test_report_of_real_sweep(cache, tmp_path):
    out = tmp_path / "sw"
    S.run_sweep(_cfg(cache), out, quiet=True)
    md = R.report_sweep(out)
    assert "| Always Feed | 3 |" in md and "| Linear SVM (SGD) | 3 |" in md
    assert "grid order" in md  # baselines have no validation score
    assert (out / "heatmap_gamma_lr.png").exists() and (out / "per_fold_box.png").exists()


# ------------------------------------------------------------------------------------------------
# the shipped configs at the tiny preset (baselines; see the module docstring)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["paper_table2", "quick"])
def test_configs_run_tiny(cache, tmp_path, name):
    res = S.run_sweep(
        SWEEPS / f"{name}.toml",
        tmp_path / name,
        preset="tiny",
        data=str(cache),
        models=("always-feed", "svm"),
        quiet=True,
    )
    assert not res["failed"] and len(res["ran"]) == 2
    meta = json.loads((tmp_path / name / "sweep.json").read_text())
    assert meta["preset"] == "tiny"
    cfgs = [json.loads((tmp_path / name / "points" / n / "config.json").read_text()) for n in res["ran"]]
    assert {c["run"]["data"]["synth"] for c in cfgs} == {"tiny"}  # the tiny preset's settings
    md = R.report_sweep(tmp_path / name)
    assert "Table 2 layout" in md


def _one_epoch_at_tiny(path: Path):
    """The sweep file at the tiny preset with one epoch per fold (every point still runs whole)."""
    from sonnet_jax.sweep.config import load_sweep, sweep_from_dict

    cfg = load_sweep(path)
    raw = json.loads(json.dumps(cfg.raw))
    raw.setdefault("options", {})["train.max_epochs"] = 1
    return sweep_from_dict(raw, cfg.source, preset="tiny")


@pytest.mark.slow
def test_gamma_lr_runs_tiny_as_one_batched_job(cache, tmp_path):
    """gamma_lr (one of its models: its 12 points are one batched job) at the tiny preset, with its report."""
    glr = S.run_sweep(
        _one_epoch_at_tiny(SWEEPS / "gamma_lr.toml"),
        tmp_path / "glr",
        data=str(cache),
        models=("triplet-tcn",),
        quiet=True,
    )
    assert not glr["failed"] and len(glr["ran"]) == 12
    df = S.read_results(tmp_path / "glr")
    assert sorted(df["gamma"].unique()) == [1, 25, 50, 100] and sorted(df["lr"].unique()) == [1e-4, 3e-4, 1e-3]
    assert len(list((tmp_path / "glr").glob("groups/*/state"))) == 0  # group resume states cleaned up
    md = R.report_sweep(tmp_path / "glr")
    assert "nested" in md.lower() and (tmp_path / "glr" / "heatmap_gamma_lr.png").exists()


@pytest.mark.slow
def test_paper_table1_runs_tiny(cache, tmp_path):
    """paper_table1: its grid is the five Triplet-SoNNET ablations; two of them (all features, and without the
    bite features: one Triplet-SoNNET program each) run at the tiny preset, with the Table 1 report."""
    cfg = _one_epoch_at_tiny(SWEEPS / "paper_table1.toml")
    points = S.expand_grid(cfg)
    assert sorted(",".join(p.params.get("data.drop", [])) for p in points) == [
        "",
        "bite",
        "body_face",
        "gaze",
        "speaking",
    ]
    assert {p.params["model"] for p in points} == {"triplet-sonnet"}
    raw = json.loads(json.dumps(cfg.raw))
    raw["grid"]["drop"] = ["none", "bite"]
    t1 = S.run_sweep(S.sweep_from_dict(raw, cfg.source, preset="tiny"), tmp_path / "t1", data=str(cache), quiet=True)
    assert not t1["failed"] and len(t1["ran"]) == 2
    assert sorted(S.read_results(tmp_path / "t1")["drop"].unique()) == ["", "bite"]
    assert "Table 1" in R.report_sweep(tmp_path / "t1")


# ------------------------------------------------------------------------------------------------
# Ray
# ------------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.ray
def test_ray_backend_matches_local(cache, tmp_path, monkeypatch):
    pytest.importorskip("ray")
    local = S.run_sweep(_cfg(cache), tmp_path / "local", quiet=True)
    fault = tmp_path / "faults"
    fault.mkdir()
    for name in local["ran"][1:]:  # a point crashes its worker unless its marker exists:
        (fault / f"{name}.crashed").write_text("")  # only the first point's first attempt crashes
    res = S.run_sweep(
        _cfg(cache),
        tmp_path / "ray",
        backend="ray",
        num_cpus=2,
        quiet=True,
        ray_task_hook=functools.partial(crash_once, str(fault)),
    )  # tests.hooks: importable by workers
    assert not res["failed"] and sorted(res["ran"]) == sorted(local["ran"])
    assert (fault / f"{local['ran'][0]}.crashed").read_text().isdigit()  # it crashed (pid) and was retried
    pd.testing.assert_frame_equal(S.read_results(tmp_path / "ray"), S.read_results(tmp_path / "local"))


def test_quick_sweep_runs_what_the_demo_runs():
    """sweeps/quick.toml and the demo resolve every model to the same RunConfig (the quick preset)."""
    from sonnet_jax.config import run_key
    from sonnet_jax.demo import DEMO_MODELS
    from sonnet_jax.presets import resolve

    cfg = S.load_sweep(SWEEPS / "quick.toml")
    assert cfg.preset == "quick" and set(cfg.grid["model"]) == set(DEMO_MODELS)
    for p in S.expand_grid(cfg):
        assert run_key(p.resolve("quick")[0]) == run_key(resolve("quick", p.model)[0])


def test_grid_size_limit_and_plain_names(monkeypatch):
    from sonnet_jax.sweep import config as SC

    monkeypatch.setattr(SC, "MAX_POINTS", 10)
    with pytest.raises(ValueError, match="more than 10 points"):
        S.sweep_from_dict({"name": "big", "preset": "tiny", "grid": {"model": ["svm"], "gamma": list(range(1, 12))}})
    for bad in ("../../x", "/abs", ".hidden", "a b"):
        with pytest.raises(ValueError, match="plain name"):
            S.sweep_from_dict({"name": bad, "preset": "tiny", "grid": {"model": ["svm"]}})


def test_synthetic_data_is_not_regenerated_when_fresh(tmp_path, monkeypatch):
    """The freshness check compares the generator's settings canonically (JSON lists vs tuples):
    a second start reuses the sessions instead of generating them again."""
    import sonnet_jax.sweep.data as sweep_data

    calls = []
    real = sweep_data.write_synth

    def spy(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(sweep_data, "write_synth", spy)  # the name the sweep calls
    cfg = S.sweep_from_dict(
        {"name": "fresh", "preset": "tiny", "data": {"source": "synth", "seed": 1}, "grid": {"model": ["always-feed"]}}
    )
    S.run_sweep(cfg, tmp_path / "sw", quiet=True)
    S.run_sweep(cfg, tmp_path / "sw", quiet=True)
    assert len(calls) == 1


def test_sweep_out_never_touches_foreign_folders(cache, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("keep")
    with pytest.raises(ValueError, match="not a sonnet-jax sweep"):
        S.run_sweep(_cfg(cache), mine, quiet=True)
    assert sorted(p.name for p in mine.iterdir()) == ["thesis.tex"]


@pytest.mark.slow
def test_report_labels_selection_on_the_test_session(cache, tmp_path):
    """A variant whose points validated on the test session (train.validation="test-session") chose its
    (lr) per fold on test data: the report says so on that row and in words, and never claims its
    validation windows came from the training sessions; the split variant keeps the fair wording."""
    cfg = S.sweep_from_dict(
        {
            "name": "ontest",
            "preset": "tiny",
            "data": {"source": str(cache), "fps": 5.0},
            "grid": {"model": ["triplet-tcn"], "lr": [3e-3, 1e-3]},
            "options": {"train.max_epochs": 1},
            "select": {"over": ["gamma", "lr"]},
            "variants": {"split": {}, "ontest": {"train.validation": "test-session"}},
        }
    )
    res = S.run_sweep(cfg, tmp_path / "sw", quiet=True)
    assert not res["failed"] and len(res["ran"]) == 4
    md = R.report_sweep(tmp_path / "sw", plots=False)
    nested = md.split("### Table 2 layout")[1].split("### Best on test")[0]
    rows = [ln.split("|")[1].strip() for ln in nested.splitlines() if ln.startswith("| Triplet-TCN")]
    (ontest,) = [k for k in rows if "ontest" in k]
    (split,) = [k for k in rows if "split" in k]
    assert "TEST-SET SELECTION" in ontest and "TEST-SET SELECTION" not in split
    assert "training sessions only, except in the rows marked TEST-SET SELECTION" in md
    assert "chosen on the test session" in md
    # a sweep of test-session points only: no claim of training-session validation anywhere
    only = dict(cfg.raw, variants={"ontest": {"train.validation": "test-session"}})
    S.run_sweep(S.sweep_from_dict(only), tmp_path / "only", quiet=True)
    md = R.report_sweep(tmp_path / "only", plots=False)
    assert "training sessions only" not in md and "TEST-SET SELECTION" in md
