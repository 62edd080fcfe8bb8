#!/usr/bin/env bash
# The main job's GPU preset on a bare lent machine (jax[cuda], equinox, optax, tokenizers, ... but no
# MuJoCo; no network), resumable across calls on the same warm machine.
#
#   bash scripts/main_job_gpu.sh LIMIT_S [pi05 run args...]     # from the repo root
#   e.g. bash scripts/main_job_gpu.sh 560 --preset small --out runs/small --compare pi0
#
# Needs two ignored folders next to the checkout (device carry: [".whl", ".simdata"]), as
# benchmarks/sim_gpu.sh: .whl/ (mujoco, mujoco-core, mujoco-mjx, glfw, pyopengl, trimesh, etils) and
# .simdata/ (`python scripts/pack_sim_assets.py`). The run stops itself after LIMIT_S seconds (a device
# call is capped at 600 s); its stages are resumable and runs/ is ignored by git, so the next call on the
# same warm machine goes on from the last finished stage or training checkpoint. Whatever the run has
# written that is small (report, results, timings, figures, eval JSON, loss logs) is copied to $OUT
# after every call, finished or not, with the log.
set -uo pipefail
cd "$(dirname "$0")/.."
limit=${1:?usage: main_job_gpu.sh LIMIT_S [pi05 run args...]}
shift
for d in .whl .simdata/robots; do
  [ -d "$d" ] || { echo "missing $d (carry .whl and .simdata; run scripts/pack_sim_assets.py)" >&2; exit 2; }
done
PY=${PYTHON:-$(command -v python || command -v python3)}
if ! "$PY" -c "import mujoco" 2>/dev/null; then
  "$PY" -m pip install -q --no-index --no-deps --find-links .whl \
    mujoco mujoco-core mujoco-mjx glfw pyopengl trimesh etils
fi
export PI05_ROBOT_DATA="$PWD/.simdata" PYTHONUNBUFFERED=1
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
export JAX_COMPILATION_CACHE_DIR="$PWD/.jaxcache"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
if ! "$PY" -c "import mujoco" 2>/dev/null; then
  echo "mujoco does not import with MUJOCO_GL=$MUJOCO_GL; using MUJOCO_GL=disable" >&2
  export MUJOCO_GL=disable
fi
export XLA_PYTHON_CLIENT_PREALLOCATE="${XLA_PYTHON_CLIENT_PREALLOCATE:-false}"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
out_dir=runs/small
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  [ "${args[$i]}" = "--out" ] && out_dir=${args[$((i + 1))]}
done
mkdir -p "$out_dir"
status=0
timeout "$limit" "$PY" -m recipes.experiment "$@" 2>&1 | tee -a "$out_dir/gpu_log.txt" || status=$?
echo "== main job exit $status (124: stopped at ${limit}s; call again to resume)"
if [ -n "${OUT:-}" ]; then
  (cd "$out_dir" && find . -maxdepth 4 -path ./data -prune -o \( -name '*.json' -o -name '*.md' -o -name '*.png' -o -name '*.gif' \
    -o -name '*.txt' -o -name '*.csv' \) -size -4M -print0 | xargs -0 -r cp --parents -t "$OUT")
fi
exit $status
