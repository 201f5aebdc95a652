"""The `jaxsafe` command line.

jaxsafe demo      the paper's Figure 1 on the point robot: 100 episodes per method,
                  a results table and the path-distribution figure (PNG)
jaxsafe barrier   the barrier chain of one chunk heading into an obstacle, step by step
jaxsafe sensitivity  a (gamma, d_safe) sweep of the point robot's outcome rates with the
                  gradients of smooth outcome measures drawn over it (PNG)
jaxsafe bench     SafeLIBERO-MJX: the paper's Table 1 on the 32 MJX tabletop scenarios,
                  five methods (none, aegis, posthoc_trajectory, trajectory,
                  trajectory_arm) with the shipped policy; results JSON, markdown, figure
jaxsafe train     collect obstacle-unaware expert demonstrations in MJX and train the
                  tabletop flow-matching policy (npz + json checkpoint)

Every command sets XLA's flags before JAX starts (`jaxsafe.configure_cpu`: fast math,
Eigen's single-threaded pool; `jaxsafe.configure_gpu`: loops and branches in CUDA graphs;
flags already in XLA_FLAGS win). Nothing pins the process to a CPU core unless asked
(`jaxsafe train --one-core`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

DEMO_METHODS = ("none", "single_step", "posthoc_trajectory", "trajectory")
FIGURE_METHODS = ("none", "single_step", "trajectory")


def _barrier_example() -> None:
    import jax.numpy as jnp

    import jaxsafe

    obstacles = jaxsafe.Spheres(centers=[[0.25, 0.0, 0.0]], radii=[0.04])
    config = jaxsafe.SafetyConfig()  # the paper's semi-axes, d_safe = 0.01 m, gamma = 0.9
    predictor = jaxsafe.SingleIntegrator()  # 0.01 m per unit per step
    chunk = jnp.zeros((10, 7)).at[:, 0].set(1.5)  # head straight for the obstacle
    res = jaxsafe.cbf_residuals(chunk, jnp.zeros(3), obstacles, config, predictor)
    positions = predictor(chunk, jnp.zeros(3))
    barriers = jaxsafe.barrier_values(positions, obstacles, config)
    fixed = jaxsafe.correct(chunk, jnp.zeros(3), obstacles, config, predictor)
    res_fixed = jaxsafe.cbf_residuals(fixed.actions, jnp.zeros(3), obstacles, config, predictor)
    print("step   x (m)   B_j (m)   B_j - (1-gamma) B_{j-1}   after correction")
    for j in range(positions.shape[0]):
        r = "" if j == 0 else f"{float(res[j - 1, 0]):+.4f}"
        rf = "" if j == 0 else f"{float(res_fixed[j - 1, 0]):+.4f}"
        x, b = float(positions[j, 0]), float(barriers[j, 0])
        print(f"{j:4d}  {x:6.3f}  {b:+.4f}   {r:>22}   {rf:>12}")
    print(
        f"correction ||delta|| = {float(jnp.linalg.norm(fixed.delta)):.4f} (action units), "
        f"status {jaxsafe.Status(int(fixed.status)).name}"
    )


def _demo(args) -> None:
    import jax

    from jaxsafe.bench import demo as pr
    from jaxsafe.scenes.point_robot import PointRobotScene

    scene = PointRobotScene()
    key = jax.random.key(args.seed)
    results, rows = {}, []
    print(
        f"Point robot past a {2 * scene.box_half_extents[0]:.2f} x "
        f"{2 * scene.box_half_extents[1]:.2f} m box: {args.episodes} episodes per method, "
        f"gamma {args.gamma}, d_safe {args.d_safe} m"
    )
    from tqdm.auto import tqdm  # a runtime dependency

    for method in tqdm(DEMO_METHODS, desc="methods", unit="method"):
        start = time.perf_counter()
        ep = pr.run_episodes(
            key,
            scene,
            method,
            num_episodes=args.episodes,
            gamma=args.gamma,
            d_safe=args.d_safe,
            solver_options=pr.DEMO_SOLVER_OPTIONS,
        )
        jax.block_until_ready(ep.paths)
        results[method] = ep
        rows.append((method, pr.summarize(ep), time.perf_counter() - start))

    print()
    print("| method | collisions | deadlocks | success | mean steps | path length (m) | time (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for method, s, seconds in rows:
        print(
            f"| {method} | {100 * s['collision_rate']:.0f} % | {100 * s['deadlock_rate']:.0f} % | "
            f"{100 * s['success_rate']:.0f} % | {s['mean_steps']:.1f} | "
            f"{s['mean_path_length_m']:.3f} | {seconds:.1f} |"
        )
    out = Path(args.out).resolve()
    pr.plot_paths({m: results[m] for m in FIGURE_METHODS}, scene, out)
    print(f"\nFigure written to {out}")


def _sensitivity(args) -> None:
    import jax
    import numpy as np

    from jaxsafe.bench import sensitivity as se

    result = se.sweep(
        jax.random.key(args.seed),
        np.linspace(0.05, 1.0, args.gammas),
        np.linspace(0.0, 0.05, args.d_safes),
        num_episodes=args.episodes,
        grad_episodes=args.grad_episodes,
    )
    print(se.sweep_table(result))
    out = Path(args.out).resolve()
    se.plot_sweep(result, out, marks={"paper": (0.9, 0.01)})
    print(f"\nFigure written to {out}")


def _serial_cpu() -> str:
    """Runs XLA's CPU work on one core with Eigen's threading off, before JAX starts:
    `jaxsafe train --one-core`, only when the user asks.

    On the 2-core CPU this was developed on (jax 0.10.2), vmapped MJX programs of 32 or
    more worlds hung at random inside XLA's CPU runtime with its default threading (every
    thread idle, the result never ready; docs/cpu.md); pinned to one core they always ran.
    Sets the flags through `configure_cpu` (a user's own flags win). Returns what it did.
    """
    import os

    from jaxsafe import _xla_flags

    if _xla_flags.backend_initialised():
        return "left XLA's threading as it was (JAX already started)"
    if not hasattr(os, "sched_setaffinity"):
        return "left XLA's threading as it was (no CPU affinity on this platform)"
    _xla_flags.configure_cpu()
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {core})
    return f"XLA on CPU core {core} only (without --one-core it uses every core)"


def _configure_xla() -> None:
    """XLA's CPU and GPU flags for every command, before JAX starts (no CPU pinning)."""
    from jaxsafe import _xla_flags

    _xla_flags.configure_cpu()
    _xla_flags.configure_gpu()


def _train(args) -> None:
    import dataclasses

    if args.one_core:
        print(_serial_cpu(), flush=True)
    from jaxsafe.bench import train as training
    from jaxsafe.policies import trained

    config = trained.TrainConfig()
    overrides = {"episodes_per_task": args.episodes, "steps": args.steps}
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
    _, meta = training.train(seed=args.seed, config=config, out=args.out)
    d = meta["data"]
    print(
        f"{d['successful_episodes']}/{d['episodes']} expert episodes kept, {d['samples']} samples "
        f"({d['seconds']:.0f} s); {config.steps} training steps, final loss "
        f"{meta['training']['final_loss']:.4f} ({meta['training']['seconds']:.0f} s); "
        f"total {meta['total_seconds']:.0f} s"
    )
    print(f"Checkpoint written to {Path(args.out).resolve()}.npz/.json")


def _bench(args) -> None:
    from jaxsafe.bench import safelibero

    try:
        rows = safelibero.main(args, out_dir=args.out_dir)
    except ValueError as err:
        raise SystemExit(f"jaxsafe bench: {err}") from None
    print(f"{len(rows)} rows written to {Path(args.out_dir).resolve()}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="jaxsafe", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the paper's Figure 1 on the point robot")
    demo.add_argument("--episodes", type=int, default=100, help="episodes per method")
    demo.add_argument("--gamma", type=float, default=0.9)
    demo.add_argument("--d-safe", type=float, default=0.01, help="metres")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default="jaxsafe_demo.png", help="figure path (PNG)")
    sub.add_parser("barrier", help="print the barrier chain of one chunk and its correction")
    sens = sub.add_parser("sensitivity", help="(gamma, d_safe) sweep with gradient arrows")
    sens.add_argument("--gammas", type=int, default=6, help="grid points in [0.05, 1]")
    sens.add_argument("--d-safes", type=int, default=6, help="grid points in [0, 0.05] m")
    sens.add_argument("--episodes", type=int, default=100, help="full episodes per cell")
    sens.add_argument("--grad-episodes", type=int, default=4, help="short episodes per cell")
    sens.add_argument("--seed", type=int, default=0)
    sens.add_argument("--out", default="jaxsafe_sensitivity.png", help="figure path (PNG)")
    bench = sub.add_parser("bench", help="SafeLIBERO-MJX: five methods on the 32 scenes")
    given = list(sys.argv[1:] if argv is None else argv)
    if given[:1] == ["bench"]:  # its options come from the experiments layer: import it only then
        from jaxsafe.bench.safelibero import add_arguments

        add_arguments(bench)
        bench.add_argument("--out-dir", default=".", help="where the results files go")
    train = sub.add_parser("train", help="train the tabletop flow-matching policy")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--out", default="tabletop_flow", help="checkpoint path (no suffix)")
    train.add_argument("--episodes", type=int, default=None, help="demonstrations per task")
    train.add_argument("--steps", type=int, default=None, help="optimiser steps")
    train.add_argument(
        "--one-core",
        action="store_true",
        help="pin the process to one CPU core (with Eigen's threading off) if MJX batches "
        "still hang on your CPU (docs/cpu.md); on a GPU it only slows the host side",
    )
    # The earlier opt-out of the pinning, now the default: accepted and ignored.
    train.add_argument("--all-cores", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    _configure_xla()
    if args.command == "demo":
        if args.episodes < 1:
            parser.error("--episodes must be >= 1")
        _demo(args)
    elif args.command == "barrier":
        _barrier_example()
    elif args.command == "sensitivity":
        if min(args.gammas, args.d_safes, args.episodes, args.grad_episodes) < 1:
            parser.error("--gammas, --d-safes, --episodes and --grad-episodes must be >= 1")
        _sensitivity(args)
    elif args.command == "bench":
        _bench(args)
    elif args.command == "train":
        _train(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
