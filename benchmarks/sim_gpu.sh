#!/usr/bin/env bash
# The GPU part of benchmarks/sim.py on a bare machine (jax[cuda], equinox, optax, numpy; no network).
#
#   bash benchmarks/sim_gpu.sh [extra args for benchmarks/sim.py]     # from the repo root
#
# Needs two ignored folders next to the checkout (device carry: [".whl", ".simdata"]; see
# benchmarks/device_sim_env.sh, which installs MuJoCo from them), then runs the GPU part; results land
# in benchmarks/results/sim_gpu.json (rewritten after every measurement) and are copied to $OUT.
set -euo pipefail
cd "$(dirname "$0")/.."
. benchmarks/device_sim_env.sh
"$PY" -c "import jax; print('jax', jax.__version__, jax.devices())"
status=0
"$PY" benchmarks/sim.py --part gpu "$@" || status=$?
if [ -n "${OUT:-}" ]; then
  mkdir -p "$OUT" && cp benchmarks/results/sim_gpu*.json "$OUT"/ 2>/dev/null || true
fi
exit $status
