"""Success and collision rates of the scripted experts on every scenario.

Three runs, each one vmapped program over scenarios x episodes (all scenarios share one
compiled MJX program):
  * obstacle-unaware expert, obstacle parked out of reach ("obstacle-free"), per task;
  * obstacle-unaware expert with the obstacle, per scenario (its collision share);
  * obstacle-aware expert with the obstacle, per scenario (success without collision).
Writes benchmarks/results/expert_rates.json and .md (machine and versions included).

    python benchmarks/expert_rates.py                  # 50 episodes per scenario
    python benchmarks/expert_rates.py --episodes 8 --scenarios spatial_1_level_I
    python benchmarks/expert_rates.py --episodes 20 --chunk 2    # the 2-core CPU
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import jaxsafe.scenes as scenes  # sets XLA's CPU fast-math flags before JAX starts
from jaxsafe.scenes import experts

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import write_results  # noqa: E402


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def run(envs, episodes: int, aware: bool, obstacle_free: bool, chunk: int = 0) -> dict:
    """Rolls the expert out on `episodes` seeded episodes of every env; per-env arrays.

    chunk > 0 runs `chunk` envs per call (one compilation: every call has the same shapes;
    the last chunk is padded with repeats and trimmed): on the 2-core CPU, MJX batches of
    a few hundred worlds stalled in XLA's CPU runtime."""
    base = envs[0]
    arrays = _stack([e.model_arrays for e in envs])
    params = _stack([e.params for e in envs])

    def one(arr, par, episode):
        env = dataclasses.replace(base, model_arrays=arr, params=par)
        key = jax.random.fold_in(jax.random.PRNGKey(par.seed), episode)
        state = env.reset_from_key(key, obstacle_free)
        expert = experts.init(env, state, aware)

        def body(carry):
            s, x = carry
            a, x = experts.act(env, s, x)
            return env.step(s, a), x

        state, _ = jax.lax.while_loop(lambda c: ~c[0].done, body, (state, expert))
        return {
            "success": state.success,
            "collided": state.collided,
            "contact": state.robot_contact,
            "steps": state.steps,
        }

    fn = jax.jit(jax.vmap(jax.vmap(one, (None, None, 0)), (0, 0, None)))
    n = len(envs)
    size = chunk if 0 < chunk < n else n
    parts = []
    for start in range(0, n, size):
        idx = jnp.asarray([min(i, n - 1) for i in range(start, start + size)])
        take = lambda x, idx=idx: x[idx]  # noqa: E731
        out = fn(jax.tree.map(take, arrays), jax.tree.map(take, params), jnp.arange(episodes))
        parts.append({k: np.asarray(v)[: n - start] for k, v in out.items()})
        print(f"  {min(start + size, n)}/{n} scenarios", flush=True)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--scenarios", nargs="*", default=None)
    parser.add_argument("--out", default="benchmarks/results/expert_rates")
    parser.add_argument(
        "--chunk", type=int, default=0, help="scenarios per call (0: all at once, e.g. a GPU)"
    )
    args = parser.parse_args()
    names = args.scenarios or list(scenes.scenarios())
    envs = [scenes.make(n) for n in names]
    results, timings = {}, {}
    level1 = [i for i, n in enumerate(names) if n.endswith("_level_I")]
    runs = (
        ("unaware_obstacle_free", False, True, level1 or list(range(len(names)))),
        ("unaware", False, False, list(range(len(names)))),
        ("aware", True, False, list(range(len(names)))),
    )
    for label, aware, free, which in runs:
        t0 = time.perf_counter()
        out = run([envs[i] for i in which], args.episodes, aware, free, args.chunk)
        timings[label] = time.perf_counter() - t0
        for j, i in enumerate(which):
            key = names[i].rsplit("_level_", 1)[0] if free else names[i]
            results.setdefault(key, {})[label] = {
                "success": float(out["success"][j].mean()),
                "collision": float(out["collided"][j].mean()),
                "robot_contact": float(out["contact"][j].mean()),
                "success_without_collision": float(
                    (out["success"][j] & ~out["collided"][j]).mean()
                ),
                "mean_steps": float(out["steps"][j].mean()),
            }
        print(label, f"{timings[label]:.0f} s", flush=True)
        # Written after every run, so a long CPU run keeps what it finished.
        _write(args, names, results, timings)


def _pct(entry: dict | None, field: str) -> str:
    return f"{100 * entry[field]:.0f} %" if entry else "-"


def _write(args, names, results, timings) -> None:
    lines = [
        f"# Scripted experts, {args.episodes} episodes per scenario",
        "",
        "| scenario | unaware: success (no obstacle) | unaware: success | unaware: collision |"
        " aware: success w/o collision | aware: collision |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for n in names:
        r = results.get(n, {})
        free = results.get(n.rsplit("_level_", 1)[0], {}).get("unaware_obstacle_free")
        unaware, aware = r.get("unaware"), r.get("aware")
        lines.append(
            f"| {n} | {_pct(free, 'success')} | {_pct(unaware, 'success')} | "
            f"{_pct(unaware, 'collision')} | {_pct(aware, 'success_without_collision')} | "
            f"{_pct(aware, 'collision')} |"
        )
    payload = {
        "episodes_per_scenario": args.episodes,
        "seconds": timings,
        "mujoco": mujoco.__version__,
        "results": results,
    }
    stem = Path(args.out)
    write_results(stem.name, payload, "\n".join(lines), stem.parent)
    print("\n".join(lines), flush=True)


if __name__ == "__main__":
    main()
