#!/usr/bin/env bash
# The interior point's fused Pallas kernel on one GPU, in one device call of at most
# LIMIT seconds (default 500; results under $1, default build/gpu): run from the repository
# root with jaxsafe importable (PYTHONPATH). Each step has its own time limit and writes its
# results as soon as it has them; one process at a time (each preallocates most of the
# card's memory). In order of what the figures are for:
#   1. The sampler's throughput with the 4 x 512 MLP field at batch 1 and 8192 (unguided,
#      and `trajectory` at its default guidance budget), fused kernel.
#   2. The solver benchmark's GPU table (paper setting, float32) for the fused kernel
#      without fallbacks: quality against SLSQP, chunks per second at 1, 1024 and 8192.
#   3. The sampler's `trajectory_full` rows (every step at the full budget), as time allows.
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
left() { echo $((${LIMIT:-500} - ($(date +%s) - t0))); }
cap() { local b; b=$(left); [ "$b" -gt "$1" ] && b=$1; echo "$b"; }
timeout "$(cap 230)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
  --methods none trajectory --fields mlp_4x512 --interior-kernel pallas --tag gpu_pallas \
  --out "$out" 2>&1 | grep -v "^\s*$" | tail -8
echo "sampler exit ${PIPESTATUS[0]} at $(($(date +%s) - t0)) s"
timeout "$(cap 300)" python3 benchmarks/solver_vs_slsqp.py --methods interior-pallas \
  --dtypes float32 --settings paper --batch-sizes 1 1024 8192 --instances 1000 \
  --out "$out/solver_vs_slsqp_gpu_pallas" 2>&1 | grep "^|" | tail -6
echo "solver table exit ${PIPESTATUS[0]} at $(($(date +%s) - t0)) s"
if [ "$(left)" -gt 60 ]; then
  timeout "$(left)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
    --methods trajectory_full --fields mlp_4x512 --interior-kernel pallas \
    --tag gpu_pallas_full --out "$out" 2>&1 | grep -v "^\s*$" | tail -5
  echo "sampler full exit ${PIPESTATUS[0]} at $(($(date +%s) - t0)) s"
fi
ls -l "$out"
