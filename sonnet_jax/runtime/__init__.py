"""The robot-side runtime: load a verified bundle and predict with numpy (or ONNX Runtime), no JAX.

    from sonnet_jax.runtime import load_bundle, Predictor, StreamingPredictor
    bundle = load_bundle("bundle/", expected_spec=my_feature_layout)   # checksums, fields, shapes, layout
    bundle.inputs.frames, bundle.inputs.fps, bundle.inputs.groups      # what a window must be
    p = Predictor(bundle).predict_proba(target, left, right, bite)    # batched windows
    stream = StreamingPredictor(bundle)                               # every 3 s on the last 6 s
    for d in stream.push_frames(t, target_row, left_row, right_row): ...
    stream.push_bite(t_fed)

Baselines with the same interface: ``FixedIntervalPolicy`` (44.5 s), ``AlwaysFeedPolicy`` and
``MouthOpenPolicy`` (feeds when the target opens their mouth, from the face keypoints).
Importing this package never imports jax (tests/test_runtime_nojax.py checks it); onnxruntime is
imported only by ``Predictor(backend="onnx" | "auto")`` on a bundle with an ONNX graph.
"""

from .bundle import Bundle, Inputs, SpecMismatchError, check_spec, load_bundle
from .clean import clean_frames
from .codec import BundleError, read_safetensors, write_safetensors
from .manifest import FORMAT, FORMAT_VERSION
from .mouth import MouthOpenPolicy, mouth_opening
from .predictor import Predictor, onnxruntime_available
from .stream import (
    FIXED_INTERVAL_S,
    MAX_CATCHUP_TICKS,
    AlwaysFeedPolicy,
    Decision,
    FixedIntervalPolicy,
    StreamingPredictor,
)

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "Bundle",
    "BundleError",
    "Inputs",
    "SpecMismatchError",
    "check_spec",
    "load_bundle",
    "read_safetensors",
    "write_safetensors",
    "clean_frames",
    "Predictor",
    "StreamingPredictor",
    "FixedIntervalPolicy",
    "AlwaysFeedPolicy",
    "MouthOpenPolicy",
    "mouth_opening",
    "Decision",
    "FIXED_INTERVAL_S",
    "MAX_CATCHUP_TICKS",
    "onnxruntime_available",
]
