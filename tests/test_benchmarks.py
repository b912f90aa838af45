"""The benchmark suite's code paths at the smoke size (tiny shapes, seconds), and its exit status."""

import json
import os

import pytest

from benchmarks import __main__ as bench_main
from benchmarks import suite
from tests.marks import needs_native_winograd, needs_onednn


@pytest.mark.slow
def test_smoke_suite_measures_and_reports(tmp_path):
    res = suite.run_suite("smoke", tmp_path, keras=False, demo=False, log=lambda *a: None)
    assert res["errors"] == []
    timed = [r for r in res["loso"] if "fold_windows_per_s" in r]
    assert len(timed) == 4
    for r in timed:
        assert r["fold_windows_per_s"] > 0 and r["compile_s"] > 0
    compiled = [r for r in res["loso"] if "fold_windows_per_s" not in r]
    assert len(compiled) == 1 and compiled[0]["xla_gflop_per_step"] > 0
    assert res["roofline_gflops"] > 0
    report = (tmp_path / "report.md").read_text()
    data = json.loads((tmp_path / "report.json").read_text())
    assert data["size"] == "smoke" and len(data["loso"]) == 5
    # the vmap case's table row (the headlines name whichever case was fastest, which tiny shapes leave to noise)
    assert "| triplet-tcn | tiny | vmap | scan | 2 |" in report and "roofline" in report.lower()
    vs = {h["model"]: h for h in res["headline"]["vmap_vs_sequential"]}
    assert set(vs) == {"triplet-tcn", "couplet-sonnet"} and all(h["K"] == 2 for h in vs.values())
    for r in timed:
        if r["case"]["strategy"] == "vmap":
            assert r["vs_sequential"] > 0 and 0 < r["roofline_fraction"] < 1.5
            # the sequential twin was timed again after each call; the ratio is the paired one
            assert r["vs_sequential_method"] == "paired"
            assert len(r["paired_seq_call_s"]) == len(r["call_s"]) >= 1
            per_fold = r["call_s"][0] * r["n_chunks"] / r["case"]["folds"]
            assert r["vs_sequential"] == pytest.approx(r["paired_seq_call_s"][0] / per_fold)
    assert all(h["method"] == "paired" for h in vs.values()) and "paired" in report


@pytest.mark.slow
def test_crashing_case_fails_the_run(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("planted failure")

    monkeypatch.setattr(suite, "run_epoch_case", boom)
    monkeypatch.setattr(
        suite,
        "size_plan",
        lambda size: {"order": [suite.Case("triplet-tcn", "tiny", "vmap", 2, 1, 1)], "budget_s": 60.0},
    )
    rc = bench_main.main(["run", "--size", "smoke", "--no-keras", "--no-demo", "--out-dir", str(tmp_path)])
    assert rc == 1
    assert "planted failure" in (tmp_path / "report.md").read_text()


def test_unknown_size_is_refused():
    with pytest.raises(ValueError, match="smoke"):
        suite.size_plan("huge")


@pytest.mark.slow
def test_a_crashing_keras_reference_does_not_fail_the_run(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("tensorflow exploded")

    monkeypatch.setattr(suite, "run_keras_case", boom)
    monkeypatch.setattr(suite, "keras_status", lambda: {"tensorflow": True, "keras": True, "tcn": True})
    monkeypatch.setattr(
        suite, "size_plan", lambda size: {"order": [suite.KerasCase("triplet-tcn", "tiny", 1, 1)], "budget_s": 60.0}
    )
    rc = bench_main.main(["run", "--size", "smoke", "--no-demo", "--out-dir", str(tmp_path)])
    assert rc == 0
    assert "tensorflow exploded" in (tmp_path / "report.md").read_text()


@pytest.mark.slow
def test_fold_comparison_times_the_same_work_interleaved():
    """bench_models' vmapped and sequential fold steps start from the same folds (init key, batch,
    dropout key per fold), so after the same number of steps their losses agree; the ratio column is
    relative to the fastest sequential row."""
    import numpy as np

    from benchmarks import bench_models
    from sonnet_jax.models.registry import model_config

    spec, B = suite.shape_spec("tiny")
    cfg = model_config("couplet-tcn", "tiny")
    rows = bench_models.bench_fold_setting(
        "couplet-tcn", cfg, spec, B, folds=3, rounds=2, seq_impls=["im2col"], fold_impls=["im2col", "lax"]
    )
    assert [(r["mode"], r["impl"]) for r in rows] == [
        ("3 sequential", "im2col"),
        ("3 vmapped", "im2col"),
        ("3 vmapped", "lax"),
    ]
    ref = rows[0]["last_loss"]
    assert len(ref) == 3 and len(set(np.round(ref, 4))) == 3  # three different folds
    for r in rows:
        assert len(r["times"]) == 2 and r["loss_finite"] and r["vs_seq"] > 0
        np.testing.assert_allclose(r["last_loss"], ref, rtol=1e-4)
    assert rows[0]["vs_seq"] == 1.0  # the only sequential row is the reference
    table = bench_models.report(
        {
            "roofline_gflops": 100.0,
            "machine": {"cpus": 2, "jax": "x"},
            "args": {},
            "paper": [],
            "folds": [dict(r, setting="tiny", B=B) for r in rows],
        }
    )
    assert table.count("| tiny |") == 3 and "interleaved" in table


@pytest.mark.slow
@pytest.mark.keras
def test_paper_setting_times_jax_and_keras_interleaved():
    """bench_models' Keras comparison: every row timed in the same rounds, vs Keras per round."""
    pytest.importorskip("keras")
    import numpy as np

    from benchmarks import bench_models
    from sonnet_jax.models.registry import model_config

    spec, B = suite.shape_spec("tiny")
    rows = bench_models.bench_paper_setting(
        "triplet-sonnet", model_config("triplet-sonnet", "tiny"), spec, B, steps=2, impls=["lax", "im2col"], keras=True
    )
    assert [r["impl"] for r in rows] == ["lax", "im2col", "keras"]
    keras_times = np.asarray(rows[-1]["times"])
    for r in rows:
        assert len(r["times"]) == 2 and r["loss_finite"] and r["s_per_step"] > 0
        assert r["vs_keras"] == pytest.approx(float(np.median(keras_times / np.asarray(r["times"]))))
    assert rows[-1]["vs_keras"] == pytest.approx(1.0)
    assert rows[1]["gflop_lax"] == pytest.approx(rows[0]["gflop_per_step"], rel=1e-6)  # im2col counted as lax
    table = bench_models.report(
        {
            "roofline_gflops": 100.0,
            "machine": {"cpus": 2, "jax": "x"},
            "args": {"batch": B},
            "paper": [dict(r, w=0.0625) for r in rows],
            "folds": [],
        }
    )
    assert table.count("| 0.0625 |") == 3 and "interleaved" in table


def test_step_profile_splits_the_time_by_part_and_pass(tmp_path):
    """bench_winograd --profile: a jax.profiler trace of a compiled step, summed per part (the layer path
    of each op) and pass; the parts' shares add up to the op time."""
    import jax
    import jax.numpy as jnp

    from benchmarks import opprofile

    def model(w, x):
        with jax.named_scope("bn_a1"):
            h = x @ w
            h = (h - h.mean(0)) / jnp.sqrt(h.var(0) + 1e-3)
        with jax.named_scope("dense1"):
            return jnp.sum(jnp.tanh(h @ w) ** 2)

    def step(w, x):  # forward + backward under jvp / transpose, then an update outside the model
        g = jax.grad(lambda w: model(w, x))(w)
        return w - 0.1 * g * jnp.sqrt(jnp.abs(g) + 1.0)

    w, x = jnp.ones((256, 256)) / 16, jnp.ones((512, 256))
    compiled = jax.jit(step).lower(w, x).compile()
    compiled(w, x).block_until_ready()
    prof = opprofile.profile_compiled(compiled, lambda: compiled(w, x).block_until_ready(), str(tmp_path), steps=2)
    rows = {r["category"]: r for r in prof["rows"]}
    assert {"batch norm", "dense layers", "loss and optimizer update"} <= set(rows)
    assert rows["batch norm"]["forward_ms"] > 0 and rows["batch norm"]["backward_ms"] > 0
    assert rows["loss and optimizer update"]["update_ms"] > 0 and rows["dense layers"]["update_ms"] == 0
    assert sum(r["pct"] for r in prof["rows"]) == pytest.approx(100)
    assert 0 < prof["op_ms"] and prof["wall_s"] > 0
    assert "| batch norm |" in opprofile.render(prof, "step")
    occ = prof["occupancy"]  # no native call in this step: all of its busy time is XLA's
    assert occ["span_ms"] > 0 and occ["native_pct"] == 0 and occ["xla_only_pct"] > 0
    assert occ["xla_only_pct"] + occ["idle_pct"] == pytest.approx(100)
    assert "only XLA's ops" in opprofile.render(prof, "step")
    assert (tmp_path / "hlo.txt").read_text() == compiled.as_text()  # the trace's op names, kept beside it
    assert opprofile.hlo_ops((tmp_path / "hlo.txt").read_text()).keys() >= {
        e["name"] for e in opprofile.trace_events(str(tmp_path)) if e["name"] in opprofile.hlo_ops(compiled.as_text())
    }


def test_profile_occupancy_splits_the_wall_time_between_native_calls_xla_ops_and_gaps():
    """occupancy: the union of the native calls' intervals, the rest of the ops' union, and the gaps, over the span
    from the first op's start to the last one's end (overlapping events counted once)."""
    from benchmarks import opprofile

    ops = {"w": {"target": "sonnet_winograd_bwd"}, "b": {"target": "sonnet_bnrelu_bwd"}, "f": {"target": ""}}
    ev = [  # native 0-40 and 30-60 (union 60), XLA 50-70 (10 of it beside no native call), gap 70-80, XLA 80-100
        {"name": "w", "ts": 0, "dur": 40},
        {"name": "b", "ts": 30, "dur": 30},
        {"name": "f", "ts": 50, "dur": 20},
        {"name": "f", "ts": 80, "dur": 20},
        {"name": "unknown", "ts": 200, "dur": 50},  # not an op of the program: ignored
    ]
    occ = opprofile.occupancy(ev, ops)
    assert occ["span_ms"] == pytest.approx(0.1)
    assert (occ["native_pct"], occ["xla_only_pct"], occ["idle_pct"]) == pytest.approx((60, 30, 10))


def test_winograd_rounds_rotate_and_isa_rows_set_the_kernels(monkeypatch):
    """bench_winograd's interleaved rounds start one row further along each round (no row always follows
    the same one), and an IMPL-avx2 row runs with SONNET_JAX_WINOGRAD_ISA=avx2 set only during its calls."""
    from benchmarks import bench_winograd as BW
    from sonnet_jax.ops import onednn

    calls = []
    times = BW._interleaved({k: (lambda k=k: calls.append(k)) for k in "abc"}, 3)
    assert calls == list("abc" + "abc" + "bca" + "cab") and all(len(t) == 3 for t in times.values())
    monkeypatch.delenv(onednn.WINOGRAD_ISA_ENV, raising=False)
    impl, env = BW._impl_of("winograd_native-avx2")
    seen = BW._with_env(lambda: os.environ.get(onednn.WINOGRAD_ISA_ENV), env)()
    assert (impl, seen, os.environ.get(onednn.WINOGRAD_ISA_ENV)) == ("winograd_native", "avx2", None)
    assert BW._impl_of("winograd_native") == ("winograd_native", {})


@needs_native_winograd
def test_winograd_tile_rows_compile_their_tile():
    """A row IMPL-fM (``--tiles``) compiles its convs with the native Winograd tile M, and a row without
    the suffix with the default; the setting is gone after the row's calls."""
    import jax.numpy as jnp

    from benchmarks import bench_winograd as BW
    from sonnet_jax.ops import onednn, tuning

    x, k, g = jnp.ones((1, 8, 9, 16)), jnp.ones((3, 3, 16, 16)), jnp.ones((1, 8, 9, 16))

    def tiles(label):
        impl, env = BW._impl_of(label)
        text = BW._with_env(lambda: tuning.fwd_bwd(impl).lower(x, k, g).compile().as_text(), env)()
        return {ln.split("tile = ")[1].split(" ")[0] for ln in text.splitlines() if "sonnet_winograd_" in ln}

    assert tiles("winograd_native-f4") == {"4"}
    assert tiles("winograd_native-avx2-tb18-f2") == {"2"}
    assert tiles("winograd_native") == {str(onednn.NATIVE_TILE)}
    assert onednn.WINOGRAD_TILE_ENV not in os.environ


@needs_native_winograd
def test_winograd_sepbwd_rows_compile_two_backward_calls():
    """A row IMPL[-fM]-sepbwd compiles each native Winograd backward as two calls (input and kernel
    gradient), a row without it as one; the setting is gone after the row's calls."""
    import jax.numpy as jnp

    from benchmarks import bench_winograd as BW
    from sonnet_jax.ops import onednn, tuning

    x, k, g = jnp.ones((1, 8, 9, 16)), jnp.ones((3, 3, 16, 16)), jnp.ones((1, 8, 9, 16))

    def calls(label):
        impl, env = BW._impl_of(label)
        text = BW._with_env(lambda: tuning.fwd_bwd(impl).lower(x, k, g).compile().as_text(), env)()
        return sorted(
            ln.split('custom_call_target="')[1].split('"')[0] for ln in text.splitlines() if "sonnet_winograd_" in ln
        )

    assert calls("winograd_native") == ["sonnet_winograd_bwd", "sonnet_winograd_fwd"]
    two = ["sonnet_winograd_bwd_data", "sonnet_winograd_bwd_weights", "sonnet_winograd_fwd"]
    assert calls("winograd_native-sepbwd") == calls("winograd_native-f4-sepbwd") == two
    assert onednn.WINOGRAD_FUSED_BWD_ENV not in os.environ


def test_step_rows_count_the_flops_of_direct_convolution():
    """The step rows' effective GFLOP/s count 3x the forward's convs and matmuls, nested jaxprs included:
    one strided conv and one matmul inside a jit against the hand count; the paper step at w = 2 is
    dominated by its eight 64 -> 64 full-resolution 3x3 convs."""
    import jax
    import jax.numpy as jnp

    from benchmarks import bench_winograd as BW
    from sonnet_jax.arch import conv_flops
    from sonnet_jax.models.registry import model_config
    from sonnet_jax.spec import FeatureSpec

    x, k, a, b = jnp.ones((2, 9, 11, 3)), jnp.ones((3, 3, 3, 5)), jnp.ones((4, 6)), jnp.ones((6, 7))
    conv = lambda x, k: jax.lax.conv_general_dilated(x, k, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"))  # noqa: E731
    f = jax.jit(lambda x, k, a, b: (conv(x, k), a @ b))
    got = BW._jaxpr_flops(jax.make_jaxpr(f)(x, k, a, b).jaxpr)
    assert got == conv_flops(x.shape, k.shape, 2, "valid") + 2 * 4 * 6 * 7
    total = BW.step_direct_flops(model_config("triplet-sonnet", "paper", w=2.0), FeatureSpec(), 1)
    wide = 3 * 8 * conv_flops((1, 90, 173, 64), (3, 3, 64, 64))
    assert wide < total < 1.1 * wide
    row = {"w": 2.0, "batch": 1, "impl": "lax", "steps_per_call": 4, "s_per_step": 2.0}
    row.update(eff_gflops=total / 2.0 / 1e9, pct_peak=50.0)
    assert f"| 2.00 | {total / 2e9:.0f} | 50% |" in BW.render({"step": [row]})


def test_list_prints_the_plan_of_a_size(capsys):
    assert bench_main.main(["list", "--size", "smoke"]) == 0
    out = capsys.readouterr().out
    labels = [c.label for c in suite.size_plan("smoke")["order"]]
    listed = [line.split(". ", 1)[1] for line in out.splitlines() if line[:4].strip().rstrip(".").isdigit()]
    assert listed == labels
    assert all(name in out for name in bench_main.CASES)


def test_a_case_runs_from_the_entry_point_with_its_arguments(monkeypatch):
    from benchmarks import bench_latency

    seen = []
    monkeypatch.setattr(bench_latency, "main", lambda argv: seen.append(argv) or 3)
    assert bench_main.main(["latency", "--ticks", "2", "--models", "triplet-tcn"]) == 3
    assert seen == [["--ticks", "2", "--models", "triplet-tcn"]]


@pytest.mark.parametrize("name", sorted(bench_main.CASES))
def test_every_case_answers_help_from_the_entry_point(name, capsys):
    with pytest.raises(SystemExit) as e:
        bench_main.main([name, "--help"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith("usage: ")


def test_the_benchmarks_have_one_entry_point():
    """Every module of benchmarks/ with a main() is a case of `python -m benchmarks`; none is a script of its
    own but bench_winograd (`python -m benchmarks.bench_winograd` is kept)."""
    root = os.path.dirname(bench_main.__file__)
    with_main, scripts = set(), set()
    for f in sorted(os.listdir(root)):
        if not f.endswith(".py") or f in ("__main__.py", "__init__.py"):
            continue
        text = open(os.path.join(root, f)).read()
        if "\ndef main(" in text:
            with_main.add(f[:-3])
        if 'if __name__ == "__main__"' in text:
            scripts.add(f[:-3])
    assert with_main == {mod for mod, _ in bench_main.CASES.values()}
    assert scripts == {"bench_winograd"}


@pytest.mark.slow
def test_a_step_call_of_several_steps_is_that_many_training_steps():
    """bench_winograd's step rows time calls of ``--steps-per-call`` steps (one scanned program, as the
    trainer's epoch): one call of 3 steps ends at the loss that 3 calls of the bare step end at."""
    import numpy as np

    from benchmarks import bench_winograd as BW
    from benchmarks.cases import shape_spec
    from sonnet_jax.models.registry import model_config

    cfg, (spec, _) = model_config("triplet-sonnet", "tiny"), shape_spec("tiny")  # small: compiles fast
    one, _, _ = BW.prepare_step(cfg, spec, 2, "lax", steps=1)
    three, _, _ = BW.prepare_step(cfg, spec, 2, "lax", steps=3)
    first = float(one())
    losses = [first, float(one()), float(one())]
    assert len(set(losses)) == 3  # the bare step moves: each call is one more step
    np.testing.assert_allclose(float(three()), losses[-1], rtol=1e-4)


@needs_onednn
def test_strided_part_times_each_pass_alone_per_mode():
    """bench_winograd --strided: each row runs its pass alone (the other cotangent's custom call is dropped:
    only its own counter moves) with the mode it names: gemm rows by GEMMs, native rows on the native strided
    kernels, conv rows on oneDNN, auto where the plan says."""
    from benchmarks import bench_winograd as BW
    from sonnet_jax.ops import onednn

    n0 = onednn.dgrad_gemm_calls(), onednn.wgrad_gemm_calls()
    s0 = onednn.strided_calls()
    rows = BW.strided_part(ws=(1.0,), batch=1, rounds=1, peak=100.0, log=lambda *a: None)
    moved = onednn.dgrad_gemm_calls() - n0[0], onednn.wgrad_gemm_calls() - n0[1]
    s1 = onednn.strided_calls()
    assert {(r["pass"], r["mode"]) for r in rows} == {("fwd", m) for m in ("conv", "native", "auto")} | {
        (p, m) for p in ("bwd_data", "bwd_weights") for m in BW.STRIDED_MODES
    }
    by = {(r["pass"], r["mode"]): r for r in rows}
    for p in ("bwd_data", "bwd_weights"):
        assert by[(p, "gemm")]["gemm"] and not by[(p, "conv")]["gemm"] and not by[(p, "native")]["gemm"]
    assert all(r["s"] > 0 and r["gflops"] > 0 for r in rows)
    assert all(by[(p, "native")]["runs_as"].startswith("native ") for p in onednn.STRIDED_PASSES)
    assert all(by[(p, "conv")]["runs_as"].startswith("oneDNN") for p in onednn.STRIDED_PASSES)
    # one untimed and one timed call per row: 2 per row on its own pass's counter only
    want = tuple(2 * sum(by[(p, m)]["gemm"] for m in BW.STRIDED_MODES) for p in ("bwd_data", "bwd_weights"))
    assert moved == want
    native = {
        p: 2 * sum(by[(p, m)]["runs_as"].startswith("native ") for m in BW.STRIDED_MODES if (p, m) in by)
        for p in onednn.STRIDED_PASSES
    }
    assert {p: s1[p] - s0[p] for p in onednn.STRIDED_PASSES} == native
    text = BW.render({"strided": rows})
    assert "| bwd_data | gemm | GEMMs |" in text and "| fwd | native | native avx" in text
    # --first: the one-channel first conv at w = 1, whose input gradient auto runs by GEMMs
    first = {(r["pass"], r["mode"]): r for r in BW.strided_part((1.0,), 1, 1, 100.0, lambda *a: None, first=True)}
    assert first[("bwd_data", "auto")]["gemm"] and not first[("bwd_weights", "auto")]["gemm"]
    assert first[("bwd_data", "auto")]["kernel"] == [3, 3, 1, 32]
    assert "first conv of a branch" in BW.render({"first": list(first.values())})
