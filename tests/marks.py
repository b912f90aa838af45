"""Skip marks shared by test files (the CI guard of tests/conftest.py checks their reasons)."""

from __future__ import annotations

import pytest

from sonnet_jax.ops import native, onednn

needs_onednn = pytest.mark.skipif(
    not native.available(), reason=f"oneDNN conv unavailable: {native.unavailable_reason()}"
)
# bf16 convs run only where the CPU has it natively (elsewhere conv2d refuses them, as tested in test_onednn)
_BF16, _BF16_WHY = onednn.native_bf16()
needs_native_bf16 = pytest.mark.skipif(
    not (native.available() and _BF16), reason=f"bf16 needs oneDNN and a CPU with native bf16 ({_BF16_WHY})"
)
# the native Winograd kernels: a CPU without AVX2 + FMA may skip; a missing library build (the reason then
# names oneDNN's extension) fails CI
_WINO_OK, _WINO_WHY = onednn.winograd_native_support()
needs_native_winograd = pytest.mark.skipif(not _WINO_OK, reason=f"native Winograd conv unavailable: {_WINO_WHY}")
