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
#   shapes   The fused kernel's row tile and warps (1x1: rows one by one, one warp; 32x4)
#            at 8192 with the fallbacks; the fastest is SHAPE for the steps after it.
#   guide    The sampler at 8192 with guidance budgets of 8 and 12 iterations (SHAPE).
#   default  The sampler at batch 1 and 8192 (SHAPE).
#   fused_table  The solver table of the default method at 1 and 8192 (SHAPE), as time
#            allows.
#   fallbacks  The sampler at batch 1 and 8192 with and without the executed correction's
#            fallbacks (SHAPE), in that order: what the fallback pass costs a batch.
#   profile  sampler_profile.py at batch 1: each program's device work from a trace (the
#            fused kernel's share, the XLA kernels around it, the waits), with XLA's
#            default command buffers (no loops or branches in CUDA graphs, where the
#            kernels show in the trace); then its walls with the library's
#            (`jaxsafe.configure_gpu`: loops and branches in the graphs).
#   graphs   The sampler at batch 1 and 8192 with XLA's default command buffers, against
#            the default step's with `jaxsafe.configure_gpu`'s.
#   unroll   The sampler at batch 1 and 8192 for each of UNROLL_SHAPES (default 1x1x1x1
#            1x1x8x1 1x1x8x2: rows x warps x row trips x point trips per compiled trip).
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
SHAPE=${SHAPE:-}
shape_arg() { [ -n "$SHAPE" ] && echo "--fused-shape $SHAPE"; }
shapes() {
  timeout "$(cap 170)" python3 benchmarks/interior_kernels.py --kernels pallas \
    --fused-shapes 1x1 32x4 --fallbacks on --batch-sizes 8192 \
    --out "$out/interior_kernels_gpu_shapes" 2>&1 | grep "^|" | tail -3
  local rc=${PIPESTATUS[0]}
  SHAPE=$(python3 -c "import json; r = json.load(open('$out/interior_kernels_gpu_shapes.json'))['rows']; print(max(r, key=lambda x: x['chunks_per_s'])['fused_shape'])" 2>/dev/null)
  echo "fastest shape: ${SHAPE:-none measured}"
  return "$rc"
}
guide() {
  for g in 8 12; do
    timeout "$(cap 75)" python3 benchmarks/sampler_throughput.py --batch-sizes 8192 \
      --methods trajectory --fields mlp_4x512 --guide-iters $g $(shape_arg) \
      --tag gpu_guide${g}_fused --out "$out" 2>&1 | grep "^| mlp" | tail -2
  done
  return "${PIPESTATUS[0]}"
}
default() {
  timeout "$(cap 220)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
    --methods none trajectory --fields mlp_4x512 $(shape_arg) --tag gpu_fused \
    --out "$out" 2>&1 | grep "^| mlp" | tail -3
  return "${PIPESTATUS[0]}"
}
fused_table() {
  timeout "$(left)" python3 benchmarks/solver_vs_slsqp.py --methods auto --dtypes float32 \
    --settings paper --batch-sizes 1 8192 --instances 1000 --rounds 3 $(shape_arg) \
    --out "$out/solver_vs_slsqp_gpu_fused" 2>&1 | grep "^|" | tail -3
  return "${PIPESTATUS[0]}"
}
fallbacks() {
  for mode in on off; do
    local flag=""
    [ "$mode" = off ] && flag="--no-fallbacks"
    timeout "$(cap 160)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
      --methods trajectory --fields mlp_4x512 $flag $(shape_arg) \
      --tag gpu_fallbacks_$mode --out "$out" 2>&1 | grep "^| mlp" | tail -2
  done
  return "${PIPESTATUS[0]}"
}
# XLA's default command types: those of jaxsafe.configure_gpu less its loops and branches.
XLA_DEFAULT_GRAPHS="--xla_gpu_enable_command_buffer=-WHILE,-CONDITIONAL"
profile() {
  XLA_FLAGS="${XLA_FLAGS:-} $XLA_DEFAULT_GRAPHS" timeout "$(cap 200)" \
    python3 benchmarks/sampler_profile.py $(shape_arg) --tag gpu_1 \
    --out "$out" 2>&1 | grep "ms per call" | tail -3
  timeout "$(cap 200)" python3 benchmarks/sampler_profile.py $(shape_arg) \
    --tag gpu_1_graphs --programs trajectory trajectory_no_fallbacks --out "$out" 2>&1 \
    | grep "ms per call" | tail -2
  return "${PIPESTATUS[0]}"
}
graphs() {
  XLA_FLAGS="${XLA_FLAGS:-} $XLA_DEFAULT_GRAPHS" timeout "$(cap 170)" \
    python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 --methods trajectory \
    --fields mlp_4x512 $(shape_arg) --tag gpu_xla_default_graphs --out "$out" 2>&1 \
    | grep "^| mlp" | tail -2
  return "${PIPESTATUS[0]}"
}
unroll() {
  for s in ${UNROLL_SHAPES:-1x1x1x1 1x1x8x1 1x1x8x2}; do
    timeout "$(cap 140)" python3 benchmarks/sampler_throughput.py --batch-sizes 1 8192 \
      --methods trajectory --fields mlp_4x512 --fused-shape "$s" --tag "gpu_unroll_$s" \
      --out "$out" 2>&1 | grep "^| mlp\|compile" | tail -3
  done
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
