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
# Steps (results in benchmarks/results/<name>.json), all full FT at batch 32 with cuDNN attention and bf16
# optimizer state and gradients (session 14's setting), varying how the backward pass gets its activations:
#   1. train_step_full_gpu_s15_full: remat "full" (replay every layer), the baseline of this call  (~80 s)
#   2. train_step_full_gpu_s15_mlp_mb2: remat "mlp" (the GeGLU's gate and up saved) over 2
#      microbatches of 16 (`TrainConfig.microbatches`), and a profile of 2 more steps             (~120 s)
#   3. train_step_full_gpu_s15_none_mb4: no remat, 4 microbatches of 8                            (~100 s)
#   4. train_step_full_gpu_s15_dots_mb2: remat "dots", 2 microbatches                            (~100 s)
#   5. inference_gpu_s15_graph1: sample_actions b1 with --xla_gpu_graph_min_graph_size=1        (~200 s cold)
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
T="python benchmarks/train_step.py --steps 5 --no-ema --attn cudnn --mu-bf16 --nu-bf16 --bf16-grads"
step train_step_full_gpu_s15_full 80 $T --tag _s15_full
step train_step_full_gpu_s15_mlp_mb2 110 $T --remat mlp --microbatches 2 --profile 2 --tag _s15_mlp_mb2
step train_step_full_gpu_s15_none_mb4 90 $T --remat none --microbatches 4 --tag _s15_none_mb4
step train_step_full_gpu_s15_dots_mb2 90 $T --remat dots --microbatches 2 --tag _s15_dots_mb2
XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_graph_min_graph_size=1" \
  step inference_gpu_s15_graph1 180 python benchmarks/inference.py --unroll --batches 1 --skip-infer --tag _s15_graph1
for s in "${skipped[@]}"; do echo "skipped: $s"; done
