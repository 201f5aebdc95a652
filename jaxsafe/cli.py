"""The `jaxsafe` command line: `jaxsafe demo` and friends."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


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
    print("step   x (m)   B_j (m)   B_j - (1-gamma) B_{j-1}")
    for j in range(positions.shape[0]):
        r = "" if j == 0 else f"{float(res[j - 1, 0]):+.4f}"
        print(f"{j:4d}  {float(positions[j, 0]):6.3f}  {float(barriers[j, 0]):+.4f}   {r}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="jaxsafe", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("demo", help="run the built-in demo and print its results")
    args = parser.parse_args(argv)
    if args.command == "demo":
        _barrier_example()
    return 0


if __name__ == "__main__":
    sys.exit(main())
