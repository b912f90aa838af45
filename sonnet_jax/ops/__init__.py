"""Convolution machinery: the public conv2d and its "auto" choice (conv), the native library (native)
and its FFI ops (onednn), this machine's calibrations (calibration, tuning), run records (record).

The names of the formulations and precisions are here, without JAX, for the config's validation
(sonnet_jax.config.ExecConfig), which the JAX-free runtime imports.
"""

IMPLS = ("lax", "im2col", "onednn", "winograd_native")  # ops/conv.py's formulations
PRECISIONS = ("float32", "bfloat16")
