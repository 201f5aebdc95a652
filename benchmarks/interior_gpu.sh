#!/usr/bin/env bash
# The interior point's fused Pallas kernel on one GPU, in one device call of at most
# LIMIT seconds (default 500; results under $1, default build/gpu): run from the repository
# root with jaxsafe importable (PYTHONPATH). Each step has its own time limit and writes its
# results as soon as it has them; one process at a time (each preallocates most of the
# card's memory). STEPS picks and orders them (default "sampler table full"):
#   sampler  The sampler's throughput with the 4 x 512 MLP field at batch 1 and 8192
#            (unguided, and `trajectory` at its default guidance budget), fused kernel.
#   table    The solver benchmark's GPU table (paper setting, float32) for the fused kernel:
#            quality against SLSQP, chunks per second at 1, 1024 and 8192.
#   full     The sampler's `trajectory_full` rows (every step at the full budget).
#   kernels  Both kernels in one solver table at batch 8192: their answers side by side.
#   scaling  interior_kernels.py: each kernel's time per batch and per iteration by batch
#            size, fallbacks off, then the fused kernel with them at 8192.
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
left() { echo $((${LIMIT:-500} - ($(date +%s) - t0))); }
cap() { local b; b=$(left); [ "$b" -gt "$1" ] && b=$1; echo "$b"; }
sampler() {
  timeout "$(cap 230)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
    --methods none trajectory --fields mlp_4x512 --interior-kernel pallas --tag gpu_pallas \
    --out "$out" 2>&1 | grep -v "^\s*$" | tail -8
  return "${PIPESTATUS[0]}"
}
table() {
  timeout "$(cap 300)" python3 benchmarks/solver_vs_slsqp.py --methods interior-pallas \
    --dtypes float32 --settings paper --batch-sizes 1 1024 8192 --instances 1000 \
    --out "$out/solver_vs_slsqp_gpu_pallas" 2>&1 | grep "^|" | tail -6
  return "${PIPESTATUS[0]}"
}
full() {
  timeout "$(cap 400)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
    --methods trajectory_full --fields mlp_4x512 --interior-kernel pallas \
    --tag gpu_pallas_full --out "$out" 2>&1 | grep -v "^\s*$" | tail -5
  return "${PIPESTATUS[0]}"
}
kernels() {
  timeout "$(cap 300)" python3 benchmarks/solver_vs_slsqp.py \
    --methods interior-pallas interior-xla --dtypes float32 --settings paper \
    --batch-sizes 8192 --instances 1000 --rounds 3 \
    --out "$out/solver_vs_slsqp_gpu_kernels" 2>&1 | grep "^|" | tail -6
  return "${PIPESTATUS[0]}"
}
scaling() {
  timeout "$(cap 200)" python3 benchmarks/interior_kernels.py --kernels pallas \
    --fallbacks off --batch-sizes 256 2048 8192 --out "$out/interior_kernels_gpu" \
    2>&1 | grep "^|" | tail -4
  timeout "$(cap 150)" python3 benchmarks/interior_kernels.py --kernels pallas xla \
    --fallbacks on --batch-sizes 8192 --out "$out/interior_kernels_gpu_fallbacks" \
    2>&1 | grep "^|" | tail -3
  return "${PIPESTATUS[0]}"
}
for step in ${STEPS:-sampler table full}; do
  if [ "$(left)" -lt 60 ]; then
    echo "$step skipped: $(left) s left"
    continue
  fi
  "$step"
  echo "$step exit $? at $(($(date +%s) - t0)) s"
done
ls -l "$out"
