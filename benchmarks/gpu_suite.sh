#!/usr/bin/env bash
# The GPU figures of the solver, sampler and scene issues, in one device call (results
# under $1, default benchmarks/results). Expects jaxsafe importable (PYTHONPATH) and
# mujoco, mujoco-mjx, jaxopt installed. Each step has its own time limit, so one slow step
# cannot starve the rest; expert_rates writes after each of its three runs.
set -u
out=${1:-benchmarks/results}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
timeout 150 python3 benchmarks/solver_vs_slsqp.py --settings paper --methods sqp sqp-euclid auglag \
  --dtypes float32 --batch-sizes 1 1024 8192 65536 --min-time 0.5 --out "$out/solver_vs_slsqp_gpu" \
  2>&1 | grep -v "warp\|SLSQP (" | tail -8
timeout 150 python3 benchmarks/sampler_throughput.py --batch-sizes 1 1024 8192 \
  --methods none trajectory trajectory_full --tag gpu --out "$out" 2>&1 | tail -12
timeout 80 python3 benchmarks/mjx_scene_throughput.py --batch-sizes 1 256 4096 \
  --out "$out/mjx_scene_throughput_gpu" 2>&1 | grep -v warp | tail -8
timeout 150 python3 benchmarks/expert_rates.py --slots 25 --out "$out/expert_rates_gpu" 2>&1 | grep -v warp | tail -40
ls -l "$out"
