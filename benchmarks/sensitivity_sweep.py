"""Sensitivity of the point-robot outcomes to gamma and d_safe: sweep, gradients, tuning.

1. A (gamma, d_safe) grid of full Figure 1 episodes (the demo's: "trajectory" guidance,
   DEMO_SOLVER_OPTIONS): collision, deadlock and success rates and path length per cell,
   100 episodes per cell, as one vmapped program (chunks of cells, one compilation), plus
   the gradients of the smooth measures (soft collision, deadlock measure, path length of
   short episodes) drawn as arrows over the heat maps.
2. Tuning: adam on (gamma, d_safe) = (sigmoid(u0), softplus(u1)) from the paper's
   (0.9, 0.01), maximising progress - 100 * soft collision over short episodes; then the
   tuned and the paper's values are evaluated on 100 full episodes each (fresh keys).

    python benchmarks/sensitivity_sweep.py                       # the committed run
    python benchmarks/sensitivity_sweep.py --gammas 3 --d-safes 2 --episodes 10  # quick

Writes benchmarks/results/sensitivity_sweep.{json,md,png}.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, write_results  # noqa: E402

import jaxsafe  # noqa: E402

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxsafe.bench import sensitivity as se  # noqa: E402

PAPER = (0.9, 0.01)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gammas", type=int, default=6, help="grid points in [0.05, 1]")
    parser.add_argument("--d-safes", type=int, default=6, help="grid points in [0, 0.05] m")
    parser.add_argument("--episodes", type=int, default=100, help="full episodes per cell")
    parser.add_argument("--grad-episodes", type=int, default=4)
    parser.add_argument("--tune-steps", type=int, default=30)
    parser.add_argument("--tune-episodes", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--name", default="sensitivity_sweep")
    args = parser.parse_args(argv)

    gammas = np.linspace(0.05, 1.0, args.gammas)
    d_safes = np.linspace(0.0, 0.05, args.d_safes)
    k_sweep, k_tune, k_eval = jax.random.split(jax.random.key(args.seed), 3)
    t0 = time.perf_counter()
    result = se.sweep(
        k_sweep, gammas, d_safes, num_episodes=args.episodes, grad_episodes=args.grad_episodes
    )
    t_sweep = time.perf_counter() - t0
    t0 = time.perf_counter()
    tuned = se.tune(
        k_tune, steps=args.tune_steps, num_episodes=args.tune_episodes, learning_rate=0.1
    )
    t_tune = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = se.evaluate(
        k_eval, [PAPER, (tuned["gamma"], tuned["d_safe"])], num_episodes=args.episodes
    )
    t_eval = time.perf_counter() - t0

    png = RESULTS / f"{args.name}.png"
    RESULTS.mkdir(parents=True, exist_ok=True)
    se.plot_sweep(result, png, marks={"paper": PAPER, "tuned": (tuned["gamma"], tuned["d_safe"])})
    table = se.sweep_table(result)
    compare = [
        "| setting | gamma | d_safe (m) | collisions | deadlocks | success | "
        "mean steps | path length (m) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, r in zip(("paper", "tuned"), rows, strict=True):
        compare.append(
            f"| {label} | {r['gamma']:.3f} | {r['d_safe']:.4f} | "
            f"{100 * r['collision_rate']:.0f} % | {100 * r['deadlock_rate']:.0f} % | "
            f"{100 * r['success_rate']:.0f} % | {r['mean_steps']:.1f} | "
            f"{r['mean_path_length_m']:.3f} |"
        )
    cmd = "python benchmarks/sensitivity_sweep.py " + " ".join(argv or sys.argv[1:])
    md = (
        f"Grid {len(gammas)} gamma x {len(d_safes)} d_safe, {args.episodes} full episodes per "
        f"cell (same keys in every cell), gradients of the smooth measures over "
        f"{args.grad_episodes} short episodes (4 replans) per cell; `{cmd.strip()}`.\n\n"
        f"{table}\n\nTuning (adam, {args.tune_steps} steps, {args.tune_episodes} short "
        f"episodes, objective progress - 100 soft collision; best iterate step "
        f"{tuned['best_step']}, learning rate 0.1), then {args.episodes} fresh full "
        "episodes each:\n\n"
        + "\n".join(compare)
        + f"\n\nTimes (compilation included): sweep {t_sweep:.0f} s, tuning {t_tune:.0f} s, "
        f"evaluation {t_eval:.0f} s.\n"
    )
    payload = {
        "command": cmd.strip(),
        "grid": {"gammas": gammas.tolist(), "d_safes": d_safes.tolist()},
        "episodes_per_cell": args.episodes,
        "sweep": {k: np.asarray(v).tolist() for k, v in result.items()},
        "tuning": tuned,
        "comparison": dict(zip(("paper", "tuned"), rows, strict=True)),
        "seconds": {"sweep": t_sweep, "tuning": t_tune, "evaluation": t_eval},
    }
    path = write_results(args.name, payload, md)
    print(md)
    print(f"wrote {path}, {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
