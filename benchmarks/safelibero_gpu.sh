#!/usr/bin/env bash
# SafeLIBERO-MJX on one GPU, one step per device call (each well under the 600 s a call
# may run). Run from the repository root on the device machine:
#
#   bash benchmarks/safelibero_gpu.sh STEP [LIMIT_S]
#
# STEP is smoke, a method (none, aegis, posthoc_trajectory, trajectory, trajectory_arm),
# none_e5 or trajectory_e5 (the second execute count, openpi's LIBERO setting 5), or
# status (print what the results file has). A method step runs that method's 32
# scenarios (and for none/trajectory the 16 obstacle-free tasks) x 50 episodes, one pool
# per suite (`--group suite`: the results are written after each suite, so a step that
# runs out of time keeps its finished suites), with `--resume`: cells the results file
# already has are skipped, so calling a step again continues it. LIMIT_S (default 420)
# bounds the benchmark itself; the wheels' install has its own 120 s. Environment:
# GROUP=scenario runs one pool per cell (written per cell); SCENARIOS (a glob list,
# default all) restricts the cells; GUIDE_ITERS sets `--guide-iters` (default auto);
# PROGRESS=1 shows the progress bar (each segment round's seconds) in $OUT/progress.log;
# BLOCK sets `--block` (worlds per compiled call; default the pool's 256).
#
# The results are written to build/safelibero/ (ignored, so a warm machine keeps it between
# calls); a call that finds none there starts from $START (default the committed GPU
# results, benchmarks/results/safelibero_mjx_gpu_50.json), so that a fresh machine resumes
# where the last one stopped. Each call tars them into $OUT/safelibero_<STEP>.tar.gz:
# extract it here and commit its JSON, table and figure as safelibero_mjx_gpu_50.*.
# Needs: Python 3.12 with jax; mujoco, mujoco-mjx, jaxopt, tqdm as wheels in .whl/.
set -u
step=${1:?usage: safelibero_gpu.sh STEP [LIMIT_S]}
limit=${2:-420}
slots=${SLOTS:-25}
group=${GROUP:-suite}
scenarios=${SCENARIOS:-*}
guide=${GUIDE_ITERS:-auto}
block=()
[ -n "${BLOCK:-}" ] && block=(--block "$BLOCK")
progress=--no-progress
[ "${PROGRESS:-0}" = 1 ] && progress=
out=${OUT:-/tmp/out}
res=build/safelibero
mkdir -p "$out" "$res"
start=${START:-benchmarks/results/safelibero_mjx_gpu_50.json}
if [ ! -f "$res/safelibero_mjx.json" ] && [ -f "$start" ]; then
  cp "$start" "$res/safelibero_mjx.json"
fi
export PYTHONUNBUFFERED=1
nvidia-smi -L || true
export PYTHONPATH=/tmp/site:$PWD
if ! python3 -c "import mujoco.mjx, jaxopt, tqdm" 2>/dev/null; then
  timeout 120 python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl 2>&1 | tail -3
fi
# A method's pools (its suites) share one program in the process; the persistent cache
# keeps it for the next call on a warm machine.
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
run() {  # run METHOD EXECUTE [extra options]
  local m=$1 e=$2
  shift 2
  timeout "$limit" python3 benchmarks/safelibero_mjx.py --methods "$m" --execute "$e" \
    --episodes 50 --slots "$slots" --group "$group" --scenarios "$scenarios" --guide-iters "$guide" --resume $progress "${block[@]}" --out-dir "$res" \
    --note "GPU, benchmarks/safelibero_gpu.sh $step" "$@" 2>&1 | grep --line-buffered -v "warp" | tee "$out/progress.log" | tail -20
  echo "exit status ${PIPESTATUS[0]} (124: stopped at ${limit} s; call the step again)"
}
case "$step" in
  smoke)
    timeout "$limit" python3 benchmarks/safelibero_mjx.py --smoke --slots 2 --no-progress \
      --out-dir "$res" \
      2>&1 | grep -v warp | tail -40
    files=(safelibero_mjx_smoke.json safelibero_mjx_smoke.md safelibero_mjx_smoke.png)
    ;;
  none | aegis | posthoc_trajectory | trajectory | trajectory_arm)
    run "$step" 8
    files=(safelibero_mjx.json safelibero_mjx.md safelibero_mjx.png)
    ;;
  none_e5 | trajectory_e5)
    run "${step%_e5}" 5
    files=(safelibero_mjx.json safelibero_mjx.md safelibero_mjx.png)
    ;;
  status)
    files=(safelibero_mjx.json safelibero_mjx.md safelibero_mjx.png)
    ;;
  *)
    echo "unknown step $step" >&2
    exit 2
    ;;
esac
python3 - <<'PY'
import json, pathlib
p = pathlib.Path("build/safelibero/safelibero_mjx.json")
if p.exists():
    d = json.loads(p.read_text())
    cells = {}
    for r in d["rows"]:
        k = (r["method"], r["execute"])
        cells[k] = cells.get(k, 0) + 1
    print("cells done (method, execute):", cells, "of 32 (+16 obstacle-free for none/trajectory)")
    for k, t in d.get("timings", {}).items():
        print(f"  {k}: {t['seconds']:.0f} s, {t['episodes']} episodes")
PY
present=()
for f in "${files[@]}"; do [ -f "$res/$f" ] && present+=("$f"); done
if [ ${#present[@]} -gt 0 ]; then
  tar -czf "$out/safelibero_${step}.tar.gz" -C "$res" "${present[@]}"
  ls -l "$out"
fi
