"""The window cache's content checks: each array file's sha256 and finite values, and the stamp
that lets a load skip the files unchanged since their last full check.

CACHE/verified.json (STAMP) records, under the digest of the manifest it was checked against, the
stat of each array file at its last full check (size, mtime, ctime, inode, device). A file whose
stat is unchanged and whose last change lies well before the stamp (not "racy") is not read again;
any other is scanned once (`scan_array`: its sha256 and its non-finite values in one read).
`check_integrity(verify=True)` scans every file regardless. The layout and the manifest are
`sonnet_jax.data.cache`'s.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from sonnet_jax.data.errors import DataError


def file_sha256(path: Path) -> str:
    """sha256 of a file, read in 1 MiB blocks; DataError naming the file when it is missing or unreadable."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except OSError as e:
        raise DataError(f"{path}: cannot be read ({e})") from None
    return h.hexdigest()


STAMP = "verified.json"  # the last full check's file stats (see check_integrity)
STAMP_FORMAT = "sonnet-jax-windows-verified/1"
_SCAN_CHUNK = 8 << 20
# A file changed less than this before the stamp was written is not trusted by the stamp ("racy":
# a write within one tick of the file system's clock may leave its times unchanged); it is scanned again.
_RACY_NS = 2_000_000_000


def scan_array(path: Path) -> tuple[str, int, int]:
    """One read of an .npy file: (sha256 of the whole file, number of non-finite values, flat index
    of the first one or -1). Only float arrays can hold non-finite values."""
    h = hashlib.sha256()
    bad, first, seen = 0, -1, 0
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read_header:
                raise ValueError(f".npy format version {version} (this build writes 1.0 or 2.0)")
            _, _, dtype = read_header[version](fh)
            offset = fh.tell()
            fh.seek(0)
            h.update(fh.read(offset))
            floating = dtype.kind == "f"
            step = _SCAN_CHUNK - _SCAN_CHUNK % dtype.itemsize if dtype.itemsize else _SCAN_CHUNK
            for chunk in iter(lambda: fh.read(step), b""):
                h.update(chunk)
                if floating:
                    a = np.frombuffer(chunk, dtype=dtype, count=len(chunk) // dtype.itemsize)
                    ok = np.isfinite(a)
                    if not ok.all():
                        k = np.flatnonzero(~ok)
                        first = seen + int(k[0]) if first < 0 else first
                        bad += len(k)
                    seen += len(a)
    except FileNotFoundError:
        raise DataError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: cannot be read ({e})") from None
    return h.hexdigest(), bad, first


def file_stats(folder: Path, names: tuple[str, ...]) -> dict:
    """name -> [size, mtime_ns, ctime_ns, inode, device] of each FOLDER/NAME.npy."""
    out = {}
    for a in names:
        st = os.stat(folder / f"{a}.npy")
        out[a] = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev]
    return out


def _trusted_arrays(cache: Path, names: tuple[str, ...], stats: dict, manifest_sha: str) -> set[str]:
    """The arrays the stamp vouches for: unchanged since the last full check (size, mtime, ctime,
    inode and device equal; the ctime changes on any write and cannot be set back), written well
    before the stamp, and under the same manifest.json."""
    p = cache / STAMP
    try:
        stamp = json.loads(p.read_text(encoding="utf-8"))
        stamp_ns = p.stat().st_mtime_ns
    except (OSError, ValueError, UnicodeDecodeError):
        return set()
    if not isinstance(stamp, dict) or stamp.get("format") != STAMP_FORMAT or stamp.get("manifest") != manifest_sha:
        return set()
    old = stamp.get("arrays")
    if not isinstance(old, dict):
        return set()
    return {a for a in names if old.get(a) == stats[a] and stats[a][2] + _RACY_NS < stamp_ns}


def write_stamp(cache: Path, stats: dict, manifest_sha: str) -> None:
    """Record a passed full check (quietly skipped where the cache is read-only)."""
    tmp = cache / f".{STAMP}.tmp-{os.getpid()}"
    try:
        tmp.write_text(json.dumps({"format": STAMP_FORMAT, "manifest": manifest_sha, "arrays": stats}), "utf-8")
        os.replace(tmp, cache / STAMP)
    except OSError:
        tmp.unlink(missing_ok=True)


def check_integrity(cache: Path, m: dict, names: tuple[str, ...], verify: bool) -> None:
    """Each array's sha256 against the manifest and every float array's values finite: one read of
    each file, skipped for the files a valid stamp vouches for (never with ``verify``)."""
    manifest_sha = file_sha256(cache / "manifest.json")
    stats = file_stats(cache, names)  # taken before the reads: a write during the check leaves the stamp invalid
    trusted = set() if verify else _trusted_arrays(cache, names, stats, manifest_sha)
    if trusted == set(names):
        return
    for a in names:
        if a in trusted:
            continue
        p = cache / f"{a}.npy"
        e = m["arrays"][a]
        digest, bad, first = scan_array(p)
        if bad:
            row = int(np.prod(e["shape"][1:], dtype=np.int64)) or 1
            raise DataError(
                f"{p}: array {a!r} of the window cache {cache} holds {bad} non-finite value(s) (NaN or Inf; "
                f"first in window {first // row}), which a build never writes"
                + ("" if digest == e["sha256"] else f", and its sha256 does not match 'arrays.{a}.sha256'")
                + ": the cache is damaged; rebuild it with `sonnet-jax windows SOURCE --out CACHE --force`"
            )
        if digest != e["sha256"]:
            raise DataError(
                f"{p}: content differs from the build (array {a!r} of the window cache {cache}: sha256 does not "
                f"match 'arrays.{a}.sha256'); rebuild it with `sonnet-jax windows SOURCE --out CACHE --force`"
            )
    write_stamp(cache, stats, manifest_sha)
