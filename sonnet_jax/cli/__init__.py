"""`sonnet-jax` command line: one module per job (data, train, deploy, env), each registering its
commands. Heavy imports happen inside each command."""

from __future__ import annotations

import argparse
import re
import sys

from sonnet_jax.cli import audit, data, deploy, env, train


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sonnet-jax", description="Fast LOSO sweeps of SoNNET bite-timing models (HHCD).")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod in (data, train, deploy, env, audit):
        mod.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as e:  # DataError is a ValueError
        print(f"error: {short_message(str(e))}", file=sys.stderr)
        return 2


# a quoted value (as repr writes it); an apostrophe inside a word ("file's") opens or closes none
_QUOTED = re.compile(
    r"(?<![A-Za-z])'(?:[^'\\\n]|\\.){61,}'(?![A-Za-z])" + "|" + r'(?<![A-Za-z])"(?:[^"\\\n]|\\.){61,}"(?![A-Za-z])'
)


def short_message(msg: str, limit: int = 60, most: int = 4000) -> str:
    """An error message as the command prints it: every quoted value longer than ``limit`` characters
    cut to its first ``limit`` (the raising code quotes input values with ``spec.shown``; this catches
    the rest), and the whole cut to ``most`` characters."""
    msg = _QUOTED.sub(lambda m: f"{m.group(0)[: limit + 1]}...{m.group(0)[0]} ({len(m.group(0)) - 2} characters)", msg)
    return msg if len(msg) <= most else f"{msg[:most]}... ({len(msg)} characters)"


def entry() -> int:
    """The ``sonnet-jax`` console script: once, re-executes itself with malloc on transparent huge
    pages (sonnet_jax/hostenv.py; ``SONNET_JAX_HUGEPAGES=0`` turns it off), then runs main()."""
    from sonnet_jax.hostenv import reexec_with_hugepages

    reexec_with_hugepages("sonnet_jax.cli", sys.argv[1:])
    return main()


if __name__ == "__main__":
    sys.exit(main())
