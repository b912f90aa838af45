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
that is not such a product (a folder holding anything at all, hidden temporaries included, is not
empty), a product of another kind, a folder that holds or lies inside a protected input (the
source of a cache, the run a bundle is exported from), a path inside another product (only a
sweep holds products: its points and data), and a product that holds another product inside it.
A product of the same kind is reported as such; whether it is reused, resumed or (with
``--overwrite``) replaced is the command's choice. `check_run_mode` tells a LOSO run directory
from a train-deploy one.

Replacing (`replace_dir`), crash-safe at every step: the finished temporary folder
``.tmp-NAME-PID`` is swapped in with two renames, the old product first moved aside to
``.tmp-NAME-PID.old``; after the swap the old copy is renamed ``.tmp-NAME-PID.del`` and only then
deleted. `clean_stale_temps` (run under the folder's lock on the next start of any command writing
NAME, exact name only) finishes what a killed process left, by the owner's pid being gone:
``.tmp-NAME-PID`` and ``.tmp-NAME-PID.del`` are deleted; ``.tmp-NAME-PID.old`` is moved back to NAME
when NAME is missing (a kill between the renames), deleted when NAME holds a product of its kind
(a kill after the swap), and otherwise left alone and the command refused. Locks: `output_lock` is
a `FileLock` beside the folder (``.NAME.lock``), so replacing the folder never removes its lock.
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
TMP_RE = re.compile(r"^\.tmp-(?P<name>.+)-(?P<pid>\d+)(?:@(?P<host>[^/]+?))?(?:\.(?P<role>old|del))?$")
# the kinds that hold other products inside them by design (a sweep: its points' runs, its data)
CONTAINERS = ("sweep",)

# Test hook: called with the name of each step of replace_dir ("aside", "swap", "retire", "delete");
# a test makes it raise (or exit the process) to simulate a kill there.
FAULT_HOOK = None


def _fault(point: str) -> None:
    if FAULT_HOOK is not None:
        FAULT_HOOK(point)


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


def _product_ancestor(rp: Path) -> tuple[Path, str] | None:
    """The nearest folder above the resolved path `rp` that is a sonnet-jax product (not a sweep,
    which holds products by design), or None."""
    for anc in rp.parents:
        k = kind_of(anc)
        if k is not None and k not in CONTAINERS:
            return anc, k
    return None


def nested_product(path: str | os.PathLike) -> tuple[Path, str] | None:
    """A sonnet-jax product inside the folder `path` (below it, not `path` itself), or None.
    Symbolic links are not followed."""
    path = Path(path)
    names = {fname for fname, _ in KINDS.values()}
    for root, _dirs, files in os.walk(path):
        if root != str(path) and names.intersection(files):
            k = kind_of(root)
            if k is not None:
                return Path(root), k
    return None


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
    if (anc := _product_ancestor(rp)) is not None:
        raise OutputError(
            f"{path}: lies inside the sonnet-jax {anc[1]} {anc[0]}; {what} may not be written into another "
            "product (rebuilding or replacing that one would delete it): choose an --out outside it"
        )
    if path.is_symlink() and not path.exists():
        raise OutputError(f"{path}: a dangling symbolic link; remove it or choose another --out")
    if not path.exists():
        return "new"
    if not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder; {what} is a folder: choose another --out")
    found = kind_of(path)
    if found == kind:
        if kind not in CONTAINERS and (inner := nested_product(path)) is not None:
            raise OutputError(
                f"{path}: holds the sonnet-jax {inner[1]} {inner[0]} inside it; {path} is neither written nor "
                f"replaced while it does: move {inner[0]} out first"
            )
        return "same"
    if not any(path.iterdir()):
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


def run_mode(path: str | os.PathLike) -> str | None:
    """ "loso" or "deploy" for a run directory (its config.json "mode"), else None."""
    if kind_of(path) != "run":
        return None
    try:
        m = json.loads((Path(path) / "config.json").read_text(encoding="utf-8")).get("mode")
    except (OSError, ValueError, UnicodeDecodeError, AttributeError):
        return None
    return m if isinstance(m, str) else None


RUN_MODES = {"loso": "a LOSO run (sonnet-jax loso)", "deploy": "a train-deploy run (sonnet-jax train-deploy)"}


def check_run_mode(path: str | os.PathLike, mode: str) -> None:
    """Refuse (OutputError) a run directory `path` written by the other training command: a LOSO run
    is never trained into by train-deploy, nor a train-deploy run by loso, --overwrite or not."""
    found = run_mode(path)
    if found is not None and found != mode:
        raise OutputError(
            f"{path}: holds {RUN_MODES.get(found, repr(found))}, not {RUN_MODES.get(mode, repr(mode))}; "
            "it is left as it is: choose another --out"
        )


def temp_sibling(path: str | os.PathLike) -> Path:
    """A fresh temporary folder next to `path` (``.tmp-NAME-PID``), created empty."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".tmp-{path.name}-{os.getpid()}"
    if tmp.exists() or tmp.is_symlink():
        _remove(tmp)
    tmp.mkdir()
    return tmp


def _stale(path: Path) -> list[tuple[Path, str | None]]:
    """The temporaries of exactly `path`'s name (on this host) whose process is gone: (entry, role)."""
    out = []
    for e in path.parent.iterdir():
        m = TMP_RE.match(e.name)
        if not m or m.group("name") != path.name:
            continue
        if m.group("host") not in (None, socket.gethostname()):
            continue
        if not pid_alive(int(m.group("pid"))):
            out.append((e, m.group("role")))
    return out


def clean_stale_temps(path: str | os.PathLike) -> list[Path]:
    """Finish what killed processes left beside `path` (the module doc): remove its dead temporary
    and retired folders, restore an old copy moved aside by an interrupted replace. Only entries
    named for exactly `path`'s name are considered. Returns the entries removed. Raises OutputError
    when an old copy can neither be restored (`path` exists) nor retired (`path` is not a product
    of its kind): nothing is deleted then."""
    path = Path(path)
    removed = []
    if not path.parent.is_dir():
        return removed
    stale = _stale(path)
    olds = sorted(
        (e for e, role in stale if role == "old" and e.is_dir() and not e.is_symlink()), key=lambda e: e.stat().st_mtime
    )
    for e, role in stale:
        if role != "old":
            _remove(e)
            removed.append(e)
    for old in reversed(olds):  # the newest old copy first
        if not path.exists() and not path.is_symlink():
            os.replace(old, path)  # a kill between the two renames of a replace: the old product is back
            continue
        k = kind_of(old)
        if k is not None and kind_of(path) == k:
            _retire(old)  # the swap had completed: the old copy is what the replace was deleting
            removed.append(old)
            continue
        raise OutputError(
            f"{path}: a replace of it was interrupted and the earlier {k or 'folder'} is kept in {old}; "
            f"{path} is not a {k or 'product'} of that kind, so neither is deleted: move {old} back to "
            f"{path}, or delete the one you do not want"
        )
    return removed


def _retire(old: Path) -> None:
    """Delete an old copy: renamed ``.del`` first (one atomic step), so a kill while deleting leaves a
    folder the next start deletes, never a half-deleted ``.old`` copy taken for a product."""
    m = TMP_RE.match(old.name)
    dele = old.with_name(old.name[: -len(".old")] + ".del") if m and m.group("role") == "old" else old
    if dele != old:
        _remove(dele)
        os.replace(old, dele)
    _fault("delete")
    _remove(dele)


def _remove(p: Path) -> None:
    if p.is_symlink() or p.is_file():
        p.unlink(missing_ok=True)
    elif p.exists():
        shutil.rmtree(p, ignore_errors=True)


def replace_dir(tmp: str | os.PathLike, final: str | os.PathLike, kind: str) -> Path:
    """Move the finished folder `tmp` to `final`. An existing `final` must be a `kind` product
    holding no other product, or an empty folder (check_output said "same" or "new"); it is
    renamed aside (``.tmp-NAME-PID.old``) first and deleted after the swap, crash-safe at every
    step (the module doc). A symbolic link at `final` is replaced by the folder itself (the link,
    not its target, goes)."""
    tmp, final = Path(tmp), Path(final)
    if final.is_symlink():
        final.unlink()
    elif final.exists():
        found = kind_of(final)
        if found != kind and (not final.is_dir() or any(final.iterdir())):
            raise OutputError(
                f"{final}: changed while this command ran; not a {kind} any more: left as it is, "
                f"the new product stays in {tmp}"
            )
        if found == kind and kind not in CONTAINERS and (inner := nested_product(final)) is not None:
            raise OutputError(
                f"{final}: holds the sonnet-jax {inner[1]} {inner[0]} inside it; not replaced: move "
                f"{inner[0]} out first (the new product stays in {tmp})"
            )
        old = final.parent / f".tmp-{final.name}-{os.getpid()}.old"
        _remove(old)
        _fault("aside")
        os.replace(final, old)
        _fault("swap")
        os.replace(tmp, final)
        _fault("retire")
        _retire(old)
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
        try:
            clean_stale_temps(self.path)
        except BaseException:
            self.lock.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.lock.release()
