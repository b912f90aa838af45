"""`sonnet-jax env`: what this process runs with (`--build`: the native convolutions; `--calibrate`:
time them at the paper window's 3x3 convs for conv_impl "auto")."""

from __future__ import annotations

import os
import platform
import sys


def winograd_lines() -> list[str]:
    """What "auto" picks for the paper-shape wide 3x3 convs and why, and this machine's calibrations
    (read from the calibration file: nothing is timed)."""
    from sonnet_jax.ops import calibration, conv, onednn, tuning

    ok, why = onednn.winograd_native_support()
    m = onednn.native_tile()
    state = "runs" if ok else "refused"
    out = [f"native Winograd F({m}x{m}, 3x3) convolution (conv_impl 'winograd_native'): {state} ({why})"]
    for hw, cin, cout in tuning.PAPER_SHAPES:
        shape = (1, *hw, cin)
        name = conv.resolve_impl("auto", (3, 3, cin, cout), 1, x_shape=shape)
        _, why = conv.auto_choice((3, 3, cin, cout), 1, "float32", shape)
        out.append(f"conv_impl 'auto' for 3x3 stride-1 convs at {hw[0]}x{hw[1]}, {cin}->{cout}: {name} ({why})")
    recs = calibration.load_calibration()
    if recs:
        out.append(f"conv calibrations of this machine ({calibration.calibration_path()}):")
        for key, rec in sorted(recs.items()):
            t = ", ".join(f"{k} {v:.3f} s" for k, v in rec.get("times", {}).items())
            out.append(f"  {key} -> {rec.get('choice')} ({t} fwd+bwd at B={rec.get('batch')}, {rec.get('when')})")
    return out


def describe() -> str:
    """What this process runs on and with: for bug reports and benchmark notes (``sonnet-jax env``)."""
    import jax

    from sonnet_jax.hostenv import cpu_line, thp_mode
    from sonnet_jax.ops import conv, native, onednn

    lines = [
        f"python {sys.version.split()[0]} ({sys.executable})",
        f"platform {platform.platform()}",
        cpu_line(),
        f"jax {jax.__version__}, backend {jax.default_backend()}, devices {jax.devices()}",
    ]
    if native.loaded():
        try:
            pk = onednn.fma_peak(0.3)
            lines.append(f"fp32 FMA peak, measured: {pk['gflops']:.0f} GFLOP/s ({pk['isa']} x {pk['threads']} threads)")
        except RuntimeError as e:
            lines.append(f"fp32 FMA peak: not measured ({e})")
    if native.available():
        lines.append(f"oneDNN convolution: available (oneDNN {native.version()}, {native.library_path()})")
        for c in (64, 32):
            gemm, impl = onednn.wgrad_plan((90, 173), c, c)
            lines.append(
                f"oneDNN kernel gradient, 90 x 173 x {c} 3x3 conv: "
                + (f"GEMMs (oneDNN's backward-weights convolution here is {impl})" if gemm else f"oneDNN {impl}")
                + f" [{onednn.WGRAD_ENV}={os.environ.get(onednn.WGRAD_ENV, 'auto')}]"
            )
        strided = dict(kernel=(3, 3), pads=((0, 0), (0, 0)), stride=(2, 2))
        for ci, co in ((64, 32), (32, 16)):  # the SoNNET's strided 3x3 convs at w = 2 and 1
            how = []
            for name, plan in (("fwd", None), ("bwd_weights", onednn.wgrad_plan), ("bwd_data", onednn.dgrad_plan)):
                isa = onednn.strided_plan(name, (90, 173), ci, co, **strided)
                if isa:
                    how.append(f"native ({isa} kernels)")
                elif plan is None:
                    how.append("oneDNN")
                else:
                    gemm, impl = plan((90, 173), ci, co, **strided)
                    how.append("GEMMs" if gemm else f"oneDNN {impl}")
            modes = ", ".join(
                f"{e}={os.environ.get(e, 'auto')}"
                for e in (onednn.NATIVE_STRIDED_ENV, onednn.WGRAD_ENV, onednn.DGRAD_ENV)
            )
            lines.append(
                f"strided 3x3 conv 90 x 173 x {ci} -> {co} (stride 2, conv impl onednn): forward {how[0]}, "
                f"kernel gradient {how[1]}, input gradient {how[2]} [{modes}]"
            )
    else:
        lines.append(f"oneDNN convolution: unavailable ({native.unavailable_reason()})")
    ok, why = onednn.native_bf16()
    lines.append(f"bfloat16 convolutions (exec.conv_precision=bfloat16): {'native' if ok else 'refused'} ({why})")
    lines.append(
        f"conv_impl 'auto' resolves to: {conv.resolve_impl('auto', (3, 3, 64, 64))} "
        f"(wide 3x3), {conv.resolve_impl('auto', (3, 1, 8, 16))} (narrow temporal), where no calibration applies"
    )
    lines.extend(winograd_lines())
    lines.append(f"transparent huge pages: {thp_mode()}; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}")
    return "\n".join(lines)


def cmd_env(a) -> int:
    from sonnet_jax.ops import native

    if a.build or a.calibrate:
        ok = native.ensure_built(verbose=a.build)
        if a.build:
            said = "built and loaded" if ok else f"not available: {native.unavailable_reason()}"
            print(f"oneDNN convolution: {said}", file=sys.stderr)
    if a.calibrate:
        from sonnet_jax.ops import onednn, tuning

        ok, why = onednn.winograd_native_support()
        if not ok:
            print(f"nothing to calibrate: the native Winograd kernels cannot run here ({why})", file=sys.stderr)
        for hw, cin, cout in tuning.PAPER_SHAPES if ok else ():
            rec = tuning.calibrate(hw, cin, cout)
            print(f"calibrated {hw[0]}x{hw[1]}:{cin}->{cout}: {rec['choice']} ({rec['times']})", file=sys.stderr)
    print(describe())
    return 0


def register(sub) -> None:
    s = sub.add_parser("env", help="what this process runs with: jax backend, conv impl, oneDNN, bf16, huge pages")
    s.add_argument(
        "--build",
        action="store_true",
        help="build (once, cached) the native convolutions when a C++ compiler and the oneDNN wheel are here",
    )
    s.add_argument(
        "--calibrate",
        action="store_true",
        help="time the native Winograd convs against oneDNN at the paper window's 3x3 shapes (about a minute) "
        "and cache which one conv_impl='auto' uses on this machine (plan and loso do it for their model's "
        "paper-size shapes that have no record)",
    )
    s.set_defaults(fn=cmd_env)
