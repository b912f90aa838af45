"""`sonnet-jax env`: what this process runs with."""
from __future__ import annotations




def cmd_env(a) -> int:
    from sonnet_jax.hostenv import describe
    print(describe())
    return 0


def register(sub) -> None:
    s = sub.add_parser("env", help="what this process runs with: jax backend, conv impl, oneDNN, huge pages")
    s.set_defaults(fn=cmd_env)
