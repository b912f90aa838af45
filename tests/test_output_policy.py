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
from sonnet_jax.data import cache as C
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
    assert (target / "manifest.json").exists() and C.load_windows(link)[0].manifest["fps"] == 5.0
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
    from tests.hhcd_fixtures import real_roots, tiny_real

    raw = tmp_path / "raw"
    tiny_real(raw, n=150)
    for out in (raw, raw / "openpose", raw / "openpose" / "sub", tmp_path):
        with pytest.raises(OutputError, match="would overlap the input"):
            import_real(out, **real_roots(raw))
    user = _user_folder(tmp_path / "mine")
    before = _snapshot(user)
    with pytest.raises(OutputError, match="not a sonnet-jax sessions"):
        import_real(user, **real_roots(raw))
    assert _snapshot(user) == before
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = import_real(tmp_path / "out", **real_roots(raw))
        with pytest.raises(OutputError, match="holds a sessions directory already; pass --overwrite"):
            import_real(out, **real_roots(raw))
        import_real(out, **real_roots(raw), overwrite=True)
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


# ------------------------------------------------------------------ no output inside another product (CLI)


def _marker(d: Path, kind: str, **extra) -> Path:
    """A product of `kind` as the policy sees it: its marker file, the format from the writing module."""
    import json

    from sonnet_jax.io.outdir import KINDS
    from sonnet_jax.runtime.manifest import FORMAT as BUNDLE_FORMAT
    from sonnet_jax.train.rundir import RUN_FORMAT

    fmt = {"run": RUN_FORMAT, "bundle": BUNDLE_FORMAT, "windows": C.FORMAT}[kind]
    d.mkdir(parents=True, exist_ok=True)
    (d / KINDS[kind][0]).write_text(json.dumps({"format": fmt, **extra}))
    (d / "payload.bin").write_bytes(b"precious " + kind.encode())
    return d


@pytest.fixture(scope="module")
def products(tmp_path_factory):
    """One product of each kind: real sessions and window cache, a real LOSO run (svm, tiny), and a
    train-deploy run and bundle by their markers."""
    base = tmp_path_factory.mktemp("products")
    root, _, _ = make_sessions(base / "sessions", n_sessions=4, minutes=1.0)
    cache = _build(root, base / "cache")
    run = base / "run"
    assert (
        main(["loso", "--model", "svm", "--preset", "tiny", "--cache", str(cache), "--out", str(run), "--quiet"]) == 0
    )
    (run / "curves.csv").write_text("fold,epoch,train_loss\n01,0,0.5\n")  # what train-deploy once overwrote
    deploy = _marker(base / "deploy", "run", mode="deploy", cache=str(cache))
    bundle = _marker(base / "bundle", "bundle")
    return {"sessions": root, "windows": cache, "run": run, "deploy": deploy, "bundle": bundle}


# every writing command, as argv for an --out path OUT (the products fixture gives P)
WRITERS = {
    "synth": lambda P, out: ["synth", "--out", out, "--preset", "tiny", "--sessions", "1"],
    "import": lambda P, out: [
        "import",
        *("--openpose", str(P["sessions"].parent / "raw" / "op"), "--rtgene", str(P["sessions"].parent / "raw" / "rt")),
        *("--eaf", str(P["sessions"].parent / "raw" / "eaf"), "--out", out),
    ],
    "windows": lambda P, out: ["windows", str(P["sessions"]), "--fps", "5", "--out", out],
    "loso": lambda P, out: ["loso", "--model", "svm", "--preset", "tiny", "--cache", str(P["windows"]), "--out", out],
    "train-deploy": lambda P, out: ["train-deploy", "--preset", "tiny", "--cache", str(P["windows"]), "--out", out],
    "sweep": lambda P, out: [
        "sweep",
        str(ROOT / "sweeps" / "quick.toml"),
        "--preset",
        "tiny",
        "--data",
        str(P["windows"]),
        "--out",
        out,
    ],
    "export": lambda P, out: ["export", str(P["deploy"]), "--out", out],
}


@pytest.mark.parametrize("outer", ["sessions", "windows", "run", "bundle"])
@pytest.mark.parametrize("cmd", list(WRITERS))
def test_no_writer_puts_its_output_inside_a_product(products, capsys, cmd, outer):
    """`loso --out CACHE/run` (then `windows --force CACHE` deleted the run) and every other writer
    with an --out inside a sessions directory, a cache, a run or a bundle: one-line refusal, the
    product untouched, no lock or temporary left in it."""
    prod = products[outer]
    before = _snapshot(prod)
    out = prod / "sub" / "out"
    for flag in ([], ["--overwrite"]) if cmd != "sweep" else ([],):  # a sweep is never replaced
        assert main(WRITERS[cmd](products, str(out)) + flag) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: "), err
        assert f"lies inside the sonnet-jax {outer}" in err or "overlap the input" in err, err
    assert _snapshot(prod) == before and not (prod / "sub").exists()
    assert sorted(p.name for p in prod.iterdir()) == sorted({Path(k).parts[0] for k in before})


def _holding(products, tmp_path, outer: str, inner: str) -> Path:
    """A copy of the `outer` product with an `inner` product inside it (as older versions allowed)."""
    import shutil

    d = tmp_path / outer
    shutil.copytree(products[outer], d, symlinks=True)
    _marker(d / "kept" / inner, inner)
    return d


# product-replacing commands, the outer product they replace, and the flag that asks for it
REPLACERS = [
    ("synth", "sessions", "--overwrite"),
    ("import", "sessions", "--overwrite"),
    ("windows", "windows", "--force"),
    ("windows", "windows", "--overwrite"),
    ("loso", "run", "--overwrite"),
    ("train-deploy", "deploy", "--overwrite"),
    ("export", "bundle", "--overwrite"),
]


@pytest.mark.parametrize(("cmd", "outer", "flag"), REPLACERS)
def test_no_replace_of_a_product_holding_another(products, tmp_path, capsys, cmd, outer, flag):
    inner = "run" if outer != "run" else "bundle"
    d = _holding(products, tmp_path, outer, inner)
    before = _snapshot(d)
    assert main(WRITERS[cmd](products, str(d)) + [flag]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"holds the sonnet-jax {inner} {d / 'kept' / inner}" in err, err
    assert _snapshot(d) == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


@pytest.mark.parametrize(
    ("cmd", "target", "says"),
    [("train-deploy", "run", "holds a LOSO run"), ("loso", "deploy", "holds a train-deploy run")],
)
def test_loso_and_train_deploy_refuse_each_others_run(products, tmp_path, capsys, cmd, target, says):
    """`train-deploy --out LOSO_RUN` overwrote its curves.csv and mixed a deploy checkpoint into it."""
    import shutil

    d = tmp_path / target
    shutil.copytree(products[target], d)
    before = _snapshot(d)
    for flag in ([], ["--overwrite"]):
        assert main(WRITERS[cmd](products, str(d)) + flag) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err, err
    assert _snapshot(d) == before and not (d / "checkpoints" / "fold-all").exists()


def test_python_api_refuses_the_other_commands_run(products, tmp_path):
    """The same refusal through the library (RunDir.prepare), not only in the CLI."""
    import json
    import shutil

    from sonnet_jax.config import ExecConfig, RunConfig
    from sonnet_jax.io.outdir import OutputError
    from sonnet_jax.train.rundir import RunDir

    d = tmp_path / "run"
    shutil.copytree(products["run"], d)
    cfg = json.loads((d / "config.json").read_text())
    run = RunConfig.from_dict(cfg["run"])
    before = _snapshot(d)
    meta = {k: cfg[k] for k in ("cache", "cache_key", "feature_spec") if k in cfg}
    for overwrite in (False, True):
        with pytest.raises(OutputError, match="holds a LOSO run"):
            RunDir(d).prepare(run, ExecConfig(), {**meta, "mode": "deploy"}, overwrite)
    assert _snapshot(d) == before
    assert RunDir(d).prepare(run, ExecConfig(), {**meta, "mode": "loso"}, False) is True
