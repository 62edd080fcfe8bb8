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
# Steps (results in benchmarks/results/<name>.json). Next call (session 25): the flow step with the
# one-kernel attention (pi05.nn.pallas_attention, not yet run on a GPU) and the split-K GEMMs:
#   (session 24: flow_kernels_gpu_s24b, profile_gpu_s24{,b,c_*,d_*}, inference_gpu_s24{d,e}_*, H200: the
#   host's dispatch, the patch convolution's gap, command-buffer flags, split-K GEMMs; session 21:
#   inference_gpu_s21, profile_gpu_s21. Retag the steps below before the next call.)
#   1. flow_kernels_gpu_s25: the four expert GEMM shapes x 18 layers, XLA vs the kernel's config sweep,
#      the attention of 18 layers, XLA vs 6 tilings of the one-kernel attention, and one 18-layer flow
#      step with XLA, the kernel's GEMMs and the one-kernel attention                             (~170 s)
#   2. inference_gpu_s25{,_pallas}: sample_actions b1 with XLA's attention and with attn_impl="pallas",
#      one after the other on the same card                                                      (~2 x 200 s)
#   3. profile_gpu_s25: sample_actions and prefill, kernels by kind, the device timeline's gaps  (~200 s)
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
step flow_kernels_gpu_s25 150 python benchmarks/flow_kernels.py --tag _s25
step inference_gpu_s25 200 python benchmarks/inference.py --unroll --batches 1 --skip-infer --tag _s25
step inference_gpu_s25_pallas 200 python benchmarks/inference.py --unroll --batches 1 --skip-infer \
  --attn pallas --tag _s25_pallas
step profile_gpu_s25 200 python benchmarks/profile.py --fns sample_actions,prefill --calls 5 --tag _s25
for s in "${skipped[@]}"; do echo "skipped: $s"; done
