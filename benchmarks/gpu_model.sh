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
# Steps (results in benchmarks/results/<name>.json):
#   1. train_step_full_gpu_s14: full FT b32, cuDNN, bf16 optimizer state, remat full, and a
#      profile of 2 more steps (device time by kernel kind)                              (~130 s)
#   2. inference_gpu_s14: sample_actions b1, unrolled, fused layout, XLA's default flags   (~200 s cold)
#   3. inference_gpu_s14_nocb: the same with XLA's command buffers (CUDA graphs) off, to see what
#      they do for a call of ~4 000 small kernels                                         (~200 s cold)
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
step train_step_full_gpu_s14 130 python benchmarks/train_step.py --steps 5 --no-ema --attn cudnn \
  --mu-bf16 --nu-bf16 --bf16-grads --profile 2 --tag _s14
step inference_gpu_s14 180 python benchmarks/inference.py --unroll --batches 1 --skip-infer --tag _s14
XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_command_buffer=" \
  step inference_gpu_s14_nocb 180 python benchmarks/inference.py --unroll --batches 1 --skip-infer --tag _s14_nocb
for s in "${skipped[@]}"; do echo "skipped: $s"; done
