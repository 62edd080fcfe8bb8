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
# Steps (results in benchmarks/results/<name>.json); the train steps are full FT at batch 32, remat "full",
# cuDNN attention, bf16 optimizer state and gradients (the fastest setting that fits 80 GB: session 16
# timed "mlp", "dots" and "none" with microbatches, none faster):
#   (session 17's first call, on an H200: train_step_full_gpu_s17_ce 1.163 s, _s17_dense 1.164 s,
#   inference_gpu_s17. That loss skipped empty chunks with a `lax.cond` inside the scan, whose backward
#   still added a zero table gradient per chunk; it now scans only the chunks that hold targets.
#   Session 18, H200, the steps below as they stand: _s18_ce 1.128 s, _s18_dense 1.157 s, _s18_ce64
#   1.121 s. Retag them before the next call.)
#   1. train_step_full_gpu_s18_ce: logits only at targets (`pi05.token_loss.CE_COMPACT`), with a profile
#      of 2 more steps                                                                          (~110 s)
#   2. train_step_full_gpu_s18_dense: every position in chunks of 32 per example (session 16's loss),
#      the baseline                                                                               (~80 s)
#   3. train_step_full_gpu_s18_ce64: logits only at targets, chunks of 64 rows per example       (~80 s)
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
step train_step_full_gpu_s18_ce 110 $T --profile 2 --tag _s18_ce
step train_step_full_gpu_s18_dense 80 $T --ce-every-position --ce-chunk 32 --tag _s18_dense
step train_step_full_gpu_s18_ce64 80 $T --ce-chunk 64 --tag _s18_ce64
for s in "${skipped[@]}"; do echo "skipped: $s"; done
