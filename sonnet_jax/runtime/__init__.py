"""The robot-side runtime: load a verified bundle and predict with numpy only (no JAX).

    from sonnet_jax.runtime import load_bundle, Predictor, StreamingPredictor
    bundle = load_bundle("bundle/", expected_spec=my_feature_layout)   # checksums, version, layout
    p = Predictor(bundle).predict_proba(target, left, right, bite)    # batched windows
    stream = StreamingPredictor(bundle)                               # every 3 s on the last 6 s
    for d in stream.push_frames(t, target_row, left_row, right_row): ...
    stream.push_bite(t_fed)

Importing this package never imports jax (tests/test_runtime_nojax.py checks it).
"""
from .bundle import (FORMAT, FORMAT_VERSION, Bundle, BundleError, SpecMismatchError, check_spec, load_bundle,
                     read_safetensors, write_safetensors)
from .clean import clean_frames
from .predictor import Predictor
from .stream import (FIXED_INTERVAL_S, AlwaysFeedPolicy, Decision, FixedIntervalPolicy, StreamingPredictor)

__all__ = ["FORMAT", "FORMAT_VERSION", "Bundle", "BundleError", "SpecMismatchError", "check_spec", "load_bundle",
           "read_safetensors", "write_safetensors", "clean_frames", "Predictor", "StreamingPredictor",
           "FixedIntervalPolicy", "AlwaysFeedPolicy", "Decision", "FIXED_INTERVAL_S"]
