"""Convolution machinery: the public conv2d and its "auto" choice, pure-XLA formulations, oneDNN FFI.

The names of the formulations and precisions are here, without JAX, for the config's validation
(sonnet_jax.config.ExecConfig), which the JAX-free runtime imports.
"""

IMPLS = ("lax", "lax_loop", "lax_dw", "im2col", "onednn", "winograd", "winograd_native")  # ops/conv.py's formulations
PRECISIONS = ("float32", "bfloat16")
