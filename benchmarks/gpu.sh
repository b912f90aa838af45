#!/usr/bin/env bash
# Paper-size Triplet-SoNNET LOSO epoch, all 30 folds batched, on one NVIDIA GPU (under 8 minutes).
#
#   bash benchmarks/gpu.sh                      # tf32 epoch, then bf16 epoch + agreement check
#   bash benchmarks/gpu.sh --precision bf16     # one precision (fp32 | tf32 | bf16)
#   bash benchmarks/gpu.sh --steps 20           # fewer steps per fold epoch (default 55, HHCD's)
#
# Creates (once) a virtualenv with jax[cuda12] and this project ($SONNET_JAX_GPU_VENV, default
# .venv-gpu), then runs `python -m benchmarks gpu` (benchmarks/bench_gpu.py), which prints
# fold-windows/s and the fraction of the GPU's dense peak and writes benchmarks/gpu_report.json.
# Nothing else in sonnet-jax needs a GPU; without one this script stops with exit status 2.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v nvidia-smi >/dev/null 2>&1; then
  echo "gpu.sh: nvidia-smi not found: this benchmark needs a machine with one NVIDIA GPU (nothing else needs one)." >&2
  exit 2
fi
if ! nvidia-smi -L >/dev/null 2>&1; then
  echo "gpu.sh: nvidia-smi finds no usable GPU:" >&2
  nvidia-smi -L >&2 || true
  exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

VENV="${SONNET_JAX_GPU_VENV:-.venv-gpu}"
PY="$VENV/bin/python"
if [ ! -x "$PY" ]; then
  echo "[gpu.sh] creating $VENV"
  python3 -m venv "$VENV"
fi
if ! "$PY" -c "import jax, sys; sys.exit(0 if jax.default_backend() == 'gpu' else 1)" >/dev/null 2>&1; then
  echo "[gpu.sh] installing jax[cuda12] and sonnet-jax into $VENV"
  "$PY" -m pip install -q --upgrade pip
  "$PY" -m pip install -q -e . "jax[cuda12]"
fi
if ! "$PY" -c "import jax, sys; sys.exit(0 if jax.default_backend() == 'gpu' else 1)"; then
  echo "gpu.sh: JAX in $VENV does not see the GPU (check the driver: CUDA 12 needs driver >= 525)." >&2
  "$PY" -c "import jax; print(jax.devices())" >&2 || true
  exit 2
fi
# let XLA use most of the GPU memory; the chunk size is chosen from XLA's own memory analysis
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
export TF_CPP_MIN_LOG_LEVEL="${TF_CPP_MIN_LOG_LEVEL:-2}"
# hard stop well inside 8 minutes; the script itself stops timing chunks at --deadline-s (400 s)
exec timeout "${GPU_BENCH_TIMEOUT_S:-460}" "$PY" -m benchmarks gpu "$@"
