#!/usr/bin/env bash
# The GPU figures the solver and benchmark issues still lack, in one device call of at most
# ~560 s (results under $1, default build/gpu): run from the repository root with jaxsafe
# importable (PYTHONPATH) and mujoco, mujoco-mjx, jaxopt, tqdm installed. Each step has its
# own time limit, so one slow step cannot starve the rest, and every script writes its
# results after each configuration. One process at a time: two processes on one card both
# preallocate most of its memory (docs/devlog.md).
#   1. The sampler at batch 1 (16 draws) and at 8192 with XLA's default command buffers
#      and with while loops and conditionals in them (CUDA graphs with conditional nodes:
#      an iteration's launches without the host in between); at 8192 with and without the
#      last correction's fallbacks.
#   2. trajectory_arm's program (MJX predictor with link capsules): how long it compiles
#      and one short pool, with whatever time is left.
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
graphs="graphs_while=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
timeout 190 python3 benchmarks/compile_and_run.py --parts sample --batch-sizes 1 \
  --settings default "$graphs" --timeout 90 --tag gpu_graphs_b1 --out "$out" 2>&1 | grep '^{' | cut -c1-300
timeout 170 python3 benchmarks/compile_and_run.py --parts sample sample_nopolish --batch-sizes 8192 \
  --settings default "$graphs" --timeout 80 --tag gpu_graphs_8192 --out "$out" 2>&1 | grep '^{' | cut -c1-300
left=$((540 - ($(date +%s) - t0)))
echo "left for trajectory_arm: $left s"
if [ "$left" -gt 60 ]; then
  timeout $((left - 15)) python3 benchmarks/safelibero_mjx.py --methods trajectory_arm \
    --scenarios goal_2_level_II --free-tasks none --episodes 2 --slots 2 --step-limit 40 \
    --no-progress --out-dir "$out/arm" --tag gpu_arm --note "GPU, benchmarks/gpu_suite.sh" \
    2>&1 | grep -v warp | tail -12
  echo "trajectory_arm exit ${PIPESTATUS[0]} (124: stopped at its limit) at $(($(date +%s) - t0)) s"
fi
ls -l "$out"
