"""Batched prediction from a bundle: the JAX model's output on the same windows, in numpy or ONNX Runtime.

Backends (``Predictor(bundle, backend=...)``):

- ``"numpy"``: the forward passes of ``sonnet_jax.runtime.models`` (numpy only, always available);
- ``"onnx"``: the bundle's ONNX graph (``export --onnx``) in ONNX Runtime (``pip install
  onnxruntime``); the graph holds the scaler, so it takes the same unscaled windows;
- ``"auto"`` (default): ``"onnx"`` when onnxruntime is importable and the bundle has a graph,
  else ``"numpy"``.

Both give the JAX model's probabilities to 1e-5 (tests/test_onnx.py). The graph is not trusted
because its checksum agrees (anyone can re-sign a manifest): before a predictor uses it, it runs
the graph on the bundle's check windows (``sonnet_jax.runtime.graph``: fixed ones over the
features' range, whose logits the exporter recorded, ones reaching far beyond that range, and
fresh random ones) and refuses it (``BundleError`` naming the file) unless it matches the numpy
forward of the checked weights to 1e-4 on every one; a graph holding non-finite tensors is
refused when the bundle is loaded. ``"auto"`` refuses such a bundle too, rather than quietly
falling back. Inputs are validated the
same way for both: NaN or infinite values in windows or bite features are refused (``ValueError``
naming the input, the window and the count): batch windows must be cleaned first
(``clean_frames``), and a bite vector has no "missing" value to fill in.
"""

from __future__ import annotations

import importlib.util
import os

import numpy as np

from sonnet_jax.arch import is_triplet

from .bundle import Bundle, BundleError, check_graph_tensors, load_bundle
from .graph import check_windows, fresh_windows, logit_error, logit_tolerance, range_tolerance, range_windows
from .manifest import ONNX, ONNX_INPUTS, ONNX_OUTPUT
from .models import forward
from .nn import sigmoid

BACKENDS = ("auto", "numpy", "onnx")


def onnxruntime_available() -> bool:
    return importlib.util.find_spec("onnxruntime") is not None


def _nonfinite(name: str, x: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(x)
    if bad.any():
        rows = np.nonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0]
        n_nan, n_inf = int(np.isnan(x).sum()), int(np.isinf(x).sum())
        raise ValueError(
            f"{name!r} {what} hold {n_nan} NaN and {n_inf} infinite value(s) (window(s) "
            f"{rows[:5].tolist()}{' ...' if rows.size > 5 else ''}): "
            + (
                "clean them first (sonnet_jax.runtime.clean_frames fills detector gaps as in training;"
                " infinite values are not features)"
                if what == "windows"
                else "bite features must be finite (seconds since the last bite, number of bites)"
            )
        )


def _first_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[0][:300] if lines else ''}"


class Predictor:
    """``predict_proba(target, left, right, bite)`` for windows at the bundle's fps and layout.

    Diner windows are (B, T, W) (or (T, W) for one window), cleaned (finite, see
    ``sonnet_jax.runtime.clean_frames``) and *unscaled*: the bundle's min-max scaler is applied
    here (numpy) or in the graph (onnx) when the model was trained with one. ``bite`` is (B, 2)
    (time since last bite in s, number of bites, both >= 0) as the model saw them in training: no
    robot factor is applied here (the streaming predictor does that).

    ``threads``: ONNX Runtime's intra-op threads (None: its default, all cores); the numpy backend
    uses BLAS's own setting (``OPENBLAS_NUM_THREADS`` or threadpoolctl).
    """

    def __init__(
        self,
        bundle: Bundle | str | os.PathLike,
        *,
        expected_spec=None,
        dtype=np.float32,
        backend: str = "auto",
        threads: int | None = None,
    ):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
        self.bundle = bundle if isinstance(bundle, Bundle) else load_bundle(bundle, expected_spec)
        self.dtype = np.dtype(dtype)
        b = self.bundle
        self._params, self._stats, self._lo, self._span = self._weights(self.dtype)
        self.triplet = is_triplet(b.model_name)
        self.backend = "numpy"
        self.graph_check_error: float | None = None  # onnx: the graph's largest relative logit difference
        if backend == "auto":
            backend = "onnx" if (b.has_onnx and onnxruntime_available() and self.dtype == np.float32) else "numpy"
        if backend == "onnx":
            self._session = self._onnx_session(threads)
            self.graph_check_error = self._check_graph()
            self.backend = "onnx"

    def _onnx_session(self, threads):
        b = self.bundle
        if not b.has_onnx:
            raise BundleError(
                f"{b.path}: the bundle has no ONNX graph; re-export it with "
                "`sonnet-jax export RUN --out BUNDLE --onnx`, or use backend='numpy'"
            )
        if self.dtype != np.float32:
            raise ValueError(f"the ONNX graph is float32; dtype {self.dtype} needs backend='numpy'")
        if not onnxruntime_available():
            raise ImportError(
                "backend='onnx' needs onnxruntime (pip install onnxruntime, or the sonnet-jax "
                "[onnx] extra); backend='numpy' needs nothing"
            )
        import onnxruntime as ort

        so = ort.SessionOptions()
        if threads is not None:
            so.intra_op_num_threads = int(threads)
            so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.log_severity_level = 3
        where = b.path / b.manifest.get("onnx", {}).get("file", ONNX)
        check_graph_tensors(b.onnx_bytes, where)
        try:
            sess = ort.InferenceSession(b.onnx_bytes, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime's own exception types
            raise BundleError(f"{where}: ONNX Runtime cannot load the graph ({_first_line(e)}); refusing it") from None
        names = [i.name for i in sess.get_inputs()]
        outs = [o.name for o in sess.get_outputs()]
        if names != list(ONNX_INPUTS) or outs != [ONNX_OUTPUT]:
            raise BundleError(
                f"{b.path}: the ONNX graph has inputs {names} and outputs {outs}; expected "
                f"{list(ONNX_INPUTS)} and [{ONNX_OUTPUT!r}]"
            )
        for i in sess.get_inputs()[:3]:
            if list(i.shape[1:]) != [b.inputs.frames, b.inputs.width]:
                raise BundleError(
                    f"{b.path}: the ONNX graph's input {i.name!r} is {i.shape}, the manifest says "
                    f"(B, {b.inputs.frames}, {b.inputs.width})"
                )
        return sess

    def _weights(self, dtype) -> tuple:
        """(params, batch stats, scaler lo, scaler span) of the bundle as ``dtype`` arrays."""
        b = self.bundle
        cast = lambda t: {k: cast(v) if isinstance(v, dict) else np.asarray(v, dtype) for k, v in t.items()}  # noqa: E731
        lo = np.asarray(b.scaler_lo, dtype)
        return (
            cast(b.params),
            cast(b.batch_stats),
            lo,
            np.maximum(np.asarray(b.scaler_hi, dtype) - lo, dtype.type(b.scaler_eps)),
        )

    def _check_graph(self) -> float:
        """The graph's logits on the check windows (``sonnet_jax.runtime.graph``: fixed ones in the
        features' range, range windows beyond it and fresh random ones) against the numpy forward of
        the bundle's weights, and the fixed ones' against the logits the exporter recorded (manifest
        ``onnx.check_logits``); BundleError when they differ. Returns the largest relative difference."""
        b = self.bundle
        where = b.path / b.manifest.get("onnx", {}).get("file", ONNX)
        parts = (check_windows(b), range_windows(b), fresh_windows(b, np.random.default_rng()))
        x = [np.concatenate(p) for p in zip(*parts)]
        k = len(parts[0][0])  # the fixed windows, in the features' range; then the ones reaching beyond it
        batch = self._inputs(*x)
        n = batch["left"].shape[0]
        z_np = self._numpy_logits(dict(batch))
        z64 = self._numpy_logits(dict(batch), np.float64)
        tol, tol_far = logit_tolerance(z_np[:k], z64[:k]), range_tolerance(z_np[k:], z64[k:])
        try:
            z = self._run_onnx(batch)
        except Exception as e:
            raise BundleError(
                f"{where}: the ONNX graph fails on the check windows ({_first_line(e)}); refusing it"
            ) from None
        if z.shape != (n,):
            raise BundleError(
                f"{where}: the ONNX graph returns {z.size} logit(s) for {n} check windows, not one per window; "
                "refusing it"
            )
        recorded = b.manifest.get("onnx", {}).get("check_logits")
        if recorded is not None:
            rec = np.asarray(recorded, np.float64)
            e_rec = logit_error(rec, z64[: rec.size])
            if not e_rec <= tol:
                raise BundleError(
                    f"{where}: the numpy forward of the weights differs from the logits recorded at export "
                    f"('onnx.check_logits') by {e_rec:.2e} (relative; tolerance {tol:.2g}); refusing the graph"
                )
        err, err_far = logit_error(z[:k], z64[:k]), logit_error(z[k:], z64[k:])
        for e, t, which in ((err, tol, "in the features' range"), (err_far, tol_far, "beyond the features' range")):
            if not e <= t:
                raise BundleError(
                    f"{where}: the ONNX graph does not compute the bundle's model: its logits on the check windows "
                    f"{which} differ from the numpy forward of the weights by {e:.2e} (relative; tolerance {t:.2g}; "
                    "another model's or export's graph, or an edited one); refusing it (backend='numpy' runs the "
                    "weights)"
                )
        return max(err, err_far)

    def _run_onnx(self, batch) -> np.ndarray:
        feeds = {k: np.ascontiguousarray(batch[k], np.float32) for k in ONNX_INPUTS}
        return np.asarray(self._session.run(None, feeds)[0], np.float64).reshape(-1)

    @property
    def threshold(self) -> float:
        return self.bundle.threshold

    def _window(self, x, name: str) -> np.ndarray:
        b = self.bundle
        x = np.asarray(x, self.dtype)
        if x.ndim == 2:
            x = x[None]
        if x.ndim != 3 or x.shape[1:] != (b.inputs.frames, b.inputs.width):
            raise ValueError(
                f"{name!r} windows must be (B, {b.inputs.frames}, {b.inputs.width}) (frames at {b.inputs.fps:g} fps x "
                f"features {b.inputs.groups}), got {tuple(np.shape(x))}"
            )
        _nonfinite(name, x, "windows")
        return x

    def _inputs(self, target, left, right, bite) -> dict[str, np.ndarray]:
        """Validated, unscaled inputs {target, left, right, bite} (target zeros for a Couplet model
        called without one)."""
        batch = {"left": self._window(left, "left"), "right": self._window(right, "right")}
        B = batch["left"].shape[0]
        if target is not None:
            batch["target"] = self._window(target, "target")  # Couplet models check its shape only
        elif self.triplet:
            raise ValueError("a Triplet model needs the target's windows")
        else:
            batch["target"] = np.zeros_like(batch["left"])
        if bite is None:
            bite = np.zeros((B, 2))
        bite = np.asarray(bite, self.dtype)
        if bite.size % 2 or (bite.ndim == 2 and bite.shape[1] != 2) or bite.ndim > 2:
            raise ValueError(f"bite must be (B, 2) (time since the last bite in s, number of bites), got {bite.shape}")
        bite = bite.reshape(-1, 2)
        if any(v.shape[0] != B for v in batch.values()) or bite.shape[0] != B:
            raise ValueError(f"batch sizes differ: diners {[v.shape[0] for v in batch.values()]}, bite {bite.shape[0]}")
        _nonfinite("bite", bite, "features")
        if (bite < 0).any():
            raise ValueError(
                f"bite features must be >= 0 (seconds since the last bite, number of bites), got "
                f"{bite[(bite < 0).any(axis=1)][:3].tolist()}"
            )
        batch["bite"] = bite if self.bundle.inputs.use_bite else np.zeros_like(bite)
        return batch

    def logits(self, target, left, right, bite) -> np.ndarray:
        batch = self._inputs(target, left, right, bite)
        if self.backend == "onnx":
            return self._run_onnx(batch)
        return self._numpy_logits(batch)

    def _numpy_logits(self, batch: dict, dtype=None) -> np.ndarray:
        b = self.bundle
        dt = self.dtype if dtype is None else np.dtype(dtype)
        params, stats, lo, span = (
            (self._params, self._stats, self._lo, self._span) if dt == self.dtype else self._weights(dt)
        )
        batch = {k: np.asarray(v, dt) for k, v in batch.items()}
        if b.scaled:
            for slot, k in enumerate(("target", "left", "right")):
                batch[k] = (batch[k] - lo[slot]) / span[slot]
        return np.asarray(forward(params, stats, batch, b.config, b.inputs, dt), np.float64)

    def predict_proba(self, target, left, right, bite) -> np.ndarray:
        """P(feed now) per window, (B,) float64."""
        return sigmoid(self.logits(target, left, right, bite))

    def predict(self, target, left, right, bite) -> np.ndarray:
        """Feed decisions (probability >= the bundle's threshold), (B,) bool."""
        return self.predict_proba(target, left, right, bite) >= self.threshold
