#!/usr/bin/env bash
# The GPU figures the solver and benchmark issues still lack, in one device call of at most
# ~560 s (results under $1, default build/gpu): run from the repository root with jaxsafe
# importable (PYTHONPATH) and mujoco, mujoco-mjx, jaxopt, tqdm installed. Each step has its
# own time limit, so one slow step cannot starve the rest, and every script writes its
# results after each configuration. One process at a time: two processes on one card both
# preallocate most of its memory (docs/devlog.md).
#   1. The sampler's compile and run time at batch 1 (16 draws) and at 8192.
#   2. With the time left, batch 1 with while loops and conditionals in XLA's command
#      buffers (CUDA graphs with conditional nodes: an iteration's launches without the
#      host in between).
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
graphs="graphs_while=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
timeout 210 python3 benchmarks/compile_and_run.py --parts sample --batch-sizes 1 \
  --timeout 200 --tag gpu_sample_b1 --out "$out" 2>&1 | grep '^{' | cut -c1-400
timeout 210 python3 benchmarks/compile_and_run.py --parts sample --batch-sizes 8192 \
  --timeout 200 --tag gpu_sample_8192 --out "$out" 2>&1 | grep '^{' | cut -c1-400
left=$((540 - ($(date +%s) - t0)))
echo "left for command buffers with loops at batch 1: $left s"
if [ "$left" -gt 60 ]; then
  timeout $((left - 5)) python3 benchmarks/compile_and_run.py --parts sample --batch-sizes 1 \
    --settings "$graphs" --timeout $((left - 15)) --tag gpu_graphs_b1 --out "$out" 2>&1 \
    | grep '^{' | cut -c1-400
fi
ls -l "$out"
