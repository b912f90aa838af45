"""Bad inputs to every reader of the data commands, one row each: how the bad file is made, the
command run on it, and what the message must say. Every row must end in a clear message naming
the file (exit 2, no traceback), or, for rows marked ok, in a normal run."""

from __future__ import annotations

import json
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sonnet_jax.cli import main
from sonnet_jax.data import windows as W
from sonnet_jax.data.cache import json_digest
from tests.conftest import make_sessions


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from tests.hhcd_fixtures import sample_entry, tiny_real

    b = tmp_path_factory.mktemp("bad")
    sessions, _, _ = make_sessions(b / "sessions", n_sessions=2, minutes=1.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        W.build_windows(sessions, b / "cache", fps=5.0)
    tiny_real(b / "raw", n=120)
    rng = np.random.default_rng(0)
    samples = [sample_entry(rng, "07_2", 300, 1), sample_entry(rng, "07_1", 600, 0), sample_entry(rng, "07_3", 900, 1)]
    np.save(b / "all_samples.npy", np.array(samples, dtype=object), allow_pickle=True)
    return b


# --------------------------------------------------------------------------------------------- damage helpers


def _copy(base, tmp, name):
    src = base / name
    dst = tmp / name
    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return dst


def _cut(p: Path, keep: float):
    b = p.read_bytes()
    p.write_bytes(b[: int(len(b) * keep)])


def _npz_rewrite(p: Path, **changes):
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(p, **{k: v for k, v in arrays.items() if v is not None})


def _meta_edit(root: Path, fn):
    m = json.loads((root / "meta.json").read_text())
    fn(m)
    (root / "meta.json").write_text(json.dumps(m))


def _events_edit(root: Path, fn):
    ev = pd.read_csv(root / "events.csv", dtype=str, keep_default_na=False)
    fn(ev).to_csv(root / "events.csv", index=False)


def _labels_header_only(root: Path):
    (root / "labels.csv").write_text(",Name,Session Number,Person Number,Start Frame,label\n")


def _manifest_redigest(cache: Path, fn):
    m = json.loads((cache / "manifest.json").read_text())
    fn(m)
    m["fields_sha256"] = {k: json_digest(v) for k, v in m.items() if k != "fields_sha256"}
    (cache / "manifest.json").write_text(json.dumps(m))


def _mmap_past_end(cache: Path):
    _cut(cache / "x.npy", 0.7)
    _manifest_redigest(cache, lambda m: m["arrays"]["x"].__setitem__("bytes", (cache / "x.npy").stat().st_size))


def _narrow_x(cache: Path):
    np.save(cache / "x.npy", np.load(cache / "x.npy")[..., :-1])


def _eaf_dangling(raw: Path):
    p = raw / "eaf" / "07_1.eaf"
    txt = p.read_text()
    slot = re.search(r'TIME_SLOT_REF1="(\w+)"', txt).group(1)
    p.write_text(txt.replace(f'TIME_SLOT_REF1="{slot}"', 'TIME_SLOT_REF1="ts999"', 1))


def _eaf_no_lifts(raw: Path):
    from tests.hhcd_fixtures import write_eaf

    for pos in (1, 2, 3):
        write_eaf(raw / "eaf" / f"07_{pos}.eaf", {"mouth_open": [(6700, 6900, "")]})


def _openpose_frame(raw: Path, text=None, edit=None):
    f = sorted((raw / "openpose" / "07_2").iterdir())[3]
    if text is not None:
        f.write_bytes(text)
    else:
        doc = json.loads(f.read_text())
        edit(doc)
        f.write_text(json.dumps(doc))
    return f


def _seat_status(raw: Path, values):
    for p in (raw / "speaking").iterdir():
        p.unlink()
    np.save(raw / "speaking" / "07.npy", values)


def _samples_edit(p: Path, fn):
    from sonnet_jax.data.formats import read_sample_array

    s = list(read_sample_array(p))
    fn(s)  # edits the sample dicts in place
    np.save(p, np.array(s, dtype=object), allow_pickle=True)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("true",))


def _set(d, path, value):
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value


# --------------------------------------------------------------------------------------------- the table


def _windows(src, tmp, *extra):
    return ["windows", str(src), "--out", str(tmp / "out_cache"), "--fps", "5", "--quiet", *extra]


def _verify(cache, tmp):
    return ["windows", str(cache), "--verify"]


def _import(raw, tmp):
    return [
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
        str(tmp / "out_sessions"),
    ]


S, C, R, A = "sessions", "cache", "raw", "all_samples.npy"
# id, copied base, damage(copy), command(copy, tmp), expected message (regex), or "ok" for a normal run
CASES = [
    # ---- sessions directory -> windows
    (
        "npz_truncated",
        S,
        lambda r: _cut(r / "sessions/01.npz", 0.5),
        _windows,
        r"01.npz: not a readable session file \(truncated or damaged",
    ),
    ("npz_empty", S, lambda r: (r / "sessions/01.npz").write_bytes(b""), _windows, r"01.npz: not a readable session"),
    (
        "npz_missing_array",
        S,
        lambda r: _npz_rewrite(r / "sessions/01.npz", fps=None),
        _windows,
        r"01.npz: missing array\(s\) \['fps'\]",
    ),
    (
        "npz_narrow_features",
        S,
        lambda r: _npz_rewrite(r / "sessions/01.npz", features=np.zeros((3, 600, 172), np.float32)),
        _windows,
        r"01.npz: array 'features': .*must be \(3, n_frames, 173\)",
    ),
    (
        "npz_fps_mismatch",
        S,
        lambda r: _npz_rewrite(r / "sessions/01.npz", fps=np.float64(15)),
        _windows,
        r"01.npz: fps 15, but meta.json says 10",
    ),
    ("npz_deleted", S, lambda r: (r / "sessions/02.npz").unlink(), _windows, r"02.npz: missing"),
    (
        "npz_not_zip",
        S,
        lambda r: (r / "sessions/01.npz").write_text("hello"),
        _windows,
        r"01.npz: not a readable session file",
    ),
    (
        "meta_missing_key",
        S,
        lambda r: _meta_edit(r, lambda m: m.pop("fps")),
        _windows,
        r"meta.json: missing field\(s\) \['fps'\]",
    ),
    (
        "meta_invalid_json",
        S,
        lambda r: (r / "meta.json").write_text('{"format": '),
        _windows,
        r"meta.json: not valid JSON",
    ),
    (
        "meta_not_utf8",
        S,
        lambda r: (r / "meta.json").write_bytes(b'{"format": "\xe9"}'),
        _windows,
        r"meta.json: not UTF-8 text",
    ),
    (
        "meta_fps_zero",
        S,
        lambda r: _meta_edit(r, lambda m: m.update(fps=0)),
        _windows,
        r"meta.json: field 'fps' must be a finite number > 0, got 0",
    ),
    (
        "meta_sessions_numbers",
        S,
        lambda r: _meta_edit(r, lambda m: m.update(sessions=[1, 2])),
        _windows,
        r"meta.json: field 'sessions' must be a list of 2-digit strings",
    ),
    ("meta_deleted", S, lambda r: (r / "meta.json").unlink(), _windows, r"sessions: not a sessions directory"),
    (
        "events_without_food_lifted",
        S,
        lambda r: _events_edit(r, lambda e: e[e["tier"] != "food_lifted"]),
        _windows,
        "ok",
    ),
    ("no_windows", S, _labels_header_only, _windows, r"labels.csv: no windows to cut"),
    (
        "events_not_utf8",
        S,
        lambda r: (r / "events.csv").write_bytes(b"session,diner\n\xff\xfe,1\n"),
        _windows,
        r"events.csv: not UTF-8 text",
    ),
    (
        "events_fractional_ms",
        S,
        lambda r: _events_edit(r, lambda e: e.assign(start_ms=e["start_ms"].where(e.index != 2, "1250.5"))),
        _windows,
        r"events.csv: row 3 \(line 4 of a CSV\), column 'start_ms': '1250.5' is not a whole, non-negative number",
    ),
    ("events_empty", S, lambda r: (r / "events.csv").write_text(""), _windows, r"events.csv: empty file"),
    ("events_deleted", S, lambda r: (r / "events.csv").unlink(), _windows, r"events.csv: missing"),
    ("fps_zero", S, None, lambda r, t: _windows(r, t)[:-3] + ["--fps", "0"], r"fps must be a finite number > 0"),
    ("fps_negative", S, None, lambda r, t: _windows(r, t)[:-3] + ["--fps", "-15"], r"fps must be a finite number"),
    ("fps_nan", S, None, lambda r, t: _windows(r, t)[:-3] + ["--fps", "nan"], r"fps must be a finite number"),
    ("fps_not_dividing", S, None, lambda r, t: _windows(r, t)[:-3] + ["--fps", "4"], r"integer ratio"),
    (
        "out_is_source",
        S,
        None,
        lambda r, t: ["windows", str(r), "--out", str(r), "--overwrite"],
        r"would overlap the input",
    ),
    # ---- window cache -> windows --verify (and loso reads it through the same load_windows)
    ("label_truncated", C, lambda c: _cut(c / "label.npy", 0.9), _verify, r"label.npy: \d+ bytes, but the manifest"),
    ("x_narrow", C, _narrow_x, _verify, r"x.npy: \d+ bytes, but the manifest's 'arrays.x.bytes'"),
    ("x_mmap_past_end", C, _mmap_past_end, _verify, r"x.npy: not a readable .npy array \(mmap length is greater"),
    (
        "manifest_invalid_json",
        C,
        lambda c: (c / "manifest.json").write_text("{"),
        _verify,
        r"manifest.json: invalid JSON",
    ),
    (
        "manifest_not_utf8",
        C,
        lambda c: (c / "manifest.json").write_bytes(b"\xff\xfe{}"),
        _verify,
        r"manifest.json: not UTF-8 text",
    ),
    (
        "manifest_fps_edited",
        C,
        lambda c: _manifest_redigest(c, lambda m: m.update(fps=7.5)),
        _verify,
        r"manifest.json: field 'frames' is 30, but 7.5 fps",
    ),
    (
        "cache_bytes_flipped",
        C,
        lambda c: (c / "bite.npy").write_bytes((c / "bite.npy").read_bytes()[:-1] + b"\x01"),
        _verify,
        r"bite.npy: content differs from the build",
    ),
    (
        "loso_truncated_label",
        C,
        lambda c: _cut(c / "label.npy", 0.9),
        lambda c, t: [
            "loso",
            "--model",
            "svm",
            "--cache",
            str(c),
            "--out",
            str(t / "run"),
            "--preset",
            "tiny",
            "--quiet",
        ],
        r"label.npy: \d+ bytes, but the manifest",
    ),
    # ---- real HHCD files -> import
    (
        "eaf_dangling_time_slot",
        R,
        _eaf_dangling,
        _import,
        r"07_1.eaf: tier '\w+' refers to time slot or annotation 'ts999'.*dangling",
    ),
    (
        "eaf_not_xml",
        R,
        lambda r: (r / "eaf/07_1.eaf").write_text("<ANNOTATION_DOC"),
        _import,
        r"07_1.eaf: not a readable ELAN .eaf file",
    ),
    ("eaf_without_food_lifted", R, _eaf_no_lifts, _import, "ok"),
    (
        "openpose_not_utf8",
        R,
        lambda r: _openpose_frame(r, text=b'{"people": "\xff"}'),
        _import,
        r"07_2_000000000003_keypoints.json: not UTF-8 text",
    ),
    (
        "openpose_invalid_json",
        R,
        lambda r: _openpose_frame(r, text=b'{"people": [{"pose_'),
        _import,
        r"07_2_000000000003_keypoints.json: invalid or truncated JSON",
    ),
    (
        "openpose_true",
        R,
        lambda r: _openpose_frame(r, edit=lambda d: _set(d, ["people", 0, "face_keypoints_2d", 7], True)),
        _import,
        r"07_2_000000000003_keypoints.json: people\[0\].face_keypoints_2d\[7\] is true",
    ),
    (
        "openpose_people_not_list",
        R,
        lambda r: _openpose_frame(r, edit=lambda d: d.update(people={})),
        _import,
        r"07_2_000000000003_keypoints.json: not an OpenPose frame",
    ),
    (
        "rtgene_not_utf8",
        R,
        lambda r: (r / "rtgene/07_1.csv").write_bytes(b",name,gaze,headpose\n0,\xff,[0, 0],[0, 0]\n"),
        _import,
        r"07_1.csv: RT-GENE file is not UTF-8 text",
    ),
    (
        "rtgene_bad_name",
        R,
        lambda r: (r / "rtgene/07_1.csv").write_text('name,gaze,headpose\nabc,"[0, 0]","[0, 0]"\n'),
        _import,
        r"07_1.csv: 'name' 'abc' \(line 2\) is neither a frame number",
    ),
    (
        "speaking_npy_truncated",
        R,
        lambda r: _cut(r / "speaking/07_2.npy", 0.5),
        _import,
        r"07_2.npy: not a readable .npy array",
    ),
    (
        "speaking_seat_out_of_range",
        R,
        lambda r: _seat_status(r, np.array([0, 1, 7, 2])),
        _import,
        r"07.npy: speaking status must be a seat 1-3 or 0 \(nobody\), got 7.0 at frame 2",
    ),
    (
        "import_out_is_input",
        R,
        None,
        lambda r, t: _import(r, t)[:-1] + [str(r / "openpose")],
        r"would overlap the input",
    ),
    # ---- all_samples.npy -> windows
    (
        "samples_truncated",
        A,
        lambda p: _cut(p, 0.6),
        _windows,
        r"all_samples.npy: (unsafe or damaged pickle|not a "
        r"readable .npy file)",
    ),
    ("samples_float_array", A, lambda p: np.save(p, np.zeros(4)), _windows, r"all_samples.npy: holds a float64 array"),
    (
        "samples_no_main",
        A,
        lambda p: _samples_edit(p, lambda s: s[1].pop("main")),
        _windows,
        r"all_samples.npy: sample 1 has no 'main'",
    ),
    (
        "samples_start_true",
        A,
        lambda p: _samples_edit(p, lambda s: s[1].update(start_frame=True)),
        _windows,
        r"all_samples.npy: sample 1: start_frame True is not a frame number",
    ),
    (
        "samples_start_nan",
        A,
        lambda p: _samples_edit(p, lambda s: s[2].update(start_frame=float("nan"))),
        _windows,
        r"all_samples.npy: sample 2: start_frame nan is not a whole frame number",
    ),
    (
        "samples_label_half",
        A,
        lambda p: _samples_edit(p, lambda s: s[0].update(label=0.5)),
        _windows,
        r"all_samples.npy: sample 0 \(diner 07_2\): label 0.5 is not 0 or 1",
    ),
    (
        "samples_partial_none_speaking",
        A,
        lambda p: _samples_edit(p, lambda s: s[0]["left"].update(speaking=None)),
        _windows,
        r"all_samples.npy: sample 0 \(diner 07_2\): speaking is None for \['left'\]",
    ),
    (
        "samples_numeric_id",
        A,
        lambda p: _samples_edit(p, lambda s: s[0].update(main_id="7_2")),
        _windows,
        r"all_samples.npy: sample 0 main_id",
    ),
    (
        "samples_all_negative",
        A,
        lambda p: _samples_edit(p, lambda s: [x.update(start_frame=-5) for x in s]),
        _windows,
        r"all_samples.npy: no samples with start_frame >= 0",
    ),
    (
        "samples_code",
        A,
        lambda p: _samples_edit(p, lambda s: s[1].update(label=_Evil())),
        _windows,
        r"all_samples.npy: unsafe or damaged pickle: refuses to import posix.system",
    ),
]


@pytest.mark.parametrize("name,copy,damage,command,expect", CASES, ids=[c[0] for c in CASES])
def test_bad_input(base, tmp_path, capsys, name, copy, damage, command, expect):
    target = _copy(base, tmp_path, copy)
    if damage is not None:
        damage(target)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rc = main(command(target, tmp_path))
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    if expect == "ok":
        assert rc == 0, err
        return
    assert rc == 2, (out, err)
    assert err.startswith("error: ") and re.search(expect, err), err


def test_case_ids_are_unique():
    assert len({c[0] for c in CASES}) == len(CASES)


# --------------------------------------------------------------------------------------------- settings
# id, command (after `loso`/`train-deploy --cache CACHE --out OUT`), environment, expected message (regex).
# Each is refused before anything is trained or written.
SETTING_CASES = [
    ("w_huge", ["--model", "triplet-sonnet", "--set", "model.w=1000"], {}, r"model.w must be in \(0, 64\].*got 1000"),
    ("w_zero", ["--model", "couplet-sonnet", "--set", "model.w=0"], {}, r"model: need w > 0"),
    (
        "model_name_contradicts",
        ["--model", "triplet-tcn", "--set", "model.name=svm"],
        {},
        r"model.name='svm' contradicts --model triplet-tcn",
    ),
    (
        "onednn_unavailable",
        ["--model", "couplet-tcn", "--set", "exec.conv_impl=onednn"],
        {"SONNET_JAX_ONEDNN": "0"},
        r"exec.conv_impl=onednn: conv impl 'onednn' is unavailable: turned off by SONNET_JAX_ONEDNN=0",
    ),
]


@pytest.mark.parametrize("command", ["loso", "train-deploy"])
@pytest.mark.parametrize("name,args,env,expect", SETTING_CASES, ids=[c[0] for c in SETTING_CASES])
def test_bad_setting(base, tmp_path, capsys, monkeypatch, command, name, args, env, expect):
    from sonnet_jax.ops import native

    for k, v in env.items():
        monkeypatch.setenv(k, v)
    if env:
        monkeypatch.setattr(native, "_state", {})  # loaded again under this environment
    out = tmp_path / "run"
    rc = main([command, "--cache", str(base / C), "--out", str(out), "--preset", "tiny", *args])
    _, err = capsys.readouterr()
    assert "Traceback" not in err and rc == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1 and re.search(expect, err), err
    assert not out.exists()  # refused before anything was written


def test_onednn_unavailable_inside_a_conv_is_a_setting_error(monkeypatch):
    """Where no CLI check ran (a library call), the conv itself raises the same one-line ValueError."""
    import jax.numpy as jnp

    from sonnet_jax.ops import conv, native

    monkeypatch.setenv("SONNET_JAX_ONEDNN", "0")
    monkeypatch.setattr(native, "_state", {})
    with pytest.raises(ValueError, match="exec.conv_impl=onednn: .*turned off by SONNET_JAX_ONEDNN=0") as e:
        conv.conv2d(jnp.ones((1, 5, 5, 2)), jnp.ones((3, 3, 2, 4)), impl="onednn")
    assert isinstance(e.value, RuntimeError) and "\n" not in str(e.value)
