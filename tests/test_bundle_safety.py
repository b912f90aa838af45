"""Untrusted bundles: tampered files and manifests (with recomputed digests) are refused at load, with a
clear BundleError; `export --out` follows the output-directory policy."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from sonnet_jax.deploy.export import export_bundle
from sonnet_jax.io.outdir import OutputError
from sonnet_jax.models.registry import MODEL_NAMES, get_model, model_config
from sonnet_jax.runtime import BundleError, load_bundle, read_safetensors, write_safetensors
from sonnet_jax.runtime.codec import flatten
from sonnet_jax.runtime.manifest import expected_shapes, file_sha256, manifest_digest
from sonnet_jax.spec import FeatureSpec
from tests.run_fixtures import make_run


@pytest.fixture(scope="module")
def good(tiny_data, tmp_path_factory):  # noqa: F811
    _, cache = tiny_data
    root = tmp_path_factory.mktemp("safety")
    run = make_run(root / "run", cache, "couplet-sonnet")
    return export_bundle(run, root / "bundle"), run, cache


def tampered(src: Path, dst: Path, *, manifest=None, tensors=None, files=None) -> Path:
    """A copy of bundle `src` edited by `manifest(m)` / `tensors(t)` / `files(dst)`, with the weights'
    sha256 and size and the manifest digest recomputed (an edit, not an accident)."""
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    if tensors is not None:
        t, meta = read_safetensors(dst / "weights.safetensors")
        tensors(t)
        write_safetensors(dst / "weights.safetensors", t, meta)
        m["files"]["weights.safetensors"] = {
            "sha256": file_sha256(dst / "weights.safetensors"),
            "bytes": (dst / "weights.safetensors").stat().st_size,
        }
    if files is not None:
        files(dst, m)
    if manifest is not None:
        manifest(m)
    m["manifest_sha256"] = manifest_digest(m)
    (dst / "manifest.json").write_text(json.dumps(m))
    return dst


def _set(path: str, value):
    def f(m):
        node = m
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return f


def _del(path: str):
    def f(m):
        node = m
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[k]
        del node[keys[-1]]

    return f


def _swap(groups: list, a: str, b: str) -> None:
    """Swap groups ``a`` and ``b`` (of equal width) in a manifest layout list, in place."""
    i, j = (next(k for k, g in enumerate(groups) if g["name"] == n) for n in (a, b))
    groups[i], groups[j] = groups[j], groups[i]


MANIFEST_CASES = [
    ("missing inputs.full_frame", _del("inputs.full_frame"), "lacks 'inputs.full_frame'"),
    ("missing robot.sample_every_s", _del("robot.sample_every_s"), "lacks 'robot.sample_every_s'"),
    ("missing decision", _del("decision"), "lacks 'decision.threshold'"),
    ("threshold NaN", _set("decision.threshold", float("nan")), "'decision.threshold' must be a finite number"),
    (
        "threshold 0.01",
        _set("decision.threshold", 0.01),
        r"'decision.threshold' must be a finite number in \[0.1, 0.9\]",
    ),
    ("threshold 1.5", _set("decision.threshold", 1.5), "'decision.threshold'"),
    ("threshold text", _set("decision.threshold", "0.5"), "'decision.threshold'"),
    ("threshold bool", _set("decision.threshold", True), "'decision.threshold'"),
    ("sample_every_s 0", _set("robot.sample_every_s", 0), "'robot.sample_every_s'"),
    ("sample_every_s inf", _set("robot.sample_every_s", float("inf")), "'robot.sample_every_s'"),
    ("tslb factor negative", _set("robot.time_since_last_bite_factor", -0.2), "'robot.time_since_last_bite_factor'"),
    ("fps 0", _set("inputs.fps", 0.0), "'inputs.fps'"),
    ("frames not fps x seconds", _set("inputs.window_frames", 31), "is not fps x window_seconds"),
    ("width", _set("inputs.width", 172), "do not add up"),
    ("use_bite as 1", _set("inputs.use_bite", 1), "'inputs.use_bite' must be true or false"),
    ("diner order", _set("inputs.diner_order", ["left", "target", "right"]), "diner_order"),
    ("unknown model", _set("model.name", "gpt"), "unknown model 'gpt'"),
    ("gamma negative", _set("model.config.gamma", -1), r"'model.config' is not a valid couplet-sonnet config.*gamma"),
    ("w negative", _set("model.config.w", -1.0), r"'model.config' is not a valid couplet-sonnet config.*w=-1"),
    ("w too large", _set("model.config.w", 1000.0), r"'model.config'.*model.w must be in \(0, 64\]"),
    ("gamma text", _set("model.config.gamma", "many"), r"'model.config'.*model.gamma: expected an integer"),
    ("unknown config field", _set("model.config.depth", 3), r"'model.config'.*unknown field\(s\) \['depth'\]"),
    ("name in config", _set("model.config.name", "triplet-tcn"), r"'model.config' must not hold 'name'"),
    ("bite_scale NaN", _set("model.config.bite_scale", [float("nan"), 1.0]), "bite_scale"),
    ("format version 1", _set("format_version", 1), "bundle format version 1; this runtime reads version 2"),
    ("scaler applied text", _set("scaler.applied", "yes"), "'scaler.applied'"),
    (
        "group not in full frame",
        _set("inputs.full_frame", [{"name": "body", "width": 28}]),
        "not in 'inputs.full_frame'",
    ),
    ("groups swapped", lambda m: _swap(m["inputs"]["groups"], "gaze", "headpose"), "groups swapped in the manifest"),
    (
        "groups and full frame swapped",
        lambda m: [_swap(m["inputs"][k], "gaze", "headpose") for k in ("groups", "full_frame")],
        "not the extractor's frame layout",
    ),
    (
        "group columns moved",
        lambda m: m["inputs"]["groups"][2].update(columns=[170, 172]),
        r"'gaze' says columns \[170, 172\]; its place in the layout gives \[168, 170\]",
    ),
    (
        "files parent path",
        lambda m: m["files"].update({"../../etc/hostname": m["files"]["weights.safetensors"]}),
        "'../../etc/hostname' is not a plain file name",
    ),
    (
        "files absolute path",
        lambda m: m["files"].update({"/etc/hostname": m["files"]["weights.safetensors"]}),
        "'/etc/hostname' is not a plain file name",
    ),
    (
        "files subfolder",
        lambda m: m["files"].update({"sub/x.bin": m["files"]["weights.safetensors"]}),
        "'sub/x.bin' is not a plain file name",
    ),
    ("files bad sha", lambda m: m["files"]["weights.safetensors"].update({"sha256": "abc"}), "64-hex"),
    (
        "onnx section without file",
        _set(
            "onnx",
            {
                "file": "model.onnx",
                "inputs": ["target", "left", "right", "bite"],
                "output": "logit",
                "includes_scaler": True,
            },
        ),
        "'onnx.file'",
    ),
]


@pytest.mark.parametrize("case,edit,match", MANIFEST_CASES, ids=[c[0] for c in MANIFEST_CASES])
def test_manifest_fields_checked(good, tmp_path, case, edit, match):
    b = tampered(good[0], tmp_path / "b", manifest=edit)
    with pytest.raises(BundleError, match=match) as e:
        load_bundle(b)
    assert "manifest.json" in str(e.value)


def _nan_kernel(t):
    t["params/conv_a1/kernel"][0, 0, 0, 0] = np.nan


def _inf_scaler(t):
    t["scaler/hi"][1, 5] = np.inf


def _neg_var(t):
    t["batch_stats/bn_a1/var"][0] = -1.0


def _wrong_shape(t):
    t["params/dense2/kernel"] = np.zeros((32, 9), np.float32)


def _extra(t):
    t["params/evil/kernel"] = np.zeros((2, 2), np.float32)


def _missing(t):
    del t["batch_stats/bn_head/mean"]


def _f64(t):
    t["params/out/bias"] = t["params/out/bias"].astype(np.float64)


TENSOR_CASES = [
    ("NaN weight", _nan_kernel, r"'params/conv_a1/kernel' holds 1 non-finite"),
    ("Inf scaler", _inf_scaler, r"'scaler/hi' holds 1 non-finite"),
    ("negative BN variance", _neg_var, "negative values"),
    ("shape against config", _wrong_shape, r"params/dense2/kernel is \(32, 9\), the model config implies \(32, 8\)"),
    ("extra tensor", _extra, "unexpected"),
    ("missing tensor", _missing, "missing"),
    ("float64 tensor", _f64, "float64, expected float32"),
]


@pytest.mark.parametrize("case,edit,match", TENSOR_CASES, ids=[c[0] for c in TENSOR_CASES])
def test_tensors_checked(good, tmp_path, case, edit, match):
    b = tampered(good[0], tmp_path / "b", tensors=edit)
    with pytest.raises(BundleError, match=match) as e:
        load_bundle(b)
    assert "weights.safetensors" in str(e.value)


CONFIG_EDITS = [  # a valid config that is not the weights' (the manifest lists no shapes: they derive from it)
    ("gamma", _set("model.config.gamma", 5), r"params/dense1/kernel is \(\d+, 32\), the model config implies"),
    ("w", _set("model.config.w", 2.0), r"batch_stats/bn_a1/mean is \(2,\), the model config implies \(64,\)"),
    ("use_bite", _set("inputs.use_bite", False), r"params/dense1/kernel is"),
]


@pytest.mark.parametrize("case,edit,match", CONFIG_EDITS, ids=[c[0] for c in CONFIG_EDITS])
def test_weights_checked_against_the_config(good, tmp_path, case, edit, match):
    b = tampered(good[0], tmp_path / "b", manifest=edit)
    with pytest.raises(BundleError, match=match) as e:
        load_bundle(b)
    assert "weights.safetensors: tensors do not match couplet-sonnet with the manifest's config" in str(e.value)


def test_listed_files_stay_in_the_bundle(good, tmp_path):
    outside = tmp_path / "outside.bin"
    outside.write_bytes(b"secret")

    def link_weights(dst, m):  # weights replaced by a link to a file outside (same bytes: checksum agrees)
        real = tmp_path / "elsewhere.safetensors"
        shutil.move(dst / "weights.safetensors", real)
        os.symlink(real, dst / "weights.safetensors")

    b = tampered(good[0], tmp_path / "b1", files=link_weights)
    with pytest.raises(BundleError, match="symbolic link"):
        load_bundle(b)

    # a listed plain name that is a symlink to a file outside
    def extra_link(dst, m):
        os.symlink(outside, dst / "extra.bin")
        m["files"]["extra.bin"] = {"sha256": file_sha256(outside), "bytes": 6}

    b = tampered(good[0], tmp_path / "b2", files=extra_link)
    with pytest.raises(BundleError, match="extra.bin: a symbolic link"):
        load_bundle(b)
    # a size differing from the manifest's is refused before hashing
    b = tampered(
        good[0],
        tmp_path / "b3",
        manifest=lambda m: m["files"]["weights.safetensors"].update(
            {"bytes": m["files"]["weights.safetensors"]["bytes"] + 1}
        ),
    )
    with pytest.raises(BundleError, match="bytes, the manifest says"):
        load_bundle(b)
    load_bundle(good[0])  # the original still loads


@pytest.mark.parametrize("preset", ["tiny", "paper"])
@pytest.mark.parametrize("drop", [(), ("body_face",), ("body_face", "speaking"), ("bite",)])
def test_expected_shapes_equal_the_jax_models(preset, drop):
    """The runtime's numpy shape rules (used at load) against jax.eval_shape of every model's init."""
    spec = FeatureSpec.from_drop(drop, fps=5.0)
    for name in MODEL_NAMES:
        cfg = model_config(name, preset)
        v = jax.eval_shape(lambda: get_model(name).init(jax.random.PRNGKey(0), cfg, spec))
        z = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, np.float32), v)
        have = {
            k[2:]: tuple(a.shape)
            for k, a in flatten({"params": z["params"], "batch_stats": z["batch_stats"]}, "v").items()
        }
        want = expected_shapes(cfg, frames=spec.frames, width=spec.width, use_bite=spec.use_bite)
        assert {k: s for k, s in want.items() if not k.startswith("scaler/")} == have, (name, preset, drop)
        assert want["scaler/lo"] == (3, spec.width)


# ------------------------------------------------------------------------------------------- export --out


def test_export_output_policy(good, tmp_path):
    _, run, cache = good
    # a window cache is never replaced, nor a folder of the user's files, nor the run itself
    with pytest.raises(OutputError, match="holds a sonnet-jax windows product"):
        export_bundle(run, cache)
    assert (cache / "manifest.json").exists()
    user = tmp_path / "mine"
    user.mkdir()
    (user / "notes.txt").write_text("keep me")
    with pytest.raises(OutputError, match="non-empty folder that is not a sonnet-jax bundle"):
        export_bundle(run, user)
    assert (user / "notes.txt").read_text() == "keep me"
    with pytest.raises(OutputError, match="overlap the input"):
        export_bundle(run, run / "bundle")
    # --out FILE: a clear error, the file kept
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        export_bundle(run, f)
    assert f.read_text() == "x"
    # an existing bundle: refused without overwrite, replaced with it (atomically: a new manifest)
    out = export_bundle(run, tmp_path / "b")
    before = (out / "manifest.json").read_text()
    with pytest.raises(OutputError, match="pass --overwrite"):
        export_bundle(run, out)
    assert (out / "manifest.json").read_text() == before
    os.utime(out / "manifest.json", (0, 0))
    export_bundle(run, out, overwrite=True)
    assert (out / "manifest.json").stat().st_mtime > 0 and load_bundle(out)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]  # no temporary folder left
    # an empty folder is fine
    (tmp_path / "empty").mkdir()
    assert load_bundle(export_bundle(run, tmp_path / "empty"))


def test_export_cli_errors(good, tmp_path, capsys):
    from sonnet_jax.cli import main

    _, run, cache = good
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["export", str(run), "--out", str(f)]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(cache)]) == 2
    assert "windows product" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(tmp_path / "b")]) == 0
    assert main(["export", str(run), "--out", str(tmp_path / "b")]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["export", str(run), "--out", str(tmp_path / "b"), "--overwrite"]) == 0


def _forged_header(shape, offsets=None):
    """A files() edit: weights.safetensors whose first tensor's header entry claims ``shape``."""
    import struct

    def f(dst, m):
        p = dst / "weights.safetensors"
        data = p.read_bytes()
        (n,) = struct.unpack("<Q", data[:8])
        header = json.loads(data[8 : 8 + n])
        name = sorted(k for k in header if k != "__metadata__")[0]
        header[name]["shape"] = shape
        if offsets is not None:
            header[name]["data_offsets"] = offsets
        h = json.dumps(header).encode()
        h += b" " * (-len(h) % 8)
        p.write_bytes(struct.pack("<Q", len(h)) + h + data[8 + n :])
        m["files"]["weights.safetensors"] = {"sha256": file_sha256(p), "bytes": p.stat().st_size}

    return f


def _aliased(name: str, onto: str):
    """A files() edit: tensor ``name``'s header entry points at the bytes of ``onto`` (same shape and dtype)."""
    import struct

    def f(dst, m):
        p = dst / "weights.safetensors"
        data = p.read_bytes()
        (n,) = struct.unpack("<Q", data[:8])
        header = json.loads(data[8 : 8 + n])
        assert header[name]["shape"] == header[onto]["shape"]
        header[name]["data_offsets"] = header[onto]["data_offsets"]
        h = json.dumps(header).encode()
        h += b" " * (-len(h) % 8)
        p.write_bytes(struct.pack("<Q", len(h)) + h + data[8 + n :])
        m["files"]["weights.safetensors"] = {"sha256": file_sha256(p), "bytes": p.stat().st_size}

    return f


def _trailing(dst, m):
    """A files() edit: bytes after the last tensor's (data no tensor accounts for)."""
    p = dst / "weights.safetensors"
    p.write_bytes(p.read_bytes() + b"\0" * 16)
    m["files"]["weights.safetensors"] = {"sha256": file_sha256(p), "bytes": p.stat().st_size}


SAFETENSORS_CASES = [
    ("trailing bytes", _trailing, r"bytes \d+\.\.\d+ belong to no tensor"),
    # scaler/hi read from scaler/lo's bytes: every span 0, and backend="numpy" ran it
    ("overlapping offsets", _aliased("scaler/hi", "scaler/lo"), r"has offsets \d+\.\.\d+ that overlap tensor 'scaler/"),
    # 2^32 x 2^32 x 4 wraps int64 to 0: with data_offsets [0, 0] the old check passed and numpy's reshape failed
    ("shape overflows int64", _forged_header([2**32, 2**32, 4], [0, 0]), r"has shape \[4294967296, 4294967296, 4\]"),
    ("shape overflows, offsets kept", _forged_header([2**62, 2**62]), r"more than the file's"),
    ("dimension beyond uint64", _forged_header([2**70]), r"more than the file's"),
    ("fractional dimension", _forged_header([2.5, 2]), r"bad safetensors entry"),
    ("boolean dimension", _forged_header([True, 64]), r"bad safetensors entry"),
    ("shape not a list", _forged_header("64"), r"bad safetensors entry"),
]


@pytest.mark.parametrize("case,edit,match", SAFETENSORS_CASES, ids=[c[0] for c in SAFETENSORS_CASES])
def test_forged_safetensors_header(good, tmp_path, capsys, case, edit, match):
    b = tampered(good[0], tmp_path / "b", files=edit)
    with pytest.raises(BundleError, match=match) as e:
        load_bundle(b)
    assert "weights.safetensors" in str(e.value) and "\n" not in str(e.value)
    # the CLI that loads bundles (replay) reports it in one line, naming the file
    from sonnet_jax.cli import main

    assert main(["replay", str(b), "--sessions", str(tmp_path / "none"), "--session", "01"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("\n") == 1 and "weights.safetensors" in err, err


# ------------------------------------------------------------------- a replace killed at every step

REPLACE_STEPS = ["aside", "swap", "retire", "delete"]  # sonnet_jax.io.outdir.replace_dir's fault points


@pytest.fixture(scope="module")
def two_runs(good, tmp_path_factory):
    """Two runs of different weights: the bundle being replaced and its replacement differ byte-wise."""
    _, run, cache = good
    other = make_run(tmp_path_factory.mktemp("other") / "run", cache, "couplet-sonnet", seed=1)
    return run, other


def _files(d: Path) -> dict:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _after_the_kill(tmp_path, runs, old, new, capsys):
    """The next commands: an export to `b` (a prefix of `bundle`) leaves bundle's leftovers alone;
    an export to `bundle` restores or finishes the replace and refuses without --overwrite; one with
    --overwrite replaces it, no leftover behind. Returns the bundle found after the kill."""
    from sonnet_jax.cli import main

    left = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-bundle-"))
    assert left or _files(tmp_path / "bundle") in (old, new)  # something to recover, or a whole bundle
    assert main(["export", str(runs[0]), "--out", str(tmp_path / "b")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-bundle-")) == left
    assert main(["export", str(runs[0]), "--out", str(tmp_path / "bundle")]) == 2
    assert "already holds a bundle; pass --overwrite" in capsys.readouterr().err
    got = _files(tmp_path / "bundle")
    assert got in (old, new) and load_bundle(tmp_path / "bundle")
    # a refusal before the lock may leave the retired old copy; the next write under the lock removes it
    assert main(["export", str(runs[1]), "--out", str(tmp_path / "bundle"), "--overwrite"]) == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    return got


@pytest.mark.slow
@pytest.mark.parametrize("step", REPLACE_STEPS)
def test_export_interrupted_at_each_replace_step(two_runs, tmp_path, monkeypatch, capsys, step):
    """Ctrl-C (the process's own clean-up runs) at each step of `export --overwrite`'s replace."""
    from sonnet_jax.io import outdir
    from sonnet_jax.io.locks import pid_alive

    run, other = two_runs
    old = _files(export_bundle(run, tmp_path / "bundle"))

    def hook(p):
        if p == step:
            raise KeyboardInterrupt(p)

    monkeypatch.setattr(outdir, "FAULT_HOOK", hook)
    with pytest.raises(KeyboardInterrupt):
        export_bundle(other, tmp_path / "bundle", overwrite=True)
    monkeypatch.setattr(outdir, "FAULT_HOOK", None)
    new = _files(export_bundle(other, tmp_path / "new"))
    assert new != old
    me = os.getpid()
    monkeypatch.setattr(outdir, "pid_alive", lambda pid: pid != me and pid_alive(pid))  # the killed owner
    got = _after_the_kill(tmp_path, two_runs, old, _files(tmp_path / "new"), capsys)
    assert got == (old if step in ("aside", "swap") else new)


@pytest.mark.slow
@pytest.mark.parametrize("step", ["swap", "retire"])  # between the renames; after the swap
def test_export_killed_in_its_replace(two_runs, tmp_path, capsys, step):
    """A real kill (os._exit: no clean-up, the lock dropped by the kernel) in the replace (every step
    is killed in-process in tests/test_io.py and above); the next commands restore the old bundle or
    finish the new one, never delete both."""
    import subprocess
    import sys

    run, other = two_runs
    old = _files(export_bundle(run, tmp_path / "bundle"))
    new = _files(export_bundle(other, tmp_path / "new"))
    code = (
        "import os, sys\nfrom sonnet_jax.io import outdir\n"
        f"outdir.FAULT_HOOK = lambda p: os._exit(137) if p == {step!r} else None\n"
        "from sonnet_jax.cli import main\n"
        f"main(['export', {str(other)!r}, '--out', {str(tmp_path / 'bundle')!r}, '--overwrite'])\n"
    )
    root = Path(__file__).resolve().parent.parent
    p = subprocess.run(
        [sys.executable, "-c", code],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        capture_output=True,
        timeout=300,
    )
    assert p.returncode == 137, p.stderr.decode()[-2000:]
    got = _after_the_kill(tmp_path, two_runs, old, new, capsys)
    assert got == (old if step in ("aside", "swap") else new)
