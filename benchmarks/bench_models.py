"""Training-step throughput of the SoNNET in JAX (per conv impl) vs Keras 3 / TF, and folds vmapped vs sequential.

    python -m benchmarks models --steps 2 --w 2,1 --out bench.json

Sections (one run, side by side; absolute numbers drift on shared machines, compare ratios):
1. roofline: measured 2048 x 2048 fp32 matmul GFLOP/s;
2. one Triplet-SoNNET training step (fwd + bwd + Adam) at paper shapes (T=90, F=173, B=128) for each
   conv impl and for Keras 3 (TF backend, same architecture: benchmarks/keras_ref.py), per w, all
   compiled first and then timed in --steps interleaved rounds ("vs Keras": median over rounds of
   the per-round ratio); GFLOP/s from XLA's cost analysis of the same step with ConvSpec("lax");
3. N folds (default 8) in one vmapped step vs N sequential single-fold steps, at the quick preset
   (its own window shape, w and batch size: sonnet_jax.presets.PRESETS) and at paper T/F with a small
   per-fold batch (--fold-batch) and --fold-w; the sequential steps use each of --seq-impls ("auto"
   = the per-shape CPU choice of conv.resolve_impl). All variants of a setting are compiled first,
   then timed in --rounds interleaved rounds (each once per round), and "vs sequential" is the
   median over rounds of the fastest sequential variant's time / this variant's time.

A conv implementation (an --impls entry) is a ``ConvSpec(impl, precision)`` (sonnet_jax/ops/conv.py)
passed to the model next to its ModelConfig, as ``exec.conv_impl`` / ``exec.conv_precision`` reach
the trainer's models.

Prints a Markdown table and writes JSON (--out).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from sonnet_jax.models.registry import get_model, model_config
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.spec import FeatureSpec

LAX = ConvSpec("lax", "float32")  # the formulation XLA's cost analysis counts in full
AUTO = ConvSpec()  # the default: "auto", float32


def _sync(x):
    return jax.block_until_ready(x)


def matmul_roofline(n=2048, reps=5) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda a, b: a @ b)
    _sync(f(a, a))
    best = min(_timeit(lambda: _sync(f(a, a))) for _ in range(reps))
    return 2 * n**3 / best / 1e9


def _timeit(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def make_batch(spec, B, seed=0, folds=None):
    rng = np.random.default_rng(seed)
    lead = (folds, B) if folds else (B,)
    b = {k: rng.normal(size=lead + (spec.frames, spec.width)).astype(np.float32) for k in ("target", "left", "right")}
    b["bite"] = rng.uniform(0, 3, size=lead + (2,)).astype(np.float32)
    y = (rng.uniform(size=lead) < 0.3).astype(np.float32)
    return {k: jnp.asarray(v) for k, v in b.items()}, jnp.asarray(y)


def make_step(model, cfg, spec, lr=1e-4, conv: ConvSpec = AUTO):
    opt = optax.adam(lr)

    def step(params, stats, opt_state, batch, y, rng):
        def loss_fn(p):
            logits, new_stats = model.apply(
                {"params": p, "batch_stats": stats}, batch, cfg=cfg, spec=spec, train=True, rng=rng, conv=conv
            )
            loss = jnp.mean(optax.sigmoid_binary_cross_entropy(logits, y)) + model.l2_penalty(p, cfg)
            return loss, new_stats

        (loss, new_stats), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
        upd, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, upd), new_stats, opt_state, loss

    return opt, step


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _mem_gb(compiled) -> float:
    try:
        m = compiled.memory_analysis()
        return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**30
    except Exception:  # noqa: BLE001 - not every backend reports it
        return float("nan")


def available_gb() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("inf")


_LAX_GFLOP: dict = {}


def lax_gflop(shape_key, step_fn, cfg, conv: ConvSpec, *args) -> float:
    """GFLOP of the same step with ConvSpec("lax"): what every impl computes. XLA cannot count a
    custom call's work (oneDNN, the native Winograd),
    so GFLOP/s for every row use this count (NaN for a "lax" row: its own count is that one).
    step_fn(conv) -> the function to lower; shape_key (model, spec, B, folds) with cfg keys the
    count, so every impl of a setting shares one compile."""
    if conv.impl == "lax":
        return float("nan")
    key = (shape_key, cfg)
    if key not in _LAX_GFLOP:
        _LAX_GFLOP[key] = _flops(jax.jit(step_fn(LAX)).lower(*args).compile()) / 1e9
    return _LAX_GFLOP[key]


def prepare_jax_step(name, cfg, spec, B, folds=None, seed=0, conv: ConvSpec = AUTO):
    """Compile one training step (AOT) with conv formulation `conv` -> (run, info). run() does one
    step on the carried state and returns its loss (synced). folds: that many folds in one vmapped
    step. info has compile_s, gflop_per_step, mem_gb, or "error" when XLA's plan does not fit in
    memory (run is then None)."""
    model = get_model(name)
    opt, step = make_step(model, cfg, spec, conv=conv)
    keys = jax.random.split(jax.random.PRNGKey(seed), folds or 1)
    init = lambda k: model.init(k, cfg, spec, conv=conv)  # noqa: E731
    if folds:
        v = jax.vmap(init)(keys)
        opt_state = jax.vmap(opt.init)(v["params"])
        fn = jax.vmap(step)
        rngs = jax.random.split(jax.random.PRNGKey(seed + 1), folds)
    else:
        v = init(keys[0])
        opt_state = opt.init(v["params"])
        fn = step
        rngs = jax.random.PRNGKey(seed + 1)
    batch, y = make_batch(spec, B, seed, folds)
    t0 = time.perf_counter()
    compiled = (
        jax.jit(fn, donate_argnums=(0, 1, 2)).lower(v["params"], v["batch_stats"], opt_state, batch, y, rngs).compile()
    )
    info = {
        "compile_s": time.perf_counter() - t0,
        "gflop_per_step": _flops(compiled) / 1e9,
        "mem_gb": _mem_gb(compiled),
        "n_windows": B * (folds or 1),
    }
    wrap = jax.vmap if folds else (lambda f: f)
    info["gflop_lax"] = lax_gflop(
        (name, spec, B, folds),
        lambda c: wrap(make_step(model, cfg, spec, conv=c)[1]),
        cfg,
        conv,
        v["params"],
        v["batch_stats"],
        opt_state,
        batch,
        y,
        rngs,
    )
    avail = available_gb()
    if info["mem_gb"] > 0.9 * avail:
        return None, {**info, "error": f"skipped: XLA needs {info['mem_gb']:.1f} GB, {avail:.1f} GB available"}
    state = [v["params"], v["batch_stats"], opt_state]

    def run():
        p, s, o, loss = compiled(*state, batch, y, rngs)
        state[:] = [p, s, o]
        return _sync(loss)

    return run, info


def prepare_sequential_folds(name, cfg, spec, B, folds, seed=0, conv: ConvSpec = AUTO):
    """N independent single-fold steps one after another (one compile, reused) -> (run, info).

    Fold f gets the same init key, batch and dropout key as fold f of the vmapped step, so both do
    the same work (tests/test_benchmarks.py checks the losses agree)."""
    model = get_model(name)
    opt, step = make_step(model, cfg, spec, conv=conv)
    keys = jax.random.split(jax.random.PRNGKey(seed), folds)
    vs = [model.init(k, cfg, spec, conv=conv) for k in keys]
    states = [(v["params"], v["batch_stats"], opt.init(v["params"])) for v in vs]
    batch, y = make_batch(spec, B, seed, folds)
    batches = [({k: a[i] for k, a in batch.items()}, y[i]) for i in range(folds)]
    rngs = jax.random.split(jax.random.PRNGKey(seed + 1), folds)  # as the vmapped step: fold f, key f
    t0 = time.perf_counter()
    compiled = jax.jit(step, donate_argnums=(0, 1, 2)).lower(*states[0], *batches[0], rngs[0]).compile()
    info = {
        "compile_s": time.perf_counter() - t0,
        "gflop_per_step": folds * _flops(compiled) / 1e9,
        "n_windows": B * folds,
    }
    info["gflop_lax"] = folds * lax_gflop(
        (name, spec, B, None),
        lambda c: make_step(model, cfg, spec, conv=c)[1],
        cfg,
        conv,
        *states[0],
        *batches[0],
        rngs[0],
    )

    def run():
        losses = []
        for f in range(folds):
            p, s, o, loss = compiled(*states[f], *batches[f], rngs[f])
            states[f] = (p, s, o)
            losses.append(loss)
        return _sync(jnp.stack(losses))  # (folds,): the same work as the vmapped step's losses

    return run, info


def _summary(times, info, loss) -> dict:
    """The prepare step's info plus the timings of its runs (median seconds per step)."""
    dt = float(np.median(times))
    return {
        **info,
        "s_per_step": dt,
        "windows_per_s": info["n_windows"] / dt,
        "gflops": info["gflop_per_step"] / dt,
        "loss_finite": bool(np.all(np.isfinite(np.asarray(loss)))),
    }


def interleaved(runners: dict, rounds: int) -> dict:
    """Time each runner once per round, in turn, for `rounds` rounds (after one untimed call each).

    On a shared machine the load drifts over minutes; interleaving gives every variant the same
    drift, and a per-round ratio cancels most of it. Returns {label: (times, last loss)}."""
    losses = {k: r() for k, r in runners.items()}
    times = {k: [] for k in runners}
    for _ in range(max(rounds, 1)):
        for k, r in runners.items():
            t = time.perf_counter()
            losses[k] = r()
            times[k].append(time.perf_counter() - t)
    return {k: (times[k], losses[k]) for k in runners}


def bench_fold_setting(name, cfg, spec, B, folds, rounds, seq_impls, fold_impls, seed=0):
    """Sequential (per --seq-impls) and vmapped (per --fold-impls) fold steps, interleaved round by round.

    Each row gets ``vs_seq``: the median over rounds of (fastest sequential row's time in that round /
    this row's time in that round), the fastest sequential row being the one with the lowest median."""
    rows, runners = [], {}
    for mode, impls in (("sequential", seq_impls), ("vmapped", fold_impls)):
        for impl in impls:
            conv = ConvSpec(impl)
            if mode == "sequential":
                run, info = prepare_sequential_folds(name, cfg, spec, B, folds, seed, conv=conv)
            else:
                run, info = prepare_jax_step(name, cfg, spec, B, folds, seed, conv=conv)
            rows.append({"mode": f"{folds} {mode}", "impl": impl, **info})
            if run is not None:
                runners[len(rows) - 1] = run
    for i, (times, loss) in interleaved(runners, rounds).items():
        rows[i] = {**_summary(times, rows[i], loss), "times": times, "last_loss": np.asarray(loss).ravel().tolist()}
    seqs = [r for r in rows if "sequential" in r["mode"] and "times" in r]
    if seqs:
        ref = min(seqs, key=lambda r: r["s_per_step"])
        for r in rows:
            if "times" in r:
                r["vs_seq"] = float(np.median(np.asarray(ref["times"]) / np.asarray(r["times"])))
    return rows


KERAS_MEM_FACTOR = 1.6  # Keras/TF peak vs XLA's planned JAX step (B=128, w=2: JAX 15.2 GB, Keras OOM at 24 GB)


def prepare_keras_step(cfg, spec, B, seed=0, jax_mem_gb=None):
    """The same Triplet-SoNNET step in Keras 3 / TF (benchmarks/keras_ref.py) -> (run, info), like
    prepare_jax_step: run() does one train_on_batch (after one untimed tracing step in here)."""
    if jax_mem_gb is not None and KERAS_MEM_FACTOR * jax_mem_gb > 0.9 * available_gb():
        return None, {
            "error": f"skipped: Keras would need about {KERAS_MEM_FACTOR * jax_mem_gb:.0f} GB, "
            f"{available_gb():.1f} GB available (try --batch 32)"
        }
    try:
        import keras

        from benchmarks import keras_ref
    except ImportError as e:  # the [keras] extra is optional
        return None, {"error": f"keras not installed ({e})"}
    model = keras_ref.build_keras_sonnet(cfg, spec, triplet=True)
    model.compile(
        optimizer=keras.optimizers.Adam(1e-4), loss=keras.losses.BinaryCrossentropy(from_logits=True), jit_compile=False
    )
    batch, y = make_batch(spec, B, seed)
    xs = keras_ref.sonnet_inputs({k: np.asarray(a) for k, a in batch.items()})
    y = np.asarray(y)[:, None]
    t0 = time.perf_counter()
    model.train_on_batch(xs, y)  # traces the tf.function
    info = {"first_step_s": time.perf_counter() - t0, "n_windows": B, "gflop_per_step": float("nan")}
    return (lambda: float(np.asarray(model.train_on_batch(xs, y)).ravel()[0])), info


def impl_conv(impl: str) -> ConvSpec:
    """The ConvSpec of an --impls entry: "IMPL" (float32) or "IMPL:bf16" (bfloat16 mixed precision)."""
    base, _, prec = impl.partition(":")
    if prec not in ("", "bf16"):
        raise ValueError(f"impl suffix must be ':bf16', got {impl!r}")
    return ConvSpec(base, "bfloat16" if prec else "float32")


def bench_paper_setting(name, cfg, spec, B, steps, impls, keras=True):
    """Every JAX impl and Keras at one w, compiled first, then timed in `steps` interleaved rounds.

    "vs_keras" is the median over rounds of Keras' time / this row's time in the same round, so a
    drift of the machine's speed during the run cancels (the rows are not minutes apart)."""
    rows, runners = [], {}
    for impl in impls:
        run, info = prepare_jax_step(name, cfg, spec, B, conv=impl_conv(impl))
        rows.append({**info, "framework": "jax", "impl": impl})
        if run is not None:
            runners[impl] = run
    if keras:
        mems = [r["mem_gb"] for r in rows if not math.isnan(r.get("mem_gb", float("nan")))]
        run, info = prepare_keras_step(cfg, spec, B, jax_mem_gb=min(mems) if mems else None)
        rows.append({**info, "framework": "keras3-tf", "impl": "keras"})
        if run is not None:
            runners["keras"] = run
    timed = interleaved(runners, steps)
    for i, r in enumerate(rows):
        if r["impl"] in timed:
            times, loss = timed[r["impl"]]
            rows[i] = r = {**_summary(times, r, loss), "times": times}
            if "keras" in timed:
                r["vs_keras"] = float(np.median(np.asarray(timed["keras"][0]) / np.asarray(times)))
    return rows


def main(argv=None):
    from sonnet_jax.ops import native

    ap = argparse.ArgumentParser(
        prog="python -m benchmarks models", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument(
        "--steps",
        type=int,
        default=2,
        help="timed steps per configuration, after one untimed warm-up step (JAX and Keras)",
    )
    ap.add_argument("--w", default="2,1", help="SoNNET filter scales for the paper-shape step, comma-separated")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument(
        "--impls",
        default="lax,im2col",
        help="conv impls for the single-fold step (IMPL:bf16 = conv_precision bfloat16, e.g. onednn:bf16)",
    )
    ap.add_argument("--fold-impls", default="lax,im2col", help="conv impls for the vmapped-folds step")
    ap.add_argument("--seq-impls", default="lax,auto", help="conv impls for the sequential single-fold steps")
    ap.add_argument("--folds", type=int, default=8)
    ap.add_argument(
        "--rounds", type=int, default=5, help="interleaved rounds of the folds section (each variant once per round)"
    )
    ap.add_argument("--fold-batch", type=int, default=8, help="per-fold batch for the paper-T/F fold comparison")
    ap.add_argument("--fold-w", type=float, default=1.0, help="w for the paper-T/F fold comparison")
    ap.add_argument("--no-keras", action="store_true")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper-shape single-fold section")
    ap.add_argument("--no-folds", action="store_true", help="skip the folds section")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    a = ap.parse_args(argv)
    native.ensure_built()  # as the sonnet-jax command on first use: "auto" and "onednn" need the library

    name = "triplet-sonnet"
    paper_spec = FeatureSpec()  # 15 fps, 90 frames, 173 features
    res = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        },
        "args": vars(a),
        "roofline_gflops": matmul_roofline(),
        "paper": [],
        "folds": [],
    }
    print(f"matmul roofline (2048^2 fp32): {res['roofline_gflops']:.1f} GFLOP/s", flush=True)

    if not a.no_paper:
        for w in [float(x) for x in a.w.split(",") if x]:
            print(
                f"paper shapes, w={w:g}: compiling {a.impls} and Keras, then {a.steps} interleaved rounds", flush=True
            )
            for r in bench_paper_setting(
                name,
                model_config(name, "paper", w=w),
                paper_spec,
                a.batch,
                a.steps,
                a.impls.split(","),
                keras=not a.no_keras,
            ):
                r["w"] = w
                res["paper"].append(r)
                print({k: v for k, v in r.items() if k != "times"}, flush=True)

    if not a.no_folds:
        seq_impls, fold_impls = a.seq_impls.split(","), a.fold_impls.split(",")
        from benchmarks.cases import shape_spec

        quick_spec, quick_B = shape_spec("quick")
        settings = [
            ("quick", model_config(name, "quick"), quick_spec, quick_B),
            (f"paper T/F, w={a.fold_w:g}", model_config(name, "paper", w=a.fold_w), paper_spec, a.fold_batch),
        ]
        for label, cfg, spec, B in settings:
            print(
                f"folds, {label}: compiling {len(seq_impls) + len(fold_impls)} variants, "
                f"then {a.rounds} interleaved rounds",
                flush=True,
            )
            for r in bench_fold_setting(name, cfg, spec, B, a.folds, a.rounds, seq_impls, fold_impls):
                r.update(setting=label, B=B, T=spec.frames, w=cfg.w)
                res["folds"].append(r)
                print({k: v for k, v in r.items() if k not in ("times", "last_loss")}, flush=True)

    print()
    print(report(res))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=2)
    return res


def _ref_gflop(r) -> float:
    """The lax step's GFLOP for this row: its own count when it is the lax row, else gflop_lax."""
    if r.get("impl") == "lax":
        return r.get("gflop_per_step", float("nan"))
    return r.get("gflop_lax", float("nan"))


def report(res) -> str:
    roof = res["roofline_gflops"]
    lines = [f"matmul roofline: {roof:.1f} GFLOP/s ({res['machine']['cpus']} CPUs, jax {res['machine']['jax']})", ""]
    if res["paper"]:
        lines += [
            (
                f"Triplet-SoNNET training step, T=90 F=173 B={res['args']['batch']} (GFLOP: XLA's count of the lax "
                "step; all rows of a w timed in interleaved rounds, vs Keras = median over rounds of Keras' time / "
                "this row's)"
            ),
            "",
            "| w | impl | s/step | windows/s | vs Keras | GFLOP/step (XLA) | GFLOP/s | % roofline | peak GB |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for w in sorted({r["w"] for r in res["paper"]}, reverse=True):
            rows = [r for r in res["paper"] if r["w"] == w]
            ker = next((r for r in rows if r["impl"] == "keras" and "s_per_step" in r), None)
            # Every row does the arithmetic of the lax version: use that count for all GFLOP/s (XLA's
            # cost analysis counts a lax.scan body once and cannot see into oneDNN's custom calls)
            flop = next((_ref_gflop(r) for r in rows if not math.isnan(_ref_gflop(r))), float("nan"))
            for r in rows:
                if "s_per_step" not in r:
                    lines.append(
                        f"| {w:g} | {r['impl']} | {r.get('error', '')} | | | | | | "
                        f"{r.get('mem_gb', float('nan')):.1f} |"
                    )
                    continue
                g = r.get("gflop_per_step", flop) if math.isnan(flop) else flop
                gps = g / r["s_per_step"]
                vs = (
                    f"{r['vs_keras']:.2f}x"
                    if "vs_keras" in r
                    else f"{r['windows_per_s'] / ker['windows_per_s']:.2f}x"
                    if ker
                    else ""
                )
                lines.append(
                    f"| {w:g} | {r['impl']} | {r['s_per_step']:.2f} | {r['windows_per_s']:.2f} | {vs} | "
                    f"{g:.0f} | {gps:.1f} | {100 * gps / roof:.0f}% | {r.get('mem_gb', float('nan')):.1f} |"
                )
        lines.append("")
    if res["folds"]:
        lines += [
            (
                'Folds: vmapped vs sequential, interleaved round by round ("vs sequential": median over rounds '
                "of the fastest sequential row's time / this row's time; > 1 = faster per fold)"
            ),
            "",
            "| setting | mode | impl | B/fold | s/step | fold-windows/s | vs sequential | GFLOP/s |",
            "|---|---|---|---:|---:|---:|---:|---:|",
        ]
        for setting in dict.fromkeys(r["setting"] for r in res["folds"]):
            rows = [r for r in res["folds"] if r["setting"] == setting]
            seqs = [r for r in rows if "sequential" in r["mode"] and "s_per_step" in r]
            # GFLOP/s from the sequential lax step's count (the same arithmetic; a scan body counts once)
            flop = next((_ref_gflop(r) for r in seqs if not math.isnan(_ref_gflop(r))), None)
            for r in rows:
                if "s_per_step" not in r:
                    lines.append(f"| {setting} | {r['mode']} | {r['impl']} | {r['B']} | {r['error']} | | | |")
                    continue
                lines.append(
                    f"| {setting} | {r['mode']} | {r['impl']} | {r['B']} | {r['s_per_step']:.3f} | "
                    f"{r['windows_per_s']:.1f} | {r['vs_seq']:.2f}x | "
                    f"{(flop / r['s_per_step']) if flop else r['gflops']:.1f} |"
                )
    return "\n".join(lines)
