"""The one override syntax: ``KEY=VALUE`` strings (CLI ``--set train.lr=1e-3``) or TOML values
under the same keys (sweep files).

``KEY`` is ``section.field`` (``data``, ``model``, ``train``, ``exec``) or a bare field name where
only one section has it (``lr``, ``gamma``, ``batch_size``...); :func:`canonical_key` names the
field, :func:`sonnet_jax.config.coerce` parses the value by the field's type. Every key comes from
the dataclasses of :mod:`sonnet_jax.config`, so a new field is a new key without a change here.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import fields, replace

from sonnet_jax.config import SECTIONS, ConfigError, ExecConfig, RunConfig, coerce


def _field_map() -> dict[str, tuple[str, str]]:
    """Every accepted key -> (section, field): "section.field" always, bare "field" when unique."""
    out: dict[str, tuple[str, str]] = {}
    seen: dict[str, list[str]] = {}
    for s, cls in SECTIONS.items():
        for f in fields(cls):
            out[f"{s}.{f.name}"] = (s, f.name)
            seen.setdefault(f.name, []).append(s)
    for name, secs in seen.items():
        if len(secs) == 1:
            out[name] = (secs[0], name)
    return out


FIELD_MAP = _field_map()


def canonical_key(key: str) -> str:
    """ "lr" -> "train.lr"; "train.lr" -> "train.lr"; ConfigError for an unknown key."""
    k = key.strip().replace("-", "_")
    if k not in FIELD_MAP:
        ambiguous = [f"{s}.{k}" for s, cls in SECTIONS.items() if k in {f.name for f in fields(cls)}]
        if ambiguous:
            raise ConfigError(f"{key!r} is a field of several sections; write one of {ambiguous}")
        near = sorted(n for n in FIELD_MAP if "." in n and (k in n or n.split(".")[1].startswith(k[:3])))[:8]
        raise ConfigError(
            f"unknown setting {key!r}"
            + (f"; did you mean one of {near}?" if near else "; `sonnet-jax config --list` lists every key")
        )
    s, f = FIELD_MAP[k]
    return f"{s}.{f}"


def parse_set(item: str) -> tuple[str, str]:
    """ "train.lr=1e-3" -> ("train.lr", "1e-3")."""
    if "=" not in item:
        raise ConfigError(f"--set wants KEY=VALUE (e.g. train.lr=1e-3), got {item!r}")
    k, v = item.split("=", 1)
    return canonical_key(k), v


def apply_overrides(run: RunConfig, exe: ExecConfig, sets) -> tuple[RunConfig, ExecConfig]:
    """Apply overrides: an iterable of "KEY=VALUE" strings or (key, value) pairs, or a mapping."""
    items = sets.items() if isinstance(sets, dict) else sets
    per: dict[str, dict] = {s: {} for s in SECTIONS}
    for it in items:
        k, v = parse_set(it) if isinstance(it, str) else (canonical_key(it[0]), it[1])
        s, f = k.split(".")
        per[s][f] = coerce(SECTIONS[s], f, v, k)
    parts = {s: (replace(getattr(run, s), **per[s]) if per[s] else getattr(run, s)) for s in ("data", "model", "train")}
    return RunConfig(**parts), (replace(exe, **per["exec"]) if per["exec"] else exe)


def describe_keys() -> str:
    """Every override key with its default and doc comment (`sonnet-jax config --list`)."""
    lines = []
    for s, cls in SECTIONS.items():
        src = inspect.getsource(cls).splitlines()
        docs = {}
        for line in src:
            t = line.strip()
            if ":" in t and "#" in t and not t.startswith(("def", "#", "@")):
                docs[t.split(":")[0].strip()] = t.split("#", 1)[1].strip()
        for f in fields(cls):
            d = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            lines.append(f"{s}.{f.name} = {d!r}" + (f"    # {docs[f.name]}" if f.name in docs else ""))
    return "\n".join(lines)


def override(run: RunConfig, *sets) -> RunConfig:
    """`run` with the RunConfig overrides `sets` ("KEY=VALUE" strings or (key, value) pairs) applied."""
    return apply_overrides(run, ExecConfig(), sets)[0]
