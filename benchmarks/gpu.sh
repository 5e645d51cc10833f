#!/usr/bin/env bash
# The batched loop at GPU batch sizes: `hvs bench` at 4096 and 16384 rollouts (physics and loop),
# one summary per batch under ${OUT:-runs/bench_gpu}/batch_N/summary.json. Runs unchanged on a
# GPU machine (JAX picks the GPU backend); without a GPU it runs once at 1024 rollouts, what
# 2 CPU cores afford. The old-step comparison is skipped above 1024 (it doubles the run).
#
#   bash benchmarks/gpu.sh            # or: OUT=/some/dir bash benchmarks/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-runs/bench_gpu}"
backend="$(python -c 'import hvs_jax, jax; print(jax.default_backend())' 2>/dev/null | tail -n 1)"
if [[ "$backend" == "gpu" || "$backend" == "cuda" ]]; then
  batches=(4096 16384)
else
  batches=(1024)
fi
echo "jax backend: $backend; batches: ${batches[*]}"
for n in "${batches[@]}"; do
  extra=()
  if (( n > 1024 )); then extra+=(--no-old); fi
  python -m hvs_jax.cli bench --out "$out/batch_$n" --batch "$n" --loop-batch "$n" "${extra[@]}"
done
