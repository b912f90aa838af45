"""`sonnet-jax env`: what this process runs with (and `--build`: the oneDNN convolutions)."""

from __future__ import annotations

import sys


def cmd_env(a) -> int:
    from sonnet_jax.hostenv import describe

    if a.build:
        from sonnet_jax.ops import onednn

        ok = onednn.ensure_built(verbose=True)
        print(
            f"oneDNN convolution: {'built and loaded' if ok else 'not available: ' + str(onednn.unavailable_reason())}",
            file=sys.stderr,
        )
    if a.calibrate:
        from sonnet_jax.ops import onednn, winograd

        onednn.ensure_built()
        for c in (64, 32):  # the SoNNET's full-resolution 3x3 convs at the paper window, w = 2 and w = 1
            rec = winograd.calibrate((90, 173), c, c)
            print(f"calibrated 90x173:{c}->{c}: {rec['choice']} ({rec['times']})", file=sys.stderr)
    print(describe())
    return 0


def register(sub) -> None:
    s = sub.add_parser("env", help="what this process runs with: jax backend, conv impl, oneDNN, bf16, huge pages")
    s.add_argument(
        "--build",
        action="store_true",
        help="build (once, cached) the oneDNN convolutions when a C++ compiler and the oneDNN wheel are here",
    )
    s.add_argument(
        "--calibrate",
        action="store_true",
        help="time the Winograd convs against the default at the paper shapes (about a minute) and cache "
        "which one conv_impl='auto' uses on this machine (SONNET_JAX_CONV_CALIBRATE=1: any shape on first use)",
    )
    s.set_defaults(fn=cmd_env)
