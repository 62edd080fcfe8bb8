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
# Steps (results in benchmarks/results/<name>.json). Next call (session 25, second): the five-kernel
# expert layer (`pi05.nn.flow_layer`, `flow_impl="fused"`) in the flow step and in `sample_actions`:
#   (session 25, first call: flow_kernels_gpu_s25, inference_gpu_s25{,_pallas}, H200: the split-K GEMMs,
#   the one-kernel attention (slower than XLA's: 24.7 against 19.7 us a layer); session 24:
#   flow_kernels_gpu_s24b, profile_gpu_s24*, inference_gpu_s24{d,e}_*. Retag the steps before a call.)
#   1. flow_kernels_gpu_s25b: one 18-layer flow step, XLA against the fused layer in its tilings (~90 s)
#   2. inference_gpu_s25b_fused: sample_actions b1 with flow_impl="fused" at step 1's best tiling (~200 s)
#   3. inference_gpu_s25b: the same with XLA's flow steps, same card                            (~200 s)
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
step flow_kernels_gpu_s25b 80 python benchmarks/flow_kernels.py --step-only --tag _s25b
best=$(python -c "import json; print(json.load(open('benchmarks/results/flow_kernels_gpu_s25b.json'))['fused']['best'])" \
  2>/dev/null || echo default)
echo "fused tiling: $best"
step inference_gpu_s25b_fused 200 python benchmarks/inference.py --unroll --batches 1 --skip-infer --flow fused \
  --flow-tiles "$best" --tag _s25b_fused
step inference_gpu_s25b 200 python benchmarks/inference.py --unroll --batches 1 --skip-infer --tag _s25b
for s in "${skipped[@]}"; do echo "skipped: $s"; done
