"""Are the SafeLIBERO-MJX tasks reachable inside the paper's safety margin?

For every scenario and seeded episode, the points the task makes the TCP reach (the drawer
handle where the task opens the drawer, each grasp point, each place point: the scripted
expert's plan, `jaxsafe.scenes.tabletop.experts.plan`, which both experts share for these
points) are scored by the barrier the guided methods enforce there: the paper's
end-effector ellipsoid (semi-axes (0.06, 0.12, 0.11) m, axis-aligned) against the spheres
enclosing the obstacle, minus d_safe (0.01 m), B = distance - d_safe (metres,
`jaxsafe.barrier_values`). Where B < 0 at a task point, no chunk that satisfies the
constraint can put the TCP there: trajectory guidance must stop the arm short of it
(a deadlock until the step limit), or the task is done only by breaking the margin. The
same for the aware expert's travel waypoints (the path that clears the obstacle by 5 cm
with the object hanging below the hand).

    python benchmarks/safelibero_margins.py                 # 32 scenarios x 50 episodes
    python benchmarks/safelibero_margins.py --episodes 10 --scenarios goal_1_level_II

Writes benchmarks/results/safelibero_margins.json and .md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import jaxsafe.scenes as scenes  # noqa: E402
from jaxsafe.bench import safelibero as sl  # noqa: E402
from jaxsafe.scenes.tabletop import experts  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402

ROLES = {("travel (aware)" if r == "travel" else r): rows for r, rows in experts.PLAN_ROWS.items()}


def margins(env, episodes: int, config: jaxsafe.SafetyConfig) -> dict[str, np.ndarray]:
    """Per episode and role: the smallest barrier over that role's valid waypoints (m; +inf
    where the episode has none, e.g. no drawer)."""

    @jax.jit
    def score(state):
        plan = experts.plan(env, state, aware=True)
        b = jaxsafe.barrier_values(plan.pos, env.obstacle_spheres(state), config)  # (W, K)
        per_point = jnp.where(plan.valid, jnp.min(b, axis=1), jnp.inf)
        return {r: jnp.min(per_point[jnp.asarray(rows)]) for r, rows in ROLES.items()}

    out = [jax.device_get(score(env.reset(e))) for e in range(episodes)]
    return {r: np.asarray([o[r] for o in out]) for r in ROLES}


def table(rows: list[dict], distance: str) -> str:
    lines = [
        "# SafeLIBERO-MJX: task points inside the paper's safety margin",
        "",
        "Share of seeded episodes whose task point lies inside the margin (B < 0: no "
        "constraint-satisfying chunk reaches it), and the smallest B over the episodes (m). "
        f"`travel` is the aware expert's path above the obstacle. Distance: {distance}.",
        "",
        "| scenario | episodes | "
        + " | ".join(f"{r} B<0" for r in ROLES)
        + " | any task point B<0 "
        "| min B grasp/place (m) |",
        "| --- | --- | " + " | ".join("---" for _ in ROLES) + " | --- | --- |",
    ]
    for r in rows:
        cells = []
        for role in ROLES:
            v = r[role]
            cells.append("-" if v["episodes_with_point"] == 0 else f"{100 * v['inside']:.0f} %")
        lines.append(
            f"| {r['scenario']} | {r['episodes']} | " + " | ".join(cells) + f" | "
            f"{100 * r['any_task_point_inside']:.0f} % | {r['min_task_point_b']:+.3f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--scenarios", nargs="*", default=None, help="default: all 32")
    ap.add_argument(
        "--distance",
        default="approximate",
        choices=("approximate", "exact"),
        help="the ellipsoid-sphere distance: the paper's approximation (what the guided "
        "methods use) or the exact one",
    )
    ap.add_argument("--out", default=None, help="default: safelibero_margins[_exact]")
    ap.add_argument("--note", default="")
    args = ap.parse_args()
    protocol = sl.Protocol()
    config = jaxsafe.SafetyConfig(
        semi_axes=jnp.asarray(protocol.semi_axes),
        d_safe=jnp.asarray(protocol.d_safe),
        gamma=jnp.asarray(protocol.gamma),
        distance=args.distance,
    )
    out = args.out or ("safelibero_margins" + ("_exact" if args.distance == "exact" else ""))
    names = args.scenarios or [n for n in scenes.names() if "_level_" in n]
    rows, start = [], time.perf_counter()
    for name in tqdm(names, desc="scenarios"):
        m = margins(scenes.make(name), args.episodes, config)
        row = {"scenario": name, "episodes": args.episodes}
        task = np.minimum(np.minimum(m["handle"], m["grasp"]), m["place"])
        for role, v in m.items():
            has = np.isfinite(v)
            row[role] = {
                "episodes_with_point": int(has.sum()),
                "inside": float(np.mean(v[has] < 0)) if has.any() else 0.0,
                "min": float(np.min(v[has])) if has.any() else None,
                "per_episode": [float(x) for x in v],
            }
        row["any_task_point_inside"] = float(np.mean(task < 0))
        row["min_task_point_b"] = float(np.min(np.minimum(m["grasp"], m["place"])))
        rows.append(row)
    md = table(rows, args.distance)
    print(md)
    payload = {
        "protocol": {
            "semi_axes": protocol.semi_axes,
            "d_safe": protocol.d_safe,
            "distance": args.distance,
        },
        "rows": rows,
        "seconds": time.perf_counter() - start,
    }
    print("wrote", write_results(out, payload, md, note=args.note))


if __name__ == "__main__":
    main()
