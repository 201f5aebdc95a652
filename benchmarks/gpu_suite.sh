#!/usr/bin/env bash
# The GPU figures the benchmark issue still lacks, in one device call of at most ~560 s
# (results under $1, default build/gpu): run from the repository root with jaxsafe
# importable (PYTHONPATH) and mujoco, mujoco-mjx, jaxopt, tqdm installed. Each step has its
# own time limit, so one slow step cannot starve the rest, and every script writes its
# results as soon as it has them. One process at a time: two processes on one card both
# preallocate most of its memory (docs/devlog.md).
#   1. The MJX arm's correction by sequential linearisation at the pool's block width (256
#      chunks): the stages reached (lowered, compiled, first call), time per call, rounds.
#      At 16 chunks: 37 s to lower, 69 s to compile, 1.86 s a call (arm_correct_gpu).
#   2. trajectory_arm's episode pool on goal_2 level II with 4 distinct episodes (two
#      segments of 48 steps on the 256-world block), with JAX's compile log: the segment's
#      compile against its run when the lanes differ (one episode's copies: 125 s and ~55 s).
set -u
out=${1:-build/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
t0=$(date +%s)
timeout 260 python3 benchmarks/arm_correct.py --methods linearized --batch 256 --repeats 2 \
  --timeout 250 --out "$out" --note "one H100; the pool's block width" 2>&1 \
  | grep '^[{|]' | cut -c1-600
left=$((545 - ($(date +%s) - t0)))
echo "left for trajectory_arm's pool: $left s"
if [ "$left" -gt 90 ]; then
  JAX_LOG_COMPILES=1 timeout "$left" python3 benchmarks/safelibero_mjx.py \
    --methods trajectory_arm --scenarios goal_2_level_II --free-tasks none --episodes 4 \
    --slots 4 --step-limit 96 --no-progress --out-dir "$out" --tag gpu_arm_probe4 \
    --note "one H100: the pool's compile against two segments of 4 distinct episodes" 2>&1 \
    | grep -E "Finished XLA compilation|Traceback|Error" \
    | awk '!/Finished XLA/ || $(NF-1) >= 1.0' | cut -c1-240 | tail -20
  echo "pool exit ${PIPESTATUS[0]} at $(($(date +%s) - t0)) s"
  python3 - "$out" <<'PY'
import json, pathlib, sys
for p in pathlib.Path(sys.argv[1]).glob("safelibero_mjx_gpu_arm_probe4.json"):
    print(json.dumps(json.loads(p.read_text())["timings"]))
PY
fi
ls -l "$out"
