"""Winograd convolutions F(2x2, 3x3) and F(4x4, 3x3) as pure XLA ops (``exec.conv_impl="winograd"``).

Lavin and Gray, "Fast Algorithms for Convolutional Neural Networks" (2016). A 3x3 stride-1 conv is
computed on ``m x m`` output tiles from ``(m+2) x (m+2)`` input tiles:

    Y_tile = A^T [ (G g G^T) (.) (B^T d B) ] A

summed over input channels. With the transforms written out here that is

1. the input transform ``V = B^T d B`` of every tile, as linear combinations of strided slices of the
   padded input (separable: rows first, then columns; XLA fuses them into a few loops);
2. one batched matmul over the ``(m+2)^2`` transform points, ``M[p] = V[p] @ U[p]`` with
   ``V[p]: (tiles, Cin)`` and ``U[p] = (G g G^T)[p]: (Cin, Cout)``: the tile count (batch x tile
   rows x tile columns) is the matmul's M dimension, so each point is one large GEMM;
3. the output transform ``A^T M A`` back to ``m x m`` pixels per tile, cropped to the output size.

Multiplications in the matmuls: ``(m+2)^2 / (9 m^2)`` of direct convolution's, i.e. 1/2.25 for
F(2x2, 3x3) and 1/4 for F(4x4, 3x3). Every step is a linear map of jnp ops, so autodiff gives the
backward pass in the same reduced form (the input gradient is a Winograd correlation with the
transposed transforms, the kernel gradient one ``V[p]^T dM[p]`` GEMM per point, contracting over the
tiles), and ``jax.vmap`` over folds turns the fold axis into a batch dimension of those GEMMs.
The transformed input (2.25x the input's size for F4, 4x for F2) is kept for the backward pass;
``conv3x3(..., remat=True)`` recomputes it there instead (``jax.checkpoint``), which saves that memory
at the cost of one more input transform (measured about 1.35x slower forward + backward at the
paper window, B = 8, on the 2-core AMD EPYC box; ``conv_impl="winograd"`` keeps it).

Only 3x3 kernels, stride 1, no dilation: :func:`applicable`; ``conv2d`` (``conv.py``) sends
everything else to another formulation. fp32 rounding: F(2x2) is as exact as direct convolution;
F(4x4)'s transforms have entries up to 8 and 1/24, which costs about one decimal digit
(tests/test_winograd.py bounds both against ``lax.conv_general_dilated``).
"""

from __future__ import annotations

import contextlib
import os
from fractions import Fraction as Fr
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sonnet_jax.arch import conv_axis
from sonnet_jax.hostenv import cpu_name

TILES = (2, 4)  # supported output tile sizes m of F(m x m, 3 x 3)
DEFAULT_TILE = 4

# (B^T, G, A^T) of F(m, 3), exact rationals (Lavin and Gray 2016, section 4)
_MATS = {
    2: (
        [[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]],
        [[1, 0, 0], [Fr(1, 2), Fr(1, 2), Fr(1, 2)], [Fr(1, 2), Fr(-1, 2), Fr(1, 2)], [0, 0, 1]],
        [[1, 1, 1, 0], [0, 1, -1, -1]],
    ),
    4: (
        [
            [4, 0, -5, 0, 1, 0],
            [0, -4, -4, 1, 1, 0],
            [0, 4, -4, -1, 1, 0],
            [0, -2, -1, 2, 1, 0],
            [0, 2, -1, -2, 1, 0],
            [0, 4, 0, -5, 0, 1],
        ],
        [
            [Fr(1, 4), 0, 0],
            [Fr(-1, 6), Fr(-1, 6), Fr(-1, 6)],
            [Fr(-1, 6), Fr(1, 6), Fr(-1, 6)],
            [Fr(1, 24), Fr(1, 12), Fr(1, 6)],
            [Fr(1, 24), Fr(-1, 12), Fr(1, 6)],
            [0, 0, 1],
        ],
        [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]],
    ),
}


def matrices(m: int):
    """(B^T, G, A^T) of F(m x m, 3 x 3) as float64 numpy arrays."""
    if m not in _MATS:
        raise ValueError(f"winograd tile must be one of {TILES}, got {m!r}")
    return tuple(np.array([[float(v) for v in row] for row in M]) for M in _MATS[m])


def applicable(kernel_shape, stride, dilation) -> bool:
    """Whether the Winograd formulation computes this conv: a 3x3 kernel, stride 1, no dilation."""
    return tuple(kernel_shape[:2]) == (3, 3) and tuple(stride) == (1, 1) and tuple(dilation) == (1, 1)


def _combine(coeffs, terms):
    """sum_k coeffs[k] * terms[k], skipping zeros and multiplying by +-1 as additions."""
    out = None
    for c, t in zip(coeffs, terms):
        if c == 0:
            continue
        v = t if c == 1 else (-t if c == -1 else t * jnp.asarray(c, t.dtype))
        out = v if out is None else out + v
    return out


def _out_and_pads(n: int, padding: str) -> tuple[int, int]:
    """(output length, low padding) of a 3-tap stride-1 conv along one axis (sonnet_jax/arch.py)."""
    out, (low, _) = conv_axis(n, 3, 1, padding)
    return out, low


def transform_kernel(kernel, m: int = DEFAULT_TILE):
    """(3, 3, Cin, Cout) -> ((m+2)^2, Cin, Cout): U = G g G^T per point, rows p = i * (m+2) + j."""
    _, G, _ = matrices(m)
    Gk = jnp.asarray(G, kernel.dtype)
    u = jnp.einsum("ik,klcd,jl->ijcd", Gk, kernel, Gk, precision=lax.Precision.HIGHEST)
    return u.reshape((m + 2) ** 2, kernel.shape[2], kernel.shape[3])


def _tiles_along(z, axis: int, m: int, n_tiles: int):
    """The a = m + 2 overlapping taps of every tile along ``axis`` (length (n_tiles + 1) * m):
    ``taps[r][..., t, ...] = z[..., t * m + r, ...]`` for r < a, t < n_tiles, as slices of a reshape."""
    shape = z.shape[:axis] + (n_tiles + 1, m) + z.shape[axis + 1 :]
    z = z.reshape(shape)

    def tap(t0, r):
        idx = [slice(None)] * z.ndim
        idx[axis], idx[axis + 1] = slice(t0, t0 + n_tiles), r
        return z[tuple(idx)]

    return [tap(0, r) for r in range(m)] + [tap(1, r) for r in range(2)]


def _untile_along(parts, axis: int, m: int):
    """Transpose of :func:`_tiles_along`: the ``a`` tap arrays (n_tiles along ``axis``) overlap-added back
    into one array of length (n_tiles + 1) * m along ``axis``."""
    nd = parts[0].ndim
    lo = [(0, 0)] * nd
    hi = [(0, 0)] * nd
    lo[axis], hi[axis] = (0, 1), (1, 0)  # tap r < m: tile t; taps m, m+1: tile t + 1
    cols = []
    for r in range(m):
        c = jnp.pad(parts[r], lo)
        if r < 2:
            c = c + jnp.pad(parts[m + r], hi)
        cols.append(c)
    z = jnp.stack(cols, axis=axis + 1)
    return z.reshape(z.shape[:axis] + (z.shape[axis] * m,) + z.shape[axis + 2 :])


def _geometry(h, w, m, padding):
    ho, plh = _out_and_pads(h, padding)
    wo, plw = _out_and_pads(w, padding)
    th, tw = -(-ho // m), -(-wo // m)
    return (ho, wo), (th, tw), (plh, plw)


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _input_transform(x, m, padding):
    """(B, H, W, C) -> (a, a, B, th, tw, C): V = B^T d B of every a x a input tile (a = m + 2)."""
    BT, _, _ = matrices(m)
    a = m + 2
    b, h, w, c = x.shape
    _, (th, tw), (plh, plw) = _geometry(h, w, m, padding)
    hp, wp = (th + 1) * m, (tw + 1) * m  # >= th*m + 2: the tiles' extent, extra zeros after odd sizes
    xp = jnp.pad(x, ((0, 0), (plh, hp - h - plh), (plw, wp - w - plw), (0, 0)))
    rows = _tiles_along(xp, 1, m, th)  # a x (B, th, Wp, C)
    t = jnp.stack([_combine(BT[i], rows) for i in range(a)])  # (a, B, th, Wp, C)
    cols = _tiles_along(t, 3, m, tw)  # a x (a, B, th, tw, C)
    return jnp.stack([_combine(BT[j], cols) for j in range(a)], axis=1)


def _input_transform_fwd(x, m, padding):
    return _input_transform(x, m, padding), x.shape


def _input_transform_bwd(m, padding, shape, dv):
    BT, _, _ = matrices(m)
    a = m + 2
    b, h, w, c = shape
    _, (th, tw), (plh, plw) = _geometry(h, w, m, padding)
    # columns: dT[tap q] = sum_j B^T[j, q] dV[:, j], overlap-added along the tile columns
    dcols = [_combine(BT[:, q], [dv[:, j] for j in range(a)]) for q in range(a)]
    dt = _untile_along(dcols, 3, m)  # (a, B, th, Wp, C)
    drows = [_combine(BT[:, r], [dt[i] for i in range(a)]) for r in range(a)]
    dxp = _untile_along(drows, 1, m)  # (B, Hp, Wp, C)
    return (dxp[:, plh : plh + h, plw : plw + w, :],)


_input_transform.defvjp(_input_transform_fwd, _input_transform_bwd)


def transform_input(x, m: int, padding: str):
    """(B, H, W, C) -> ((m+2)^2, B * th * tw, C), the tile grid (th, tw) and the output size (ho, wo)."""
    out_hw, tiles, _ = _geometry(x.shape[1], x.shape[2], m, padding)
    v = _input_transform(x, m, padding)
    return v.reshape((m + 2) ** 2, -1, x.shape[3]), tiles, out_hw


def _out_rows_cols(mm, AT, m):
    """(a, a, B, th, tw, D) -> (B, th, m, tw, m, D): Y = A^T M A per tile, rows then columns."""
    a = m + 2
    r = jnp.stack([_combine(AT[i], [mm[k] for k in range(a)]) for i in range(m)], axis=3)  # (a, B, th, m, tw, D)
    return jnp.stack([_combine(AT[j], [r[l] for l in range(a)]) for j in range(m)], axis=4)


@partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _output_transform(mm, m, out_hw):
    _, _, AT = matrices(m)
    y = _out_rows_cols(mm, AT, m)
    b, th, _, tw, _, d = y.shape
    return y.reshape(b, th * m, tw * m, d)[:, : out_hw[0], : out_hw[1], :]


def _output_transform_fwd(mm, m, out_hw):
    return _output_transform(mm, m, out_hw), mm.shape


def _output_transform_bwd(m, out_hw, shape, dy):
    _, _, AT = matrices(m)
    a = m + 2
    _, _, b, th, tw, d = shape
    dy = jnp.pad(dy, ((0, 0), (0, th * m - out_hw[0]), (0, tw * m - out_hw[1]), (0, 0)))
    dy = dy.reshape(b, th, m, tw, m, d)
    # dM[k, l] = sum_{i, j} A^T[i, k] A^T[j, l] dY[i, j]: columns first, then rows
    dr = jnp.stack(
        [_combine(AT[:, l], [dy[:, :, :, :, j] for j in range(m)]) for l in range(a)]
    )  # (a, B, th, m, tw, D)
    return (jnp.stack([_combine(AT[:, k], [dr[:, :, :, i] for i in range(m)]) for k in range(a)]),)


_output_transform.defvjp(_output_transform_fwd, _output_transform_bwd)


def transform_output(mm, m: int, batch: int, tiles, out_hw):
    """((m+2)^2, B * th * tw, D) -> (B, ho, wo, D): Y = A^T M A per tile, tiles side by side, cropped."""
    a = m + 2
    return _output_transform(mm.reshape(a, a, batch, tiles[0], tiles[1], mm.shape[-1]), m, tuple(out_hw))


def _point_matmul(v, u):
    # (P, M, Cin) x (P, Cin, Cout) -> (P, M, Cout): one GEMM per transform point (batch dim P)
    return lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))))


def _conv3x3(x, kernel, padding, m):
    v, tiles, out_hw = transform_input(x, m, padding)
    mm = _point_matmul(v, transform_kernel(kernel, m))
    return transform_output(mm, m, x.shape[0], tiles, out_hw)


_conv3x3_remat = jax.checkpoint(_conv3x3, static_argnums=(2, 3))


def conv3x3(x, kernel, padding: str = "same", m: int = DEFAULT_TILE, remat: bool = True):
    """NHWC x HWIO (3x3) -> NHWC stride-1 convolution by Winograd F(m x m, 3 x 3); "same" / "valid"."""
    if x.ndim != 4 or kernel.ndim != 4 or tuple(kernel.shape[:2]) != (3, 3):
        raise ValueError(f"winograd conv wants x (B,H,W,C) and a 3x3 kernel; got {x.shape}, {kernel.shape}")
    if x.shape[-1] != kernel.shape[2]:
        raise ValueError(f"winograd conv channel mismatch: x has {x.shape[-1]}, kernel expects {kernel.shape[2]}")
    padding = padding.lower()
    if m not in TILES:
        raise ValueError(f"winograd tile must be one of {TILES}, got {m!r}")
    out_hw, _, _ = _geometry(x.shape[1], x.shape[2], m, padding)
    if min(out_hw) <= 0:
        raise ValueError(f"winograd conv: input {x.shape[1]}x{x.shape[2]} too small for a 3x3 {padding!r} conv")
    return (_conv3x3_remat if remat else _conv3x3)(x, kernel, padding, m)


# ---------------------------------------------------------------------------------------------
# "auto" picks Winograd only where it measured faster here: a one-time calibration per conv shape,
# cached per machine (CPU model, core count, jax, oneDNN and this file's source).

CALIBRATION_FILE = "conv_calibration.json"
MARGIN = 0.9  # Winograd must take under 90 % of the other formulation's time to be chosen
CALIBRATION_BATCH = 8
CALIBRATION_ROUNDS = 3


def fingerprint() -> str:
    """What a calibration holds for: this CPU model and core count, jax, oneDNN and the library built
    on it, this formulation."""
    import hashlib

    from . import onednn

    src = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()[:12]
    lib = onednn.library_path().stem if onednn.available() else "none"  # its name hashes the conv source
    return f"{cpu_name()}|cpus={os.cpu_count()}|jax={jax.__version__}|onednn={onednn.version()}:{lib}|winograd={src}"


def calibration_path():
    from . import onednn

    return onednn.cache_dir().parent / CALIBRATION_FILE


def shape_key(hw, cin: int, cout: int) -> str:
    return f"{int(hw[0])}x{int(hw[1])}:{int(cin)}->{int(cout)}"


CALIBRATION_MAX_BYTES = 1 << 20  # a calibration file holds a few records: anything larger is not one
_warned: set = set()  # (file, problem) already warned about in this process


def _warn_once(path, problem: str) -> None:
    import warnings

    if (str(path), problem) not in _warned:
        _warned.add((str(path), problem))
        warnings.warn(f"conv calibration file {path}: {problem}", stacklevel=3)


def _read_calibration_file(path) -> tuple[dict, str | None]:
    """(the file's JSON object, None), or ({}, why it is not used): missing, not a regular file (a
    FIFO or a device is never opened for reading, so nothing blocks), too large, not JSON, not an object."""
    import json
    import stat

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except (FileNotFoundError, NotADirectoryError):  # no calibration file there
        return {}, None
    except OSError as e:
        return {}, f"unreadable ({e.strerror or e}); ignored"
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            return {}, "not a regular file; ignored"
        if st.st_size > CALIBRATION_MAX_BYTES:
            return {}, f"{st.st_size} bytes, more than a calibration file holds ({CALIBRATION_MAX_BYTES}); ignored"
        with os.fdopen(fd, "rb") as f:
            fd = None
            raw = f.read(CALIBRATION_MAX_BYTES + 1)
    except OSError as e:
        return {}, f"unreadable ({e.strerror or e}); ignored"
    finally:
        if fd is not None:
            os.close(fd)
    try:
        data = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        return {}, f"not JSON ({type(e).__name__}); ignored"
    if not isinstance(data, dict):
        return {}, f"holds a JSON {type(data).__name__}, not an object; ignored"
    return data, None


def _number(v) -> bool:
    import math

    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0


def record_problem(rec) -> str | None:
    """What makes a calibration record unusable, naming the field, or None. A record is
    {"choice": impl, "baseline": impl, "times": {impl: seconds >= 0}, "batch": int >= 1, "when": text}."""
    if not isinstance(rec, dict):
        return f"a JSON {type(rec).__name__}, not an object"
    for field in ("choice", "baseline"):
        if not isinstance(rec.get(field), str):
            return f"'{field}' is {rec.get(field)!r:.40}, not a conv impl name"
    times = rec.get("times")
    if not isinstance(times, dict) or not times:
        return f"'times' is {times!r:.40}, not an object of seconds per impl"
    for k, v in times.items():
        if not _number(v):
            return f"'times.{k:.40}' is {v!r:.40}, not a number of seconds >= 0"
    b = rec.get("batch")
    if not (isinstance(b, int) and not isinstance(b, bool) and b >= 1):
        return f"'batch' is {b!r:.40}, not a whole number >= 1"
    if not isinstance(rec.get("when", ""), str):
        return f"'when' is {rec.get('when')!r:.40}, not text"
    return None


def load_calibration(path=None) -> dict:
    """{shape key: record} measured on this machine (records of other machines are ignored). A record
    that does not fit the schema (:func:`record_problem`) is ignored with one warning naming the file
    and the field; so is a file that is not a regular JSON file (nothing is read from a FIFO)."""
    p = calibration_path() if path is None else path
    data, problem = _read_calibration_file(p)
    if problem:
        _warn_once(p, problem)
        return {}
    got = data.get(fingerprint(), {})
    if not isinstance(got, dict):
        _warn_once(p, f"this machine's entry is a JSON {type(got).__name__}, not an object of records; ignored")
        return {}
    out, bad = {}, []
    for key, rec in got.items():
        why = record_problem(rec)
        if why is None:
            out[key] = rec
        else:
            bad.append(f"{key!r:.60}: {why}")
    if bad:
        _warn_once(p, f"{len(bad)} record(s) ignored ({'; '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})")
    return out


CALIBRATE_ENV = "SONNET_JAX_CONV_CALIBRATE"
# under "auto" (the default) a missing shape is calibrated on first use when one image's forward conv
# is at least this many FLOPs: the paper window's convs (90 x 173 at 32 and 64 channels: 0.29 and
# 1.15 GFLOP), where a run takes hours, not the small presets' (15 x 33 x 32: 9 MFLOP)
AUTO_CALIBRATE_FLOPS = 1e8


def calibration_mode() -> str:
    """``SONNET_JAX_CONV_CALIBRATE``: "auto" (default), "1" (every shape), "0" (never); ValueError otherwise."""
    v = os.environ.get(CALIBRATE_ENV, "auto").lower()
    if v in ("1", "true", "yes", "on"):
        return "1"
    if v in ("0", "false", "no", "off"):
        return "0"
    if v != "auto":
        raise ValueError(f"{CALIBRATE_ENV}={v!r}: choose auto, 1 or 0")
    return v


@contextlib.contextmanager
def no_calibration():
    """No conv shape is timed on first use inside this (for reports of what "auto" picks, which must
    not start measurements themselves)."""
    old = os.environ.get(CALIBRATE_ENV)
    os.environ[CALIBRATE_ENV] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(CALIBRATE_ENV, None)
        else:
            os.environ[CALIBRATE_ENV] = old


def wants_calibration(hw, cin: int, cout: int) -> bool:
    """Whether a conv shape missing from this machine's calibration is measured on first use."""
    from .conv import conv_flops

    mode = calibration_mode()
    return mode == "1" or (mode == "auto" and conv_flops((1, *hw, cin), (3, 3, cin, cout)) >= AUTO_CALIBRATE_FLOPS)


def calibrated_choice(hw, cin: int, cout: int, path=None):
    """The calibration record of this conv shape on this machine, or None when it was not measured.

    A missing shape is measured first where :func:`wants_calibration` says so, in a subprocess
    (``python -m sonnet_jax.ops.winograd calibrate H W CIN COUT``: about half a minute, once per
    machine; a line on stderr says so), so a paper-size run picks its fastest conv by itself."""
    rec = load_calibration(path).get(shape_key(hw, cin, cout))
    if rec is None and wants_calibration(hw, cin, cout) and _writable(calibration_path() if path is None else path):
        import subprocess
        import sys

        print(
            f"sonnet-jax: timing the conv formulations for {shape_key(hw, cin, cout)} on this machine "
            f"(once; {CALIBRATE_ENV}=0 skips it) ...",
            file=sys.stderr,
            flush=True,
        )
        cmd = [
            sys.executable,
            "-m",
            "sonnet_jax.ops.winograd",
            "calibrate",
            str(hw[0]),
            str(hw[1]),
            str(cin),
            str(cout),
        ]
        env = {**os.environ, CALIBRATE_ENV: "0"}
        subprocess.run(cmd, env=env, check=False, stdout=subprocess.DEVNULL)
        rec = load_calibration(path).get(shape_key(hw, cin, cout))
    return rec


def _writable(path) -> bool:
    """Whether a calibration can be stored at ``path`` (a timing whose result cannot be kept is not
    started: one warning naming the folder instead)."""
    import tempfile

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            return True
    except OSError as e:
        _warn_once(path, f"its folder cannot be written ({e.strerror or e}); conv shapes are not calibrated")
        return False


def _save_record(key: str, rec: dict, path=None) -> None:
    import json
    import tempfile

    p = calibration_path() if path is None else path
    p.parent.mkdir(parents=True, exist_ok=True)
    data, _ = _read_calibration_file(p)  # what cannot be read is replaced (a FIFO is never read)
    mine = data.get(fingerprint())
    mine = {k: v for k, v in mine.items() if record_problem(v) is None} if isinstance(mine, dict) else {}
    data[fingerprint()] = {**mine, key: rec}
    fd, tmp = tempfile.mkstemp(suffix=".json", dir=p.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=1)
    os.replace(tmp, p)  # atomic: concurrent calibrations never leave half a file


FAST = ("winograd", "winograd_native")  # what a calibration may choose over the baseline


def decide(times: dict, baseline: str, margin: float = MARGIN) -> str:
    """The formulation to use from best fwd+bwd times {impl: s}: the fastest Winograd formulation
    measured (FAST), only below margin x the baseline's time; else the baseline."""
    fast = {i: t for i, t in times.items() if i in FAST}
    if fast and baseline in times:
        best = min(fast, key=fast.get)
        if fast[best] < margin * times[baseline]:
            return best
    return baseline


def fwd_bwd(impl: str):
    """jit(x, k, g) -> (<conv(x, k), g>, d/dx, d/dk) of a "same" conv with ``impl``: the work one
    conv layer does in a training step (forward, input and kernel gradient), for timing. The
    forward's value is returned, so XLA cannot drop the forward conv as dead code (with ``jax.grad``
    alone it does: the cotangent ``g`` does not depend on the forward's output)."""
    from . import conv

    return jax.jit(jax.value_and_grad(lambda x, k, g: jnp.vdot(conv.conv2d(x, k, impl=impl), g), (0, 1)))


def calibrate(hw, cin: int, cout: int, batch: int = CALIBRATION_BATCH, rounds: int = CALIBRATION_ROUNDS, path=None):
    """Time one forward + backward (input and kernel gradient) of a 3x3 "same" conv at this shape,
    the Winograd formulations (XLA ops; native F(2x2, 3x3) where this CPU and shape take it) against
    what "auto" picks without them, interleaved round by round (best of ``rounds``); store and
    return the record {"choice", "baseline", "times", "batch", "when"}."""
    import time

    from . import conv, onednn

    baseline = conv.resolve_impl("auto", (3, 3, cin, cout), 1)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(batch, hw[0], hw[1], cin)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(3, 3, cin, cout)) * 0.05, jnp.float32)
    g = jnp.asarray(rng.normal(size=(batch, hw[0], hw[1], cout)), jnp.float32)
    fns = {}
    native = onednn.winograd_native_support()[0] and onednn.winograd_native_fits((3, 3, cin, cout), (1, 1), (1, 1))
    for impl in (baseline, "winograd") + (("winograd_native",) if native else ()):
        fns[impl] = fwd_bwd(impl)
        jax.block_until_ready(fns[impl](x, k, g))
    times = {i: [] for i in fns}
    for _ in range(rounds):
        for impl, fn in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(fn(x, k, g))
            times[impl].append(time.perf_counter() - t)
    return store_calibration(hw, cin, cout, {i: min(t) for i, t in times.items()}, baseline, batch, path)


def store_calibration(hw, cin, cout, times: dict, baseline: str, batch: int, path=None) -> dict:
    """Record measured fwd+bwd seconds {impl: s} of a 3x3 conv shape as this machine's calibration
    (the choice by :func:`decide`); returns the record."""
    import time

    rec = {
        "choice": decide(times, baseline),
        "baseline": baseline,
        "times": {k: float(v) for k, v in times.items()},
        "batch": int(batch),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    _save_record(shape_key(hw, cin, cout), rec, path)
    return rec


def _main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m sonnet_jax.ops.winograd")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("calibrate", help="time Winograd against the default conv at one 3x3 shape; cache the choice")
    for n in ("height", "width", "cin", "cout"):
        c.add_argument(n, type=int)
    c.add_argument("--batch", type=int, default=CALIBRATION_BATCH)
    a = ap.parse_args(argv)
    import sys

    from . import onednn

    onednn.ensure_built()
    try:
        rec = calibrate((a.height, a.width), a.cin, a.cout, a.batch)
    except OSError as e:
        print(f"calibration not stored in {calibration_path()}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"{shape_key((a.height, a.width), a.cin, a.cout)}: {rec}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
