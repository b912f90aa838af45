"""The ONNX graph of a bundle's model (``sonnet-jax export --onnx``), made with jax2onnx.

The graph is traced from the JAX model itself (``sonnet_jax.models``) with the plain XLA
convolution path (``conv_impl="lax"``, float32), so it holds only standard ONNX operators (Conv,
Gemm, Relu, ReduceMax, ...: no custom calls, which ``export_onnx`` checks). Interface, the same
as the numpy runtime's ``Predictor``::

    inputs   target, left, right   float32 (B, T, W)   cleaned, unscaled diner windows
             bite                  float32 (B, 2)      (time since the last bite [s], number of bites)
                                                       as the model sees them (robot factor applied)
    output   logit                 float32 (B,)        P(feed now) = sigmoid(logit)

B is dynamic. The min-max scaler (for TCNs trained with it) is part of the graph, so a robot
stack feeds it the same windows as the numpy runtime. A Couplet model's graph has the ``target``
input too (unused), so that every graph has one interface.

Needs the ``onnx`` extra (jax2onnx, onnx, onnxruntime). The exporter checks the graph with
onnx.checker and runs it in ONNX Runtime against the numpy runtime before the bundle is written.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata as md
import logging

import jax
import jax.numpy as jnp
import numpy as np

from sonnet_jax.models.registry import get_model
from sonnet_jax.ops.conv import ConvSpec
from sonnet_jax.runtime import Predictor
from sonnet_jax.runtime.codec import BundleError
from sonnet_jax.runtime.graph import logit_error, logit_tolerance
from sonnet_jax.runtime.manifest import ONNX_INPUTS, ONNX_OUTPUT

OPSET = 17
STANDARD_DOMAINS = ("", "ai.onnx")


def _require() -> None:
    missing = []
    for mod in ("jax2onnx", "onnx", "onnxruntime"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise BundleError(
            f"export --onnx needs {', '.join(missing)}: pip install 'sonnet-jax[onnx]' "
            "(or export without --onnx: the numpy runtime needs nothing)"
        )


def versions() -> dict:
    out = {}
    for pkg in ("jax2onnx", "onnx", "onnxruntime"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def onnx_graph(
    name: str, mcfg, spec, variables: dict, lo: np.ndarray, hi: np.ndarray, scaled: bool, eps: float
) -> bytes:
    """The serialised ONNX model (module doc) of model ``name`` with ``variables`` and the scaler."""
    _require()
    import onnx
    from jax2onnx import to_onnx

    cfg, conv = mcfg, ConvSpec("lax", "float32")  # plain XLA convolutions: standard ONNX Conv nodes
    model = get_model(name)
    v = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), variables)
    lo32 = jnp.asarray(lo, jnp.float32)
    span = jnp.asarray(np.maximum(np.asarray(hi, np.float32) - np.asarray(lo, np.float32), np.float32(eps)))

    def fn(target, left, right, bite):
        xs = [target, left, right]
        if scaled:
            xs = [(x - lo32[i]) / span[i] for i, x in enumerate(xs)]
        batch = {"target": xs[0], "left": xs[1], "right": xs[2], "bite": bite}
        return model.apply(v, batch, cfg=cfg, spec=spec, train=False, conv=conv)[0]

    T, W = spec.frames, spec.width
    quiet = [logging.getLogger(n) for n in ("onnx_ir", "onnx_ir.serde", "jax2onnx")]
    levels = [lg.level for lg in quiet]
    for lg in quiet:
        lg.setLevel(logging.ERROR)
    try:
        proto = to_onnx(
            fn,
            [("B", T, W)] * 3 + [("B", 2)],
            model_name=f"sonnet_jax_{name.replace('-', '_')}",
            opset=OPSET,
            input_names=list(ONNX_INPUTS),
            output_names=[ONNX_OUTPUT],
        )
    finally:
        for lg, lev in zip(quiet, levels):
            lg.setLevel(lev)
    custom = sorted({f"{n.domain}:{n.op_type}" for n in proto.graph.node if n.domain not in STANDARD_DOMAINS})
    if custom or len(proto.functions):
        raise BundleError(
            f"the ONNX graph of {name} holds non-standard operators {custom} or "
            f"{len(proto.functions)} local functions; refusing to write it"
        )
    # jax2onnx records some intermediate shapes of flax's BatchNorm in the wrong layout (NHWC vs NCHW
    # value_info around its Transposes; the computed values are right). The value_info annotations
    # are optional: drop them and let the checker (and ONNX Runtime) infer every shape itself.
    del proto.graph.value_info[:]
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def check_graph(data: bytes, predictor_numpy, *, n: int = 4, seed: int = 0) -> float:
    """Max |z_onnx - z| / (1 + |z|) of the logits on ``n`` random windows (pixel-scale features,
    bite features in their real ranges), z the float64 numpy forward; BundleError above
    ``sonnet_jax.runtime.graph.logit_tolerance`` (the load check's rule). A check of the export, not
    the parity test (tests/test_onnx.py compares on real windows to 1e-5)."""
    b = predictor_numpy.bundle
    rng = np.random.default_rng(seed)
    x = [np.abs(rng.normal(100.0, 50.0, (n, b.inputs.frames, b.inputs.width))).astype(np.float32) for _ in range(3)]
    bite = np.stack([rng.uniform(0, 120, n), rng.integers(0, 60, n)], 1).astype(np.float32)
    b2 = dataclasses.replace(b, onnx_bytes=data)
    zo = Predictor(b2, backend="onnx", threads=1).logits(*x, bite)
    z32 = predictor_numpy.logits(*x, bite)
    z64 = Predictor(b, backend="numpy", dtype=np.float64).logits(*x, bite)
    err, tol = logit_error(zo, z64), logit_tolerance(z32, z64)
    if not err <= tol:
        raise BundleError(
            f"the ONNX graph of {b.model_name} differs from the numpy runtime: relative logit "
            f"error {err:.2e} (tolerance {tol:.2g}); refusing to write it"
        )
    return err
