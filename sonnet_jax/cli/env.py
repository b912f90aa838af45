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
    print(describe())
    return 0


def register(sub) -> None:
    s = sub.add_parser("env", help="what this process runs with: jax backend, conv impl, oneDNN, bf16, huge pages")
    s.add_argument(
        "--build",
        action="store_true",
        help="build (once, cached) the oneDNN convolutions when a C++ compiler and the oneDNN wheel are here",
    )
    s.set_defaults(fn=cmd_env)
