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
# Steps (results in benchmarks/results/<name>.json). Session 27 ran the queue below: call 1 (H200) the PDL
# A/B (inference_gpu_s27{_pdl,_unstack,_unstack_pdl}), call 2 (H100) step 1 (inference_gpu_s27_draft);
# earlier: session 26's inference_gpu_s26*, flow_parts_gpu_s26; session 25's flow_kernels_gpu_s25*,
# inference_gpu_s25*. Retag before a call, or its results overwrite these.
#   1. inference_gpu_s27_draft: hierarchical `infer` b1, plain, with the right draft of its subtask
#      (greedy speculative decoding: one backbone pass for the 12 tokens) and with a wrong one; staged
#      (5 flow spans) plain and with the right draft; layers straight-line, flow steps in a loop     (~200 s)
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
step inference_gpu_s27_draft 200 python benchmarks/inference.py --unstack --batches 1 --draft --staged-infer 5 \
  --tag _s27_draft
for s in "${skipped[@]}"; do echo "skipped: $s"; done
