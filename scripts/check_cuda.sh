#!/usr/bin/env bash
# Builds slotscope-core with its `cuda` feature (candle's CUDA device and kernels) on a machine
# without a CUDA toolkit: nvcc, its headers and libnvvm come from NVIDIA's PyPI wheels (CUDA
# 13.4, the newest cudarc 0.19 knows), unpacked once into $SLOTSCOPE_CUDA (default
# ~/.cache/slotscope/cuda-13.4); a separate target dir keeps the CPU build untouched.
#
# This proves the CUDA code compiles: core and candle with every kernel (PTX for sm_90) built,
# the app type-checked. Linking a binary needs the NVIDIA driver's libcuda.so as well; on a GPU
# machine with a toolkit, build with `cargo build --features cuda` directly.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/env.sh"
CUDA="${SLOTSCOPE_CUDA:-$HOME/.cache/slotscope/cuda-13.4}"
V=13.4.92
if [ ! -x "$CUDA/root/bin/nvcc" ]; then
  mkdir -p "$CUDA/wheels"
  "$SLOTSCOPE_VENV/bin/pip" download -q --no-deps -d "$CUDA/wheels" \
    "nvidia-cuda-nvcc==$V" "nvidia-cuda-crt==$V" "nvidia-cuda-runtime==$V" "nvidia-nvvm==$V" \
    "nvidia-cuda-cccl==13.3.5.0.6"
  for w in "$CUDA"/wheels/*.whl; do "$SLOTSCOPE_VENV/bin/python" -m zipfile -e "$w" "$CUDA/unpacked"; done
  chmod +x "$CUDA"/unpacked/nvidia/cu13/bin/* "$CUDA"/unpacked/nvidia/cu13/nvvm/bin/*
  ln -sfn "$CUDA/unpacked/nvidia/cu13" "$CUDA/root"
fi
R="$CUDA/root"
export PATH="$R/bin:$R/nvvm/bin:$PATH" CUDA_HOME="$R" CUDA_ROOT="$R" CUDA_PATH="$R"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}" NVCC_APPEND_FLAGS="-I$R/include/cccl"
export CARGO_TARGET_DIR="${SLOTSCOPE_CUDA_TARGET:-$HOME/.cache/slotscope/target-cuda}"
nvcc --version | tail -1
cd "$ROOT"
cargo build -p slotscope-core --features cuda "$@"
echo "check_cuda: slotscope-core built with --features cuda (kernels for sm_$CUDA_COMPUTE_CAP)"
cargo check -p slotscope --features cuda --bins "$@"
echo "check_cuda: the slotscope binary type-checks with --features cuda (linking needs libcuda.so)"
