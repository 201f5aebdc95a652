"""XLA's CPU emitters: compile and run time of jaxsafe's programs with each (docs/cpu.md).

`jaxsafe.configure_cpu(classic_emitters=True)` adds `--xla_cpu_use_fusion_emitters=false`
(XLA's classic elemental emitters instead of its newer fusion emitters); the test suite
takes it, the library's default does not. This script is the measurement behind that
choice. Eight programs, each built, lowered, compiled and timed in a fresh
process per setting (no compilation cache), the two settings alternating round by round
so that the machine's drift over minutes falls on both alike:

  solver    jit(vmap(jaxsafe.correct)), the default method, on solver_vs_slsqp.py's 1,000
            paper instances tiled to batch 1,024 (float32)
  sampler   jit(vmap(jaxsafe.sample, method="trajectory")) of sampler_throughput.py's
            setting (analytic field, H = 10, d = 7, N = 10), batch 64; sampler_b1 and
            sampler_b1024 at batch 1 and 1,024, sampler_mlp with its 4 x 512 MLP field
  mjx_grad  jit(value_and_grad) of the CBF residuals of a 3-action chunk through the MJX
            arm rollout with link capsules (spatial_1_level_I), float32
  mjx_jacobian  jit(jacfwd) of that rollout over a 10-action chunk's 30 translation
            entries: the linearisation the dense solvers make of an arm predictor
  arm_correct   jit(jaxsafe.correct) of a 10-action chunk with that predictor (the
            augmented Lagrangian, `"auto"`'s method for it; without the fallbacks)

Per program and setting: tracing + lowering, XLA compile, and the fastest and median call
(after one warm-up; at least 10 calls and 2 s). Everything else is configure_cpu's
defaults (fast math, Eigen's single-threaded pool).

    python benchmarks/xla_cpu_flags.py                    # 3 rounds, ~15 min
    python benchmarks/xla_cpu_flags.py --programs solver --rounds 1

Writes benchmarks/results/xla_cpu_flags_cpu.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import RESULTS, lower_and_compile, write_results  # noqa: E402

PROGRAMS = (
    "solver",
    "sampler",
    "sampler_b1",
    "sampler_b1024",
    "sampler_mlp",
    "mjx_grad",
    "mjx_jacobian",
    "arm_correct",
)
SETTINGS = {
    "fusion emitters (XLA's default)": "--xla_cpu_use_fusion_emitters=true",
    "classic emitters (the tests')": "--xla_cpu_use_fusion_emitters=false",
}


# ----------------------------------------------------------------------------------------
# One program in this process (the child).


def _build(program):
    """Returns (jitted function, its arguments)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxsafe

    if program == "solver":
        import solver_vs_slsqp as sv

        instances = sv.make_instances(1000, "paper", 0)
        fn = sv._solver("auto", 0.9, 0.01, np.float32)
        b = sv._stack([instances[i % len(instances)] for i in range(1024)], np.float32)
        return fn, (b["actions"], b["p0"], b["centers"], b["radii"])
    if program.startswith("sampler"):
        import sampler_throughput as st

        field = st._fields()["mlp_4x512" if "mlp" in program else "analytic"]
        batch = int(program.rpartition("_b")[2]) if "_b" in program else 64

        def one(key):
            return st.sample_in_setting(field, key).actions

        return jax.jit(jax.vmap(one)), (jax.random.split(jax.random.key(1), batch),)
    if program == "mjx_grad":
        import jaxsafe.scenes as scenes
        from jaxsafe.dynamics.mjx import MJXPredictor

        env = scenes.make("spatial_1_level_I")
        state = env.reset(0)
        predictor = MJXPredictor.from_env(env, links=True)
        obstacles = env.obstacle_spheres(state)
        config = jaxsafe.SafetyConfig(d_safe=0.01, gamma=0.5)

        def loss(actions):
            return jnp.sum(jaxsafe.cbf_residuals(actions, state, obstacles, config, predictor))

        rng = np.random.default_rng(5)
        actions = rng.uniform(-0.8, 0.8, (3, 7))
        actions[:, 6] = -1.0  # gripper open
        return jax.jit(jax.value_and_grad(loss)), (jnp.asarray(actions, jnp.float32),)
    if program in ("mjx_jacobian", "arm_correct"):
        import jaxsafe.scenes as scenes
        from jaxsafe.dynamics.mjx import MJXPredictor

        env = scenes.make("spatial_1_level_II")
        state = env.reset(0)
        predictor = MJXPredictor.from_env(env, links=True)
        rng = np.random.default_rng(5)
        actions = rng.uniform(-0.8, 0.8, (10, 7))
        actions[:, 6] = -1.0  # gripper open
        actions = jnp.asarray(actions, jnp.float32)
        if program == "mjx_jacobian":

            def rollout(delta):
                arm = predictor(actions.at[:, :3].add(delta), state)
                return jnp.concatenate([arm.ee[:, None], arm.seg_a, arm.seg_b], axis=1)

            return jax.jit(jax.jacfwd(rollout)), (jnp.zeros((10, 3), jnp.float32),)
        obstacles = env.obstacle_spheres(state)
        config = jaxsafe.SafetyConfig(d_safe=0.01, gamma=0.9)

        def solve(a):
            return jaxsafe.correct(a, state, obstacles, config, predictor, polish=False).actions

        return jax.jit(solve), (actions,)
    raise ValueError(f"unknown program {program!r}; expected one of {PROGRAMS}")


def _child(program):
    import jaxsafe

    jaxsafe.configure_cpu()  # the rest of the defaults; the parent's XLA_FLAGS name the emitters
    import jax

    jax.config.update("jax_enable_compilation_cache", False)  # every compile is measured
    fn, args = _build(program)
    compiled, lower_s, compile_s = lower_and_compile(fn, *args)
    jax.block_until_ready(compiled(*args))
    times, start = [], time.perf_counter()
    while len(times) < 10 or time.perf_counter() - start < 2.0:
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    out = {
        "lower_s": lower_s,
        "compile_s": compile_s,
        "run_min_ms": 1e3 * min(times),
        "run_median_ms": 1e3 * statistics.median(times),
        "calls": len(times),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }
    print("RESULT " + json.dumps(out), flush=True)


# ----------------------------------------------------------------------------------------
# The parent: settings alternating, one fresh process each.


def _run(program, flag, timeout):
    env = dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, __file__, "--child", program],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT ") :])
    raise RuntimeError(f"{program} with {flag} failed:\n{proc.stderr[-3000:]}")


def _markdown(rows, rounds):
    lines = [
        "# XLA's CPU emitters: compile and run time of jaxsafe's programs",
        "",
        f"Median over {rounds} rounds (a fresh process per program, setting and round, the "
        "settings alternating); run: the fastest call of each process (its median in "
        "brackets).",
        "",
        "| program | emitters | lower (s) | compile (s) | run (ms) |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for r in rows:
        lines.append(
            f"| {r['program']} | {r['setting']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
            f"{r['run_min_ms']:.2f} ({r['run_median_ms']:.2f}) |"
        )
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--programs", nargs="+", default=list(PROGRAMS), choices=PROGRAMS)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per process")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--tag", default="cpu")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    if args.child:
        _child(args.child)
        return

    from tqdm.auto import tqdm  # a runtime dependency

    names = list(SETTINGS)
    runs = {(p, s): [] for p in args.programs for s in names}
    jobs = [
        (p, names[(i + r) % 2])
        for r in range(args.rounds)
        for p in args.programs
        for i in range(2)  # both settings, the first alternating between rounds
    ]
    for program, setting in tqdm(jobs, desc="processes"):
        runs[program, setting].append(_run(program, SETTINGS[setting], args.timeout))
    rows = []
    for (program, setting), results in runs.items():
        row = {"program": program, "setting": setting, "flag": SETTINGS[setting]}
        for key in ("lower_s", "compile_s", "run_min_ms", "run_median_ms"):
            row[key] = statistics.median(r[key] for r in results)
        row["rounds"] = results
        rows.append(row)
    table = _markdown(rows, args.rounds)
    print(table)
    write_results(
        f"xla_cpu_flags_{args.tag}",
        {"rounds": args.rounds, "rows": rows},
        table,
        out_dir=args.out,
        note=args.note,
    )


if __name__ == "__main__":
    main()
