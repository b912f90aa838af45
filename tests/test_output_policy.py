"""`windows --out`, `import --out` and `synth --out` (sessions directories) follow sonnet_jax.io.outdir:
nothing that is not their own product of the same kind is ever deleted or overwritten."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from sonnet_jax.cli import main
from sonnet_jax.data import windows as W
from sonnet_jax.data.formats import import_real
from sonnet_jax.data.session import read_meta, write_sessions_dir
from sonnet_jax.io.outdir import LockedOutput, OutputError
from tests.conftest import make_sessions

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    base = tmp_path_factory.mktemp("policy")
    root, sessions, events = make_sessions(base / "sessions", n_sessions=2, minutes=1.0)
    return root, sessions, events


def _build(source, out, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the conftest events have no food_to_mouth
        return W.build_windows(source, out, fps=5.0, **kw)


def _snapshot(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _user_folder(d: Path) -> Path:
    d.mkdir(parents=True)
    (d / "thesis.tex").write_text("years of work")
    (d / "manifest.json").write_text('{"format": "my-own-format"}')  # a marker of something else
    return d


@pytest.mark.parametrize("flags", [{}, {"overwrite": True}, {"force": True}])
def test_windows_never_touches_a_user_folder(src, tmp_path, flags):
    user = _user_folder(tmp_path / "mine")
    before = _snapshot(user)
    with pytest.raises(OutputError, match="not a sonnet-jax windows.*nothing in it is touched"):
        _build(src[0], user, **flags)
    assert _snapshot(user) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_windows_refuses_other_products_and_files(src, tmp_path):
    root = src[0]
    other = _copy_sessions(root, tmp_path)
    before = _snapshot(other)
    for flags in ({}, {"overwrite": True}):
        with pytest.raises(OutputError, match="holds a sonnet-jax sessions product"):
            _build(root, other, **flags)
    assert _snapshot(other) == before
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        _build(root, f)
    assert f.read_text() == "x"


def _copy_sessions(root, tmp_path):
    import shutil

    dst = tmp_path / "other_sessions"
    if not dst.exists():
        shutil.copytree(root, dst)
    return dst


@pytest.mark.parametrize("where", ["same", "inside", "parent"])
def test_windows_out_overlapping_the_source(src, where):
    root = src[0]
    out = {"same": root, "inside": root / "cache", "parent": root.parent}[where]
    before = _snapshot(root)
    with pytest.raises(OutputError, match="would overlap the input"):
        _build(root, out, overwrite=True)
    assert _snapshot(root) == before and not (root / "cache").exists()


def test_windows_out_holding_an_all_samples_file(tmp_path):
    d = tmp_path / "data"
    d.mkdir()
    npy = d / "all_samples.npy"
    np.save(npy, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(OutputError, match="would overlap the input"):
        W.build_windows(npy, d)
    assert npy.exists()


def test_windows_symlinked_out_builds_at_the_target(src, tmp_path):
    target = tmp_path / "big_disk" / "cache"
    target.mkdir(parents=True)
    link = tmp_path / "cache"
    link.symlink_to(target)
    out = _build(src[0], link)
    assert link.is_symlink() and Path(os.readlink(link)) == target
    assert (target / "manifest.json").exists() and W.load_windows(link)[0].manifest["fps"] == 5.0
    _build(src[0], link, force=True)  # replaced where it is: the link stays valid
    assert link.is_symlink() and link.resolve() == target.resolve() and (link / "x.npy").exists()
    leftovers = [p for d in (tmp_path, target.parent) for p in d.iterdir() if p.name.startswith(".tmp-")]
    assert leftovers == [] and out == target.resolve()
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(OutputError, match="dangling symbolic link"):
        _build(src[0], dangling)


def test_windows_lock_refuses_a_second_writer(src, tmp_path):
    out = tmp_path / "c"
    with LockedOutput(out, "windows"):
        with pytest.raises(OutputError, match="another sonnet-jax process is writing this windows"):
            _build(src[0], out)
    _build(src[0], out)


def test_killed_build_temp_is_cleaned_on_next_start(src, tmp_path):
    """kill -9 in the middle of a build leaves .tmp-c-PID; the next build removes it."""
    out = tmp_path / "c"
    code = (
        "import time, warnings; warnings.simplefilter('ignore'); from sonnet_jax.data import windows as W; "
        "real = W.bite_features\n"
        "def slow(*a, **k):\n    print('building', flush=True); time.sleep(60)\n"
        f"W.bite_features = slow\nW.build_windows({str(src[0])!r}, {str(out)!r}, fps=5.0)\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        assert p.stdout.readline().strip() == b"building", p.stderr.read().decode()
        tmp = tmp_path / f".tmp-c-{p.pid}"
        assert tmp.is_dir()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    time.sleep(0.05)
    assert tmp.is_dir() and not out.exists()
    _build(src[0], out)
    assert not tmp.exists() and (out / "manifest.json").exists()


# --------------------------------------------------------------------------------------------- sessions dirs


def test_sessions_dir_policy(src, tmp_path):
    _, sessions, events = src
    user = _user_folder(tmp_path / "mine")
    before = _snapshot(user)
    with pytest.raises(OutputError, match="not a sonnet-jax sessions"):
        write_sessions_dir(user, sessions, events, None, source="t", params={})
    assert _snapshot(user) == before
    out = write_sessions_dir(tmp_path / "s", sessions, events, None, source="t", params={"v": 1})
    (out / "sessions" / "99.npz").write_bytes(b"left from an older write")
    with pytest.raises(OutputError, match="holds a sessions directory already; pass --overwrite"):
        write_sessions_dir(out, sessions[:1], events, None, source="t", params={"v": 2}, overwrite=False)
    assert read_meta(out)["params"] == {"v": 1}
    write_sessions_dir(out, sessions[:1], events, None, source="t", params={"v": 2})  # same kind: replaced whole
    assert read_meta(out)["params"] == {"v": 2} and not (out / "sessions" / "99.npz").exists()
    assert sorted(p.name for p in (out / "sessions").iterdir()) == [f"{sessions[0].session}.npz"]
    with pytest.raises(OutputError, match="would overlap the input"):
        write_sessions_dir(out / "sub", sessions, events, None, source="t", params={}, protect=(out,))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_synth_cli_never_touches_a_user_folder(tmp_path, capsys):
    user = _user_folder(tmp_path / "mine")
    before = _snapshot(user)
    assert main(["synth", "--out", str(user), "--preset", "tiny", "--sessions", "1"]) == 2
    assert "not a sonnet-jax sessions" in capsys.readouterr().err
    assert _snapshot(user) == before


def test_import_policy(tmp_path, capsys):
    from tests.test_formats import _roots, _tiny_real

    raw = tmp_path / "raw"
    _tiny_real(raw, n=150)
    for out in (raw, raw / "openpose", raw / "openpose" / "sub", tmp_path):
        with pytest.raises(OutputError, match="would overlap the input"):
            import_real(out, **_roots(raw))
    user = _user_folder(tmp_path / "mine")
    before = _snapshot(user)
    with pytest.raises(OutputError, match="not a sonnet-jax sessions"):
        import_real(user, **_roots(raw))
    assert _snapshot(user) == before
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **_roots(raw))
        with pytest.raises(OutputError, match="holds a sessions directory already; pass --overwrite"):
            import_real(out, **_roots(raw))
        import_real(out, **_roots(raw), overwrite=True)
    args = [
        "import",
        "--openpose",
        str(raw / "openpose"),
        "--rtgene",
        str(raw / "rtgene"),
        "--speaking",
        str(raw / "speaking"),
        "--eaf",
        str(raw / "eaf"),
        "--out",
    ]
    assert main(args + [str(user)]) == 2 and "not a sonnet-jax sessions" in capsys.readouterr().err
    assert main(args + [str(out)]) == 2 and "--overwrite" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(args + [str(out), "--overwrite"]) == 0
    assert _snapshot(user) == before
