"""The MJX arm's correction by method: compile time, run time and answers.

One process per method (`--methods`, default the augmented Lagrangian and the sequential
linearisation, each with its fallbacks), run side by side, so that their times compare
with each other. Each compiles `jax.jit(jax.vmap(jaxsafe.correct))` with the tabletop's
MJX predictor with link capsules (spatial_1 level II, its first `--batch` seeded reset
states, float32, action bound 1, gamma 0.9, d_safe 0.01 m, the benchmark's semi-axes) on
chunks aimed, at 0.6-1.0 units per step, at a sphere (radius 0.02-0.05 m) standing 0.16 m
plus its radius ahead of the end effector, and times the lowering, the compilation and
`--repeats` calls after a warm-up (the median is the run time). The table lists each
chunk's status, iterations (rounds for the linearisation) and objective ||delta||^2 (for
more than 8 chunks: the statuses counted and the iterations' median and largest).

`--chunks episodes` takes the chunks the benchmark's linearisation meets instead: the
shipped policy's unguided chunks (no obstacle avoidance, so they run into the level-II
obstacles) and the scene states they start from, in goal_2, spatial_1, object_2 and
long_2 level II, episodes 0 and 1, after 4, 6 and 8 executed chunks of 8 actions (24
chunks, each scene's own predictor and obstacle spheres, the benchmark's action box).
`linearized_inner` is the linearisation with fallbacks on its rounds' models
(`Linearized(inner_fallbacks=True)`).

    python benchmarks/arm_correct.py                    # ~10 min on 2 cores
    python benchmarks/arm_correct.py --methods linearized --batch 4
    python benchmarks/arm_correct.py --chunks episodes --methods linearized linearized_inner

Writes benchmarks/results/arm_correct_<backend>[_episodes].{json,md}.
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, reached, stage, write_results  # noqa: E402

METHODS = ("auglag", "linearized")
EPISODE_SCENES = ("goal_2_level_II", "spatial_1_level_II", "object_2_level_II", "long_2_level_II")


def _method(name: str):
    import jaxsafe

    if name == "linearized_inner":
        return jaxsafe.solvers.Linearized(inner_fallbacks=True)
    return name


def _episode_inputs():
    """(actions (24, 10, 7), states, model arrays, params, action box): the unguided
    policy's chunks and their start states (module docstring)."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    import jaxsafe
    import jaxsafe.scenes as scenes
    from jaxsafe.bench.safelibero import Protocol, action_box
    from jaxsafe.policies import trained
    from jaxsafe.policies.trained import ACTION_DIM, HORIZON
    from jaxsafe.scenes.tabletop.observation import observation, task_index

    policy = trained.load_default()
    norm = policy.normalizer
    bound = action_box(norm)
    config = jaxsafe.SafetyConfig(
        semi_axes=Protocol().semi_axes, d_safe=Protocol().d_safe, gamma=Protocol().gamma
    )
    envs = [scenes.make(n) for n in EPISODE_SCENES]
    base = envs[0]

    @functools.partial(jax.jit, compiler_options=jaxsafe.mjx_compiler_options())
    def unguided(arrays, params, task, state, key):
        env = dataclasses.replace(base, model_arrays=arrays, params=params)
        out = jaxsafe.sample(
            policy,
            key,
            observation(env, state, task),
            env.tcp(state),
            env.obstacle_spheres(state),
            config,
            jaxsafe.SingleIntegrator(normalizer=norm),
            method="none",
            horizon=HORIZON,
            action_dim=ACTION_DIM,
        )
        clipped = out.actions.at[:, :3].set(jnp.clip(out.actions[:, :3], -bound, bound))

        def act(s, a):
            return env.step(s, norm.unnormalize(a[None])[0]), None

        return jax.lax.scan(act, state, clipped[:8])[0], out.actions

    picked = []
    for env, name in zip(envs, EPISODE_SCENES, strict=True):
        for episode in range(2):
            state = env.reset(episode)
            for r in range(9):  # the chunks drawn after 4, 6 and 8 executed ones
                key = jax.random.fold_in(jax.random.PRNGKey(episode), r)
                new, chunk = unguided(env.model_arrays, env.params, task_index(name), state, key)
                if r in (4, 6, 8):
                    picked.append((env, state, chunk))
                state = new
    stack = lambda xs: jax.tree.map(lambda *x: jnp.stack(x), *xs)  # noqa: E731
    return (
        stack([c for _, _, c in picked]),
        stack([s for _, s, _ in picked]),
        stack([e.model_arrays for e, _, _ in picked]),
        stack([e.params for e, _, _ in picked]),
        bound,
        config,
        norm,
        base,
    )


def _one(method: str, batch: int, repeats: int = 1, chunks: str = "aimed") -> dict:
    if chunks == "episodes":
        return _one_episodes(method, repeats)
    import jaxsafe

    jaxsafe.configure_cpu()
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxsafe.scenes as scenes
    from jaxsafe.dynamics.mjx import MJXPredictor

    env = scenes.make("spatial_1_level_II")
    state = jax.tree.map(lambda *x: jnp.stack(x), *[env.reset(i) for i in range(batch)])
    predictor = MJXPredictor.from_env(env, links=True)
    config = jaxsafe.SafetyConfig(d_safe=0.01, gamma=0.9, semi_axes=jnp.asarray([0.06, 0.12, 0.11]))
    rng = np.random.default_rng(0)
    ee0 = np.asarray(jax.vmap(lambda s: predictor(jnp.zeros((10, 7)), s).ee[0])(state))
    toward = np.asarray(jax.vmap(env.obstacle_spheres)(state).centers)[:, 0] - ee0
    toward /= np.linalg.norm(toward, axis=1, keepdims=True)
    actions = np.zeros((batch, 10, 7), np.float32)
    speed = rng.uniform(0.6, 1.0, (batch, 1, 1))
    actions[:, :, :3] = toward[:, None, :] * speed + rng.normal(0, 0.1, (batch, 10, 3))
    actions[:, :, 6] = -1.0  # gripper open
    radii = rng.uniform(0.02, 0.05, (batch, 1))
    centers = ee0 + toward * (0.16 + radii) + rng.normal(0, 0.03, (batch, 3))
    obstacles = jax.vmap(jaxsafe.Spheres)(
        jnp.asarray(centers, jnp.float32)[:, None], jnp.asarray(radii, jnp.float32)
    )

    def one(a, s, o):
        return jaxsafe.correct(a, s, o, config, predictor, method=_method(method), action_bound=1.0)

    fn = jax.jit(jax.vmap(one), compiler_options=jaxsafe.mjx_compiler_options())
    args = (jnp.asarray(actions), state, obstacles)
    return _timed(fn, args, method, batch, repeats)


def _one_episodes(method: str, repeats: int) -> dict:
    import dataclasses

    import jax

    import jaxsafe

    jaxsafe.configure_cpu()
    actions, states, arrays, params, bound, config, norm, base = _episode_inputs()

    def one(a, s, arr, par):
        env = dataclasses.replace(base, model_arrays=arr, params=par)
        return jaxsafe.correct(
            a,
            s,
            env.obstacle_spheres(s),
            config,
            env.predictor(links=True, normalizer=norm),
            method=_method(method),
            action_bound=bound,
        )

    fn = jax.jit(jax.vmap(one), compiler_options=jaxsafe.mjx_compiler_options())
    return _timed(fn, (actions, states, arrays, params), method, actions.shape[0], repeats)


def _timed(fn, args, method, batch, repeats):
    import jax

    import jaxsafe

    stage("inputs ready")
    t = time.perf_counter()
    lowered = fn.lower(*args)
    lower_s = time.perf_counter() - t
    stage(f"lowered in {lower_s:.1f} s")
    t = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    stage(f"compiled in {compile_s:.1f} s")
    t = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    stage(f"first call in {time.perf_counter() - t:.2f} s")
    calls = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        calls.append(time.perf_counter() - t)
    run_s = float(np.median(calls))
    return {
        "method": method,
        "batch": batch,
        "lower_seconds": lower_s,
        "compile_seconds": compile_s,
        "run_seconds": run_s,
        "run_seconds_each": calls,
        "backend": jax.default_backend(),
        "status": [jaxsafe.Status(int(v)).name for v in np.asarray(out.status)],
        "iterations": np.asarray(out.iterations).tolist(),
        "objective": np.sum(np.asarray(out.delta, np.float64) ** 2, axis=(1, 2)).tolist(),
        "max_violation": np.asarray(out.max_violation).tolist(),
    }


def _markdown(rows) -> str:
    lines = [
        "| method | batch | trace + lower s | compile s | run s "
        "| per chunk: status, iterations, objective |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['method']} | | {r['error']} | | | |")
            continue
        if len(r["status"]) <= 8:
            chunks = "; ".join(
                f"{s} {i} {o:.4f}"
                for s, i, o in zip(r["status"], r["iterations"], r["objective"], strict=True)
            )
        else:  # a summary: statuses counted, iterations' median and largest
            names, counts = np.unique(r["status"], return_counts=True)
            its = np.asarray(r["iterations"])
            chunks = ", ".join(f"{n} {c}" for n, c in zip(names, counts, strict=True)) + (
                f"; iterations median {np.median(its):.0f}, max {its.max()}"
            )
        lines.append(
            f"| {r['method']} | {r['batch']} | {r['lower_seconds']:.0f} "
            f"| {r['compile_seconds']:.0f} | {r['run_seconds']:.2f} | {chunks} |"
        )
    return "# The MJX arm's correction by method\n\n" + "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--batch", type=int, default=8, help="chunks (vmapped)")
    parser.add_argument(
        "--repeats", type=int, default=1, help="timed calls after the warm-up (median kept)"
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per method")
    parser.add_argument(
        "--chunks",
        choices=("aimed", "episodes"),
        default="aimed",
        help="chunks aimed at a sphere (default) or the policy's in level-II episodes",
    )
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--note", default="", help="what the record cannot see")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(_one(args.child, args.batch, args.repeats, args.chunks)), flush=True)
        return
    procs = {
        m: subprocess.Popen(
            [sys.executable, __file__, "--child", m, "--batch", str(args.batch)]
            + ["--repeats", str(args.repeats), "--chunks", args.chunks],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        for m in args.methods
    }
    rows = []
    for m, proc in procs.items():
        try:
            stdout, _ = proc.communicate(timeout=args.timeout)
            lines = [x for x in stdout.splitlines() if x.startswith("{")]
            rows.append(json.loads(lines[-1]) if lines else {"method": m, "error": "failed"})
        except subprocess.TimeoutExpired:
            proc.kill()
            partial, _ = proc.communicate()
            last = reached(partial)
            rows.append({"method": m, "error": f"over {args.timeout:.0f} s ({last})"})
        print(json.dumps(rows[-1]), flush=True)
    import jax

    table = _markdown(rows)
    suffix = "_episodes" if args.chunks == "episodes" else ""
    write_results(
        f"arm_correct_{jax.default_backend()}{suffix}",
        {"rows": rows, "chunks": args.chunks},
        table,
        args.out,
        note=args.note,
    )
    print(table)


if __name__ == "__main__":
    main()
