"""Batch norm of a ReLU in training mode at the SoNNET's full-resolution shapes: XLA (flax
``nn.BatchNorm(nn.relu(y))``) against the native fused op (sonnet_jax/ops/bnrelu.py), forward + backward
(the gradient of a weighted sum of the output w.r.t. y, gamma and beta), interleaved rounds.

    python -m benchmarks bnrelu --batch 32 --channels 64,32 --rounds 7

Rows per channel count (w = 2: 64, w = 1: 32) and implementation: best wall seconds, the CPU seconds of
that call (user + system, both cores) and the effective memory bandwidth (bytes of the tensors each pass
must stream at least: y read twice and the output written, forward; y and the cotangent read twice
and dy written, backward; over the best time). ``-avx2`` rows run the native op's AVX2 kernels.
"""

from __future__ import annotations

import argparse
import os
import resource
import time

import numpy as np

HW = (90, 173)


def _fns(batch: int, c: int):
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from sonnet_jax.arch import BN_EPS
    from sonnet_jax.ops import bnrelu

    rng = np.random.default_rng(c)
    y = jnp.asarray(rng.normal(size=(batch, *HW, c)) + 0.2, jnp.float32)
    ct = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    g = jnp.asarray(1 + 0.1 * rng.normal(size=(c,)), jnp.float32)
    b = jnp.asarray(0.1 * rng.normal(size=(c,)), jnp.float32)
    bn = nn.BatchNorm(use_running_average=False, momentum=0.99, epsilon=BN_EPS, use_fast_variance=False)
    stats = {"mean": jnp.zeros((c,)), "var": jnp.ones((c,))}

    def xla(y, g, b):
        out, _ = bn.apply(
            {"params": {"scale": g, "bias": b}, "batch_stats": stats}, nn.relu(y), mutable=["batch_stats"]
        )
        return jnp.vdot(out, ct)

    def native(y, g, b):
        return jnp.vdot(bnrelu.bn_relu(y, g, b, BN_EPS)[0], ct)

    out = {}
    for name, f in (("xla", xla), ("native", native)):
        c_f = jax.jit(jax.grad(f, (0, 1, 2))).lower(y, g, b).compile()
        out[name] = lambda c_f=c_f: jax.block_until_ready(c_f(y, g, b))
    return out


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv=None) -> list:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--channels", default="64,32")
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args(argv)
    from sonnet_jax.hostenv import cpu_line
    from sonnet_jax.ops import native

    native.ensure_built()
    print(f"[bnrelu] {cpu_line()}")
    rows = []
    for c in (int(v) for v in a.channels.split(",")):
        fns = _fns(a.batch, c)
        labels = ["xla", "native", "native-avx2"]
        run = {"xla": fns["xla"], "native": fns["native"], "native-avx2": fns["native"]}
        for f in fns.values():
            f()
        best = {k: (float("inf"), 0.0) for k in labels}
        for r in range(a.rounds):
            for k in labels[r % 3 :] + labels[: r % 3]:
                os.environ["SONNET_JAX_WINOGRAD_ISA"] = "avx2" if k.endswith("avx2") else "auto"
                c0, t0 = _cpu(), time.perf_counter()
                run[k]()
                dt, dc = time.perf_counter() - t0, _cpu() - c0
                if dt < best[k][0]:
                    best[k] = (dt, dc)
        os.environ.pop("SONNET_JAX_WINOGRAD_ISA", None)
        nbytes = 4 * a.batch * HW[0] * HW[1] * c * (3 + 5)  # forward: 2 reads + 1 write; backward: 4 reads + 1 write
        for k in labels:
            dt, dc = best[k]
            row = {"channels": c, "impl": k, "batch": a.batch, "s": dt, "cpu_s": dc, "gb_s": nbytes / dt / 1e9}
            rows.append(row)
            print(
                f"[bnrelu] B={a.batch} 90x173x{c} {k:12s} fwd+bwd {dt * 1e3:7.1f} ms (CPU {dc * 1e3:6.1f} ms), "
                f"{row['gb_s']:.1f} GB/s effective",
                flush=True,
            )
    return rows
