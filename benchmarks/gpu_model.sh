#!/usr/bin/env bash
# Issue 8's full-size measurements in one GPU call, most wanted first, each under its own time limit.
#
#   bash benchmarks/gpu_model.sh [budget_s]          # from the repo root; default budget 560 s
#
# A device call is capped at 600 s and machines are scarce, so one call should bring back as much as
# possible. Each step gets a `timeout` that fits what is left of the budget; a step that would not fit is
# skipped and listed. After every step its JSON is copied to $OUT (when set), so what ran comes back
# even if a later step is killed. Compiles share a persistent JAX cache (.jaxcache, ignored by git): a
# second run on the same warm machine skips them.
#
# Steps (results in benchmarks/results/<name>.json). Session 19: `sample_actions` at batch 1, unrolled, fused
# layout, under compiler settings the earlier calls did not try (the flow steps are bound by ~12 small
# kernels per expert layer, session 6's profile):
#   (sessions 17-18 timed the train steps: train_step_full_gpu_s17_*, _s18_ce 1.128 s, _s18_dense 1.157 s,
#   _s18_ce64 1.121 s on an H200. Retag the steps below before the next call.)
#   1. inference_gpu_s19: XLA's default flags, the baseline of the call                       (~110 s)
#   2. inference_gpu_s19_tga: `--xla_gpu_triton_gemm_any=true` (the autotuner may pick a Triton GEMM for
#      any matmul, the 50-row flow-step GEMMs included)                                        (~110 s)
#   3. inference_gpu_s19_cudnn: cuDNN fused attention (`--attn cudnn`)                         (~110 s)
#   4. inference_gpu_s19_cublas: `--xla_gpu_enable_triton_gemm=false` (cuBLAS for every matmul) (~110 s)
set -uo pipefail
cd "$(dirname "$0")/.."
budget=${1:-560}
start=$(date +%s)
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR="$PWD/.jaxcache"
skipped=()

step() {  # step NAME NEED_S CMD...: run CMD under the time that is left, if at least NEED_S is left
  local name=$1 need=$2
  shift 2
  local left=$((budget - ($(date +%s) - start)))
  if ((left < need)); then
    skipped+=("$name (needs ${need}s, ${left}s left)")
    return
  fi
  echo "== $name (limit ${left}s): $*"
  timeout "$left" "$@"
  echo "== $name: exit $?"
  if [ -n "${OUT:-}" ]; then cp benchmarks/results/"$name"*.json "$OUT"/ 2>/dev/null; fi
}

nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
I="python benchmarks/inference.py --unroll --batches 1 --skip-infer"
step inference_gpu_s19 110 $I --tag _s19
step inference_gpu_s19_tga 110 env XLA_FLAGS=--xla_gpu_triton_gemm_any=true $I --tag _s19_tga
step inference_gpu_s19_cudnn 110 $I --attn cudnn --tag _s19_cudnn
step inference_gpu_s19_cublas 110 env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $I --tag _s19_cublas
for s in "${skipped[@]}"; do echo "skipped: $s"; done
