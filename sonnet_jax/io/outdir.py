"""The output-directory policy every command that writes a directory follows.

A command only ever deletes or replaces its own product of the same kind, recognised by the
format marker in the product's marker file:

    kind       marker file      "format" value starts with
    sessions   meta.json        sonnet-jax-sessions/
    windows    manifest.json    sonnet-jax-windows/
    run        config.json      sonnet-jax-run/
    bundle     manifest.json    sonnet-jax-bundle
    sweep      sweep.json       sonnet-jax-sweep/

`check_output` refuses (OutputError, a clear message) a path that is a file, a non-empty folder
that is not such a product, a product of another kind, or a folder that holds or lies inside a
protected input (the source of a cache, the run a bundle is exported from). A product of the same
kind is reported as such; whether it is reused, resumed or (with ``--overwrite``) replaced is the
command's choice, and `replace_dir` swaps a finished temporary folder in with two renames.

Temporary folders are siblings named ``.tmp-NAME-PID``; `clean_stale_temps` removes the ones whose
process is gone (on the next start of any command writing there). Locks: `output_lock` is a
`FileLock` beside the folder (``.NAME.lock``), so replacing the folder never removes its lock.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
from pathlib import Path

from sonnet_jax.io.locks import FileLock, pid_alive

KINDS: dict[str, tuple[str, str]] = {
    "sessions": ("meta.json", "sonnet-jax-sessions/"),
    "windows": ("manifest.json", "sonnet-jax-windows/"),
    "run": ("config.json", "sonnet-jax-run/"),
    "bundle": ("manifest.json", "sonnet-jax-bundle"),
    "sweep": ("sweep.json", "sonnet-jax-sweep/"),
}
TMP_RE = re.compile(r"^\.tmp-(?P<name>.+)-(?P<pid>\d+)(?:@(?P<host>[^/]+))?$")


class OutputError(ValueError):
    """An output path this command must not write to; the message says why and what to do."""


def marker_format(path: Path, kind: str) -> str | None:
    """The "format" value in `path`'s marker file for `kind`, or None (no marker, unreadable)."""
    fname, _ = KINDS[kind]
    p = Path(path) / fname
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    f = d.get("format") if isinstance(d, dict) else None
    return f if isinstance(f, str) else None


def kind_of(path: str | os.PathLike) -> str | None:
    """Which sonnet-jax product is at `path` (by its format marker), or None."""
    path = Path(path)
    if not path.is_dir():
        return None
    for kind, (_, prefix) in KINDS.items():
        f = marker_format(path, kind)
        if f is not None and f.startswith(prefix):
            return kind
    return None


def _is_within(a: Path, b: Path) -> bool:
    """a == b or a inside b (resolved paths)."""
    try:
        a.relative_to(b)
        return True
    except ValueError:
        return False


def check_output(path: str | os.PathLike, kind: str, *, protect: tuple = (), what: str | None = None) -> str:
    """May `path` be written as a `kind` product? Returns "new" (absent or an empty folder) or
    "same" (a product of this kind: the caller reuses, resumes or, when asked, replaces it).
    Raises OutputError otherwise. `protect`: input paths the output must neither be, hold, nor lie in."""
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}; choose from {sorted(KINDS)}")
    path = Path(path)
    what = what or f"the {kind} output"
    rp = path.resolve()
    for src in protect:
        if src is None:
            continue
        rs = Path(src).resolve()
        if _is_within(rs, rp) or _is_within(rp, rs):
            raise OutputError(
                f"{path}: {what} would overlap the input {src} (it is, holds or lies inside it); "
                "choose an --out outside the input"
            )
    if path.is_symlink() and not path.exists():
        raise OutputError(f"{path}: a dangling symbolic link; remove it or choose another --out")
    if not path.exists():
        return "new"
    if not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder; {what} is a folder: choose another --out")
    found = kind_of(path)
    if found == kind:
        return "same"
    entries = [e for e in path.iterdir() if not TMP_RE.match(e.name)]
    if not entries:
        return "new"
    if found is not None:
        raise OutputError(
            f"{path}: holds a sonnet-jax {found} product, not a {kind}; it is left as it is: choose another --out"
        )
    fname, _ = KINDS[kind]
    raise OutputError(
        f"{path}: a non-empty folder that is not a sonnet-jax {kind} (no {fname} with a "
        f"{KINDS[kind][1]!r} format marker); nothing in it is touched: choose an empty or new --out"
    )


def temp_sibling(path: str | os.PathLike, tag: str = "") -> Path:
    """A fresh temporary folder next to `path` (``.tmp-NAME-PID``), created empty."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{path.name}{tag}-{os.getpid()}"
    if tmp.exists() or tmp.is_symlink():
        _remove(tmp)
    tmp.mkdir()
    return tmp


def clean_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Remove ``.tmp-NAME*-PID`` siblings of `path` whose process (on this host) is gone."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    for e in path.parent.iterdir():
        m = TMP_RE.match(e.name)
        if not m or not m.group("name").startswith(path.name):
            continue
        host = m.group("host")
        if host not in (None, socket.gethostname()):
            continue
        if not pid_alive(int(m.group("pid"))):
            _remove(e)
            removed.append(e)
    return removed


def _remove(p: Path) -> None:
    if p.is_symlink() or p.is_file():
        p.unlink(missing_ok=True)
    elif p.exists():
        shutil.rmtree(p, ignore_errors=True)


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike, kind: str) -> Path:
    """Move the finished folder `tmp` to `final`. An existing `final` must be a `kind` product
    (check_output said "same"); it is renamed aside first and removed after the swap. A symbolic
    link at `final` is replaced by the folder itself (the link, not its target, goes)."""
    tmp, final = Path(tmp), Path(final)
    if final.is_symlink():
        final.unlink()
    elif final.exists():
        if kind_of(final) != kind and any(not TMP_RE.match(e.name) for e in final.iterdir()):
            raise OutputError(
                f"{final}: changed while this command ran; not a {kind} any more: left as it is, "
                f"the new product stays in {tmp}"
            )
        old = final.parent / f".tmp-{final.name}-old-{os.getpid()}"
        _remove(old)
        os.replace(final, old)
        os.replace(tmp, final)
        _remove(old)
        return final
    os.replace(tmp, final)
    return final


def output_lock(path: str | os.PathLike, *, wait: bool = False) -> FileLock:
    """The lock of output folder `path`: ``.NAME.lock`` beside it."""
    path = Path(path)
    return FileLock(path.parent / f".{path.name}.lock", wait=wait)


class LockedOutput:
    """``with LockedOutput(path, "windows") as out:`` holds the folder's lock (or raises OutputError
    naming the holder), and cleans stale temporary siblings first."""

    def __init__(self, path: str | os.PathLike, kind: str, *, wait: bool = False):
        self.path, self.kind = Path(path), kind
        self.lock = output_lock(self.path, wait=wait)

    def __enter__(self) -> "LockedOutput":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.lock.acquire():
            raise OutputError(
                f"{self.path}: another sonnet-jax process is writing this {self.kind} "
                f"({self.lock.describe_holder()}); wait for it or choose another --out"
            )
        clean_stale_temps(self.path)
        return self

    def __exit__(self, *exc) -> None:
        self.lock.release()
