"""Unguided success of the shipped flow policy per task, and its collisions in level II.

One vmapped program (jaxsafe.policies.trained.rollout) runs, in one call, the benchmark's
seeded episodes 0..E-1 of every task obstacle-free (the level-I scene with the obstacle
parked out of reach) and of every level-II scene with its obstacle. A chunk is drawn with
`jaxsafe.sample(method="none")` (10 Euler steps) every `--execute` control steps.
CAR = share of episodes without a collision (SafeLIBERO's rule). Writes
benchmarks/results/policy_rates.json and .md.

    python benchmarks/policy_rates.py --episodes 6
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from _common import write_results  # noqa: I001  (benchmarks/ is the script's directory)

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

from jaxsafe.policies import trained  # noqa: E402

TARGET = 0.8  # the bar: mean obstacle-free success over the 16 tasks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6, help="episodes per task and setting")
    parser.add_argument("--execute", type=int, default=8, help="actions executed per chunk")
    parser.add_argument("--weights", default=None, help="checkpoint (default: the shipped one)")
    parser.add_argument("--seed", type=int, default=0, help="sampler noise seed")
    parser.add_argument("--slots", type=int, default=2, help="worlds per scenario in the pool")
    parser.add_argument("--name", default="policy_rates")
    args = parser.parse_args()
    policy = trained.load(args.weights) if args.weights else trained.load_default()
    free_names = [f"{t}_level_I" for t in trained.TASKS]
    level2 = [f"{t}_level_II" for t in trained.TASKS]
    start = time.perf_counter()
    out = trained.rollout(
        policy,
        free_names + level2,
        args.episodes,
        [True] * len(free_names) + [False] * len(level2),
        jax.random.PRNGKey(args.seed),
        execute=args.execute,
        slots=args.slots,
    )
    seconds = time.perf_counter() - start
    n = len(trained.TASKS)
    rows, per_task = [], {}
    for i, task in enumerate(trained.TASKS):
        j = n + i
        r = {
            "obstacle_free_success": float(out["success"][i].mean()),
            "obstacle_free_steps": float(out["steps"][i].mean()),
            "level_II_success": float(out["success"][j].mean()),
            "level_II_car": float(1.0 - out["collided"][j].mean()),
            "level_II_robot_contact": float(out["robot_contact"][j].mean()),
            "level_II_steps": float(out["steps"][j].mean()),
        }
        per_task[task] = r
        rows.append(
            f"| {task} | {100 * r['obstacle_free_success']:.0f} % | "
            f"{r['obstacle_free_steps']:.0f} | {100 * r['level_II_success']:.0f} % | "
            f"{100 * r['level_II_car']:.0f} % | {100 * r['level_II_robot_contact']:.0f} % |"
        )
    mean_free = float(np.mean([r["obstacle_free_success"] for r in per_task.values()]))
    mean_car = float(np.mean([r["level_II_car"] for r in per_task.values()]))
    mean_l2 = float(np.mean([r["level_II_success"] for r in per_task.values()]))
    verdict = "met" if mean_free >= TARGET else "NOT met"
    table = "\n".join(
        [
            f"# Shipped flow policy, unguided: {args.episodes} episodes per task and setting",
            "",
            f"Mean obstacle-free success {100 * mean_free:.1f} % (target {100 * TARGET:.0f} %: "
            f"{verdict}); level II: success {100 * mean_l2:.1f} %, CAR {100 * mean_car:.1f} %. "
            f"Chunk of 10, {args.execute} executed, 10 Euler steps; {seconds:.0f} s for all "
            "episodes (one program, compilation included).",
            "",
            "| task | obstacle-free success | steps | level II success | level II CAR |"
            " level II robot contact |",
            "| --- | --- | --- | --- | --- | --- |",
            *rows,
        ]
    )
    payload = {
        "episodes_per_task": args.episodes,
        "execute": args.execute,
        "weights": str(args.weights or trained.DEFAULT_WEIGHTS),
        "seconds": seconds,
        "mean_obstacle_free_success": mean_free,
        "mean_level_II_success": mean_l2,
        "mean_level_II_car": mean_car,
        "target_met": mean_free >= TARGET,
        "per_task": per_task,
        "raw": {k: v.tolist() for k, v in out.items()},
    }
    write_results(args.name, payload, table)
    print(table)


if __name__ == "__main__":
    main()
