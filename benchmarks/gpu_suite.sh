#!/usr/bin/env bash
# The GPU figures the benchmark issue still lacks, in one device call of at most ~560 s
# (results under $1, default build/gpu): run from the repository root with jaxsafe
# importable (PYTHONPATH) and mujoco, mujoco-mjx, jaxopt, tqdm installed. Each step has its
# own time limit, so one slow step cannot starve the rest, and every script writes its
# results as soon as it has them. One process at a time: two processes on one card both
# preallocate most of its memory (docs/devlog.md).
#   1. The MJX arm's correction by sequential linearisation, 16 chunks: the stages reached
#      (lowered, compiled, first call) and the time per call, rounds.
#   2. trajectory_arm's episode pool on goal_2 level II (1 episode, one segment of 48
#      steps, the pool's block of 256 worlds on the GPU), with JAX's compile log: the
#      programs' compile times against the pool's wall time.
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
timeout 230 python3 benchmarks/arm_correct.py --methods linearized --batch 16 --repeats 3 \
  --timeout 220 --out "$out" --note "one H100" 2>&1 | grep '^[{|]' | cut -c1-600
left=$((545 - ($(date +%s) - t0)))
echo "left for trajectory_arm's pool: $left s"
if [ "$left" -gt 90 ]; then
  JAX_LOG_COMPILES=1 timeout "$left" python3 benchmarks/safelibero_mjx.py \
    --methods trajectory_arm --scenarios goal_2_level_II --free-tasks none --episodes 1 \
    --slots 1 --step-limit 48 --no-progress --out-dir "$out" --tag gpu_arm_probe \
    --note "one H100: the pool's compile against one segment of 48 steps" 2>&1 \
    | grep -E "Finished XLA compilation|Traceback|Error" \
    | awk '!/Finished XLA/ || $(NF-1) >= 1.0' | cut -c1-240 | tail -20
  echo "pool exit ${PIPESTATUS[0]} at $(($(date +%s) - t0)) s"
  python3 - "$out" <<'PY'
import json, pathlib, sys
for p in pathlib.Path(sys.argv[1]).glob("safelibero_mjx_gpu_arm_probe.json"):
    print(json.dumps(json.loads(p.read_text())["timings"]))
PY
fi
ls -l "$out"
