#!/usr/bin/env bash
# The main job's GPU preset on a bare lent machine (jax[cuda], equinox, optax, tokenizers, ... but no
# MuJoCo; no network), resumable across calls on the same warm machine.
#
#   bash scripts/main_job_gpu.sh LIMIT_S [pi05 run args...]     # from the repo root
#   e.g. bash scripts/main_job_gpu.sh 560 --preset small --out runs/small --compare pi0
#
# Needs two ignored folders next to the checkout (device carry: [".whl", ".simdata"]; see
# benchmarks/device_sim_env.sh, which installs MuJoCo from them). The run stops itself after LIMIT_S
# seconds (a device call is capped at 600 s); its stages are resumable and runs/ is ignored by git, so
# the next call on the same warm machine goes on from the last finished stage or training checkpoint. Whatever the run has
# written that is small (report, results, timings, figures, eval JSON, loss logs) goes to $OUT after
# every call, finished or not, with the log: report.md, results.json, timings.json and the log as
# files, and everything in one run_files.tgz (a call brings back at most 8 files; session 23's lost
# its figures to that limit). Unpack it here with `tar xzf run_files.tgz -C DIR`.
set -uo pipefail
cd "$(dirname "$0")/.."
limit=${1:?usage: main_job_gpu.sh LIMIT_S [pi05 run args...]}
shift
. benchmarks/device_sim_env.sh
export JAX_COMPILATION_CACHE_DIR="$PWD/.jaxcache"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
out_dir=runs/small
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  [ "${args[$i]}" = "--out" ] && out_dir=${args[$((i + 1))]}
done
mkdir -p "$out_dir"
status=0
timeout "$limit" "$PY" -m recipes.experiment "$@" 2>&1 | tee -a "$out_dir/gpu_log.txt" || status=$?
if [ "$status" -eq 124 ]; then
  echo "== main job stopped at ${limit}s (exit 124): call again on the warm machine to resume"
else
  echo "== main job exit $status"
fi
if [ -n "${OUT:-}" ]; then
  (cd "$out_dir" && find . -maxdepth 4 -path ./data -prune -o \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' -o -name '*.png' -o -name '*.gif' \
    -o -name '*.txt' -o -name '*.csv' \) -size -4M -print0 | tar czf "$OUT/run_files.tgz" --null -T -)
  for f in report.md results.json timings.json gpu_log.txt; do
    [ -f "$out_dir/$f" ] && cp "$out_dir/$f" "$OUT/"
  done
fi
exit $status
