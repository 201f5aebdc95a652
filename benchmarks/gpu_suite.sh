#!/usr/bin/env bash
# The GPU figures of the solver issue, in one device call of at most ~570 s (results under
# $1, default benchmarks/results; sampler_convergence.py writes to benchmarks/results):
# the sampler's throughput at batch 8192 and 1 with the default solver, the solver table
# against SLSQP, and the post-hoc method's convergence (trajectory's is in
# sampler_convergence_gpu). Expects jaxsafe importable (PYTHONPATH)
# and mujoco, mujoco-mjx, jaxopt, tqdm installed. Each step has its own time limit, so one
# slow step cannot starve the rest; sampler_throughput.py writes after every configuration.
# On one H100 (jax 0.11.2) sampler_convergence took 166 s for trajectory's 4,096 draws.
set -u
out=${1:-benchmarks/results}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
timeout 240 python3 benchmarks/sampler_throughput.py --batch-sizes 8192 1 --methods none trajectory \
  --fields mlp_4x512 analytic --tag gpu --out "$out" 2>&1 | grep -v "warp\|it/s\]" | tail -12
timeout 150 python3 benchmarks/solver_vs_slsqp.py --settings paper --methods auto --dtypes float32 \
  --batch-sizes 1 1024 8192 --min-time 0.5 --out "$out/solver_vs_slsqp_gpu_auto" \
  2>&1 | grep -v "warp\|SLSQP (" | tail -8
timeout 170 python3 benchmarks/sampler_convergence.py --methods posthoc_trajectory --no-extras \
  --tag gpu_posthoc 2>&1 | grep -v warp | tail -4
ls -l "$out"
