"""Environment steps per second of the MJX tabletop scenes, and compile time.

Steps `B` parallel episodes (vmap over seeded episodes of one scenario) for `--steps`
control steps (each = 5 MJX physics steps + the arm's IK) inside one jitted `lax.scan`,
for every batch size in `--batch-sizes`. Reports env steps/s (B * steps / wall time,
after compilation), physics steps/s, and the compile time. Backend-agnostic: runs on
whatever JAX's default backend is (CPU here; e.g. `JAX_PLATFORMS=cuda` on a GPU host).
Writes JSON + markdown under `--out` with the machine and package versions.

    python benchmarks/mjx_scene_throughput.py --batch-sizes 1 256 4096
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

import jaxsafe.scenes as scenes  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402


def measure(env, batch: int, steps: int, repeats: int) -> dict:
    def rollout(states, key):
        def body(carry, k):
            s = carry
            a = jax.random.uniform(k, (batch, 7), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, ()

        s, _ = jax.lax.scan(body, states, jax.random.split(key, steps))
        return s

    states = jax.jit(jax.vmap(env.reset))(jnp.arange(batch))
    fn = jax.jit(rollout)
    t0 = time.perf_counter()
    compiled = fn.lower(states, jax.random.PRNGKey(0)).compile()
    compile_s = time.perf_counter() - t0
    out = compiled(states, jax.random.PRNGKey(1))  # warm-up
    jax.block_until_ready(out)
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        out = compiled(states, jax.random.PRNGKey(2 + r))
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    best = min(times)
    finite = bool(np.all(np.isfinite(np.asarray(out.data.qpos))))
    return {
        "batch": batch,
        "steps": steps,
        "compile_s": compile_s,
        "best_s": best,
        "env_steps_per_s": batch * steps / best,
        "physics_steps_per_s": batch * steps * env.substeps / best,
        "finite": finite,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 256, 4096])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--scenario", default="long_2_level_II")
    parser.add_argument("--out", default="benchmarks/results/mjx_scene_throughput")
    args = parser.parse_args()
    env = scenes.make(args.scenario)
    rows = []
    for b in args.batch_sizes:
        row = measure(env, b, args.steps, args.repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
    dev = jax.devices()[0]
    device = getattr(dev, "device_kind", str(dev))
    lines = [
        f"# MJX tabletop throughput ({args.scenario}, {jax.default_backend()}: {device})",
        "",
        f"One env step = {env.substeps} physics steps + IK.",
        "",
        "| parallel episodes | env steps/s | physics steps/s | compile (s) |",
        "| --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['batch']} | {r['env_steps_per_s']:,.0f} | {r['physics_steps_per_s']:,.0f} | "
            f"{r['compile_s']:.0f} |"
        )
    payload = {
        "scenario": args.scenario,
        "substeps_per_env_step": env.substeps,
        "mujoco": mujoco.__version__,
        "rows": rows,
    }
    stem = Path(args.out)
    write_results(stem.name, payload, "\n".join(lines), stem.parent)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
