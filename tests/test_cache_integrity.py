"""A window cache is verified on load: sizes, shapes, every manifest field, every array's digest and
finite values, always (verified.json spares re-reading unchanged files; `--verify` reads them all);
a tampered cache is refused naming the file, the array or the field."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from sonnet_jax.cli import main
from sonnet_jax.data import cache as C
from sonnet_jax.data import integrity as I
from sonnet_jax.data import windows as W
from sonnet_jax.data.errors import DataError


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    from tests.conftest import make_sessions

    base = tmp_path_factory.mktemp("integrity")
    root, _, _ = make_sessions(base / "sessions", n_sessions=2, minutes=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the conftest events have no food_to_mouth
        return root, W.build_windows(root, base / "cache", fps=5.0)


@pytest.fixture
def cache(built, tmp_path):
    """A fresh copy of one built cache per test."""
    return Path(shutil.copytree(built[1], tmp_path / "cache"))


def _manifest(cache):
    return json.loads((cache / "manifest.json").read_text())


def _write_manifest(cache, m, redigest: bool):
    if redigest:  # a deliberate edit that also recomputes the field digests
        m["fields_sha256"] = {k: C.json_digest(v) for k, v in m.items() if k != "fields_sha256"}
    (cache / "manifest.json").write_text(json.dumps(m))


def _edit(field_path, value, redigest=False):
    def apply(cache):
        m = _manifest(cache)
        d = m
        for k in field_path[:-1]:
            d = d[k]
        d[field_path[-1]] = value(d[field_path[-1]]) if callable(value) else value
        _write_manifest(cache, m, redigest)

    return apply


def _truncate(name, keep=0.5):
    def apply(cache):
        p = cache / f"{name}.npy"
        b = p.read_bytes()
        p.write_bytes(b[: int(len(b) * keep)])

    return apply


def _narrow_x(cache):
    x = np.load(cache / "x.npy")
    np.save(cache / "x.npy", x[..., :-1])


def _mmap_past_end(cache):
    """x.npy truncated and the manifest's byte count edited to match (digests recomputed): the
    header still promises more data than the file has."""
    _truncate("x", 0.7)(cache)
    m = _manifest(cache)
    m["arrays"]["x"]["bytes"] = (cache / "x.npy").stat().st_size
    _write_manifest(cache, m, redigest=True)


def _swap_groups(cache):
    m = _manifest(cache)
    g = m["feature_spec"]["groups"]
    g[0], g[1] = g[1], g[0]
    return m


CASES = [
    # id, tamper, fragment (the file named is manifest.json unless the fragment names another)
    ("truncated_x", _truncate("x"), r"x.npy: \d+ bytes, but the manifest's 'arrays.x.bytes' says"),
    ("empty_x", _truncate("x", 0), r"x.npy: 0 bytes"),
    ("narrow_x", _narrow_x, r"x.npy: \d+ bytes, but the manifest's 'arrays.x.bytes'"),
    ("truncated_label", _truncate("label", 0.9), r"label.npy: \d+ bytes"),
    ("missing_bite", lambda c: (c / "bite.npy").unlink(), r"bite.npy: missing from the window cache"),
    ("mmap_past_end", _mmap_past_end, r"x.npy: not a readable .npy array \(mmap length is greater than file size"),
    ("edited_fps", _edit(["fps"], 10.0), r"manifest.json: field 'fps' was changed after the build"),
    (
        "edited_groups",
        lambda c: _write_manifest(c, _swap_groups(c), False),
        r"manifest.json: field 'feature_spec' was changed after the build",
    ),
    (
        "edited_counts",
        _edit(["counts_per_session", "01", "positive"], lambda v: v + 1),
        r"manifest.json: field 'counts_per_session' was changed",
    ),
    ("redigested_fps", _edit(["fps"], 10.0, redigest=True), r"manifest.json: field 'frames' is 30, but 10 fps"),
    (
        "redigested_groups",
        lambda c: _write_manifest(c, _swap_groups(c), True),
        r"manifest.json: field 'feature_spec.groups' is \['face', 'body'",
    ),
    (
        "redigested_counts",
        _edit(["counts_per_session", "01", "positive"], lambda v: v + 1, redigest=True),
        r"manifest.json: field 'counts_per_session' does not match session.npy / label.npy",
    ),
    (
        "redigested_n_positive",
        _edit(["n_positive"], lambda v: v - 1, redigest=True),
        r"manifest.json: field 'n_positive' is \d+, label.npy has",
    ),
    (
        "removed_field",
        lambda c: _write_manifest(c, {k: v for k, v in _manifest(c).items() if k != "frames"}, False),
        r"manifest.json: missing field\(s\) \['frames'\]",
    ),
    (
        "old_format",
        _edit(["format"], "sonnet-jax-windows/1", redigest=True),
        r"manifest.json: field 'format' is 'sonnet-jax-windows/1': built by another sonnet-jax version",
    ),
    (
        "invalid_json",
        lambda c: (c / "manifest.json").write_text('{"format": "sonnet-jax-win'),
        r"manifest.json: invalid JSON",
    ),
    (
        "not_utf8",
        lambda c: (c / "manifest.json").write_bytes(b'{"format": "\xff\xfe"}'),
        r"manifest.json: not UTF-8 text",
    ),
]


@pytest.mark.parametrize("name,tamper,fragment", CASES, ids=[c[0] for c in CASES])
def test_tampered_cache_is_refused(cache, name, tamper, fragment):
    C.load_windows(cache)
    tamper(cache)
    with pytest.raises(DataError, match=fragment):
        C.load_windows(cache)


def _flip_byte(p, offset_from_end=3):
    b = bytearray(p.read_bytes())
    b[-offset_from_end] ^= 0x01
    p.write_bytes(bytes(b))


def _permute_labels(cache):
    """A permutation within one session: the counts in the manifest still match."""
    p = cache / "label.npy"
    lab = np.load(p)
    sess = np.load(cache / "session.npy")
    idx = np.nonzero(sess == sess[0])[0]
    lab[idx] = lab[idx][::-1].copy()
    assert not (lab == np.load(p)).all()
    np.save(p, lab)


@pytest.mark.parametrize("name", ["bite", "label", "start_frame", "x"])
@pytest.mark.parametrize("keep_times", [False, True], ids=["", "times_restored"])
def test_same_size_edit_is_refused_without_verify(cache, name, keep_times):
    """A same-size edit passes the size and shape checks, and is refused by default anyway (also
    when the edit puts the file's modification time back)."""
    p = cache / f"{name}.npy"
    C.load_windows(cache)  # a full check, recorded in verified.json
    assert (cache / I.STAMP).is_file()
    st = p.stat()
    _permute_labels(cache) if name == "label" else _flip_byte(p)
    if keep_times:
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert p.stat().st_size == st.st_size
    with pytest.raises(DataError, match=rf"{name}.npy: content differs from the build \(array '{name}' of the window"):
        C.load_windows(cache)
    with pytest.raises(DataError, match=rf"{name}.npy: content differs"):
        C.load_windows(cache, verify=True)


def _nan_bytes(cache, window=3, redigest=False):
    """NaN bytes written over part of one window of x.npy (same size); with `redigest` the manifest's
    sha256 of x is recomputed too, so only the finite-values check can see it."""
    x = np.load(cache / "x.npy", mmap_mode="r+")
    x[window, 1, 2, :5] = np.nan
    x.flush()
    del x
    if redigest:
        m = _manifest(cache)
        m["arrays"]["x"]["sha256"] = hashlib.sha256((cache / "x.npy").read_bytes()).hexdigest()
        _write_manifest(cache, m, redigest=True)


@pytest.mark.parametrize("redigest", [False, True], ids=["", "redigested"])
def test_nan_bytes_in_x_are_refused_naming_the_cache(cache, redigest):
    C.load_windows(cache)
    _nan_bytes(cache, redigest=redigest)
    with pytest.raises(DataError) as e:
        C.load_windows(cache)
    msg = str(e.value)
    assert f"{cache / 'x.npy'}: array 'x' of the window cache {cache} holds 5 non-finite value(s)" in msg
    assert "first in window 3" in msg and "rebuild" in msg
    assert ("sha256 does not match" in msg) != redigest


def test_nan_bytes_fail_the_cli_and_loso_with_the_cache_named(cache, capsys, tmp_path):
    _nan_bytes(cache)
    assert main(["windows", str(cache), "--verify"]) == 2
    err = capsys.readouterr().err
    assert "x.npy: array 'x' of the window cache" in err and "non-finite" in err and "Traceback" not in err
    out = str(tmp_path / "r")
    rc = main(["loso", "--cache", str(cache), "--model", "logistic-sgd", "--preset", "tiny", "--out", out])
    err = capsys.readouterr().err
    assert rc == 2 and "x.npy: array 'x' of the window cache" in err and "learning" not in err


def test_stamp_spares_the_reread_of_unchanged_files(cache, monkeypatch):
    """verified.json vouches for files unchanged since a full check (once they are older than the
    file system's clock tick): those are not read again; a replaced file and --verify are."""
    scanned = []
    real = I.scan_array
    monkeypatch.setattr(I, "scan_array", lambda p: scanned.append(p.stem) or real(p))
    C.load_windows(cache)  # the copy is new: every file is read once
    assert sorted(scanned) == sorted(C.ARRAYS)
    monkeypatch.setattr(I, "_RACY_NS", -(10**12))  # as if the files were written long before the stamp
    C.load_windows(cache)  # rewrite the stamp with the files now trusted
    scanned.clear()
    C.load_windows(cache)
    assert scanned == []
    C.load_windows(cache, verify=True)
    assert sorted(scanned) == sorted(C.ARRAYS)
    scanned.clear()
    tmp = cache / "new-bite.npy"
    b = np.load(cache / "bite.npy")
    b[0, 0] += 1.0
    np.save(tmp, b)
    os.replace(tmp, cache / "bite.npy")  # same size, new file
    with pytest.raises(DataError, match="bite.npy: content differs"):
        C.load_windows(cache)
    assert scanned == ["bite"]


def test_stamp_of_another_manifest_is_not_trusted(cache, monkeypatch):
    monkeypatch.setattr(I, "_RACY_NS", -(10**12))
    C.load_windows(cache)
    C.load_windows(cache)
    m = _manifest(cache)
    (cache / "manifest.json").write_text(json.dumps(m, indent=1))  # same fields, other bytes
    scanned = []
    real = I.scan_array
    monkeypatch.setattr(I, "scan_array", lambda p: scanned.append(p.stem) or real(p))
    C.load_windows(cache)
    assert sorted(scanned) == sorted(C.ARRAYS)


def test_read_only_cache_loads_without_a_stamp(cache, monkeypatch):
    monkeypatch.setattr(I.os, "replace", lambda *a: (_ for _ in ()).throw(PermissionError("read-only")))
    (cache / I.STAMP).unlink()
    C.load_windows(cache)
    assert not (cache / I.STAMP).exists() and not list(cache.glob(".verified*"))


def test_manifest_records_array_sizes_and_digests(cache):
    m = _manifest(cache)
    for a in C.ARRAYS:
        p = cache / f"{a}.npy"
        e = m["arrays"][a]
        assert e["bytes"] == p.stat().st_size
        assert e["sha256"] == hashlib.sha256(p.read_bytes()).hexdigest()
        arr = np.load(p)
        assert e["shape"] == list(arr.shape)
    assert set(m["fields_sha256"]) == set(m) - {"fields_sha256"}


def test_cli_verify(cache, capsys):
    assert main(["windows", str(cache), "--verify"]) == 0
    assert "sha256 verified" in capsys.readouterr().out
    _flip_byte(cache / "bite.npy")
    assert main(["windows", str(cache)]) == 2
    assert "window cache already" in capsys.readouterr().err
    assert main(["windows", str(cache), "--verify"]) == 2
    err = capsys.readouterr().err
    assert "bite.npy: content differs" in err and "Traceback" not in err


def test_damaged_matching_cache_is_rebuilt(built, tmp_path):
    root, cache = built[0], Path(shutil.copytree(built[1], tmp_path / "c2"))
    _truncate("x")(cache)
    with pytest.warns(UserWarning, match="damaged.*rebuilding"):
        W.build_windows(root, cache, fps=5.0)
    C.load_windows(cache, verify=True)
