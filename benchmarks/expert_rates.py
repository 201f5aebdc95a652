"""Success and collision rates of the scripted experts on every scenario.

Three runs, each one vmapped program over scenarios x episodes (all scenarios share one
compiled MJX program):
  * obstacle-unaware expert, obstacle parked out of reach ("obstacle-free"), per task;
  * obstacle-unaware expert with the obstacle, per scenario (its collision share);
  * obstacle-aware expert with the obstacle, per scenario (success without collision).
Writes benchmarks/results/expert_rates.json and .md (machine and versions included).

    python benchmarks/expert_rates.py                  # 50 episodes per scenario
    python benchmarks/expert_rates.py --episodes 8 --scenarios spatial_1_level_I
    python benchmarks/expert_rates.py --episodes 20              # the 2-core CPU
    python benchmarks/expert_rates.py --slots 50                  # a GPU: all at once
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import mujoco

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

import jaxsafe.scenes as scenes  # noqa: E402
from jaxsafe.bench import pool  # noqa: E402
from jaxsafe.scenes.tabletop import experts  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import recorded_provenance, write_results  # noqa: E402


def run(envs, episodes: int, aware: bool, obstacle_free: bool, slots: int = 2) -> dict:
    """Rolls the expert out on `episodes` seeded episodes of every env; per-env arrays.

    An episode pool (`jaxsafe.bench.pool`): `slots` worlds per scenario run its episodes
    back to back, 50 control steps per call of one compiled program (on the 2-core CPU,
    MJX batches of a few hundred worlds stalled in XLA's CPU runtime)."""

    begin, segment = experts.episode(aware, obstacle_free)
    label = ("aware" if aware else "unaware") + (", obstacle-free" if obstacle_free else "")
    out, _ = pool.run(envs, episodes, begin, segment, slots=slots, desc=f"expert ({label})")
    return {
        "success": out["success"],
        "collided": out["collided"],
        "contact": out["robot_contact"],
        "steps": out["steps"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--scenarios", nargs="*", default=None)
    parser.add_argument("--out", default="benchmarks/results/expert_rates")
    parser.add_argument(
        "--slots", type=int, default=2, help="worlds per scenario in the pool (more on a GPU)"
    )
    parser.add_argument(
        "--runs",
        nargs="+",
        choices=("unaware_obstacle_free", "unaware", "aware"),
        default=("unaware_obstacle_free", "unaware", "aware"),
        help="which of the three runs (default all)",
    )
    parser.add_argument(
        "--merge",
        nargs="+",
        default=None,
        metavar="JSON",
        help="write one table from the results files of earlier runs (e.g. a long CPU run "
        "done in parts, --runs at a time) instead of running anything",
    )
    args = parser.parse_args()
    names = args.scenarios or list(scenes.scenarios())
    if args.merge:
        _merge(args, names)
        return
    envs = [scenes.make(n) for n in names]
    results, timings = {}, {}
    level1 = [i for i, n in enumerate(names) if n.endswith("_level_I")]
    runs = (
        ("unaware_obstacle_free", False, True, level1 or list(range(len(names)))),
        ("unaware", False, False, list(range(len(names)))),
        ("aware", True, False, list(range(len(names)))),
    )
    for label, aware, free, which in runs:
        if label not in args.runs:
            continue
        t0 = time.perf_counter()
        out = run([envs[i] for i in which], args.episodes, aware, free, args.slots)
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


def _merge(args, names) -> None:
    results, timings, episodes, sources = {}, {}, set(), []
    for path in args.merge:
        run = json.loads(Path(path).read_text())
        sources.append(
            {"file": str(path), "runs": list(run["seconds"]), **recorded_provenance(run)}
        )
        episodes.add(run["episodes_per_scenario"])
        timings.update(run["seconds"])
        for key, entry in run["results"].items():
            results.setdefault(key, {}).update(entry)
    if len(episodes) != 1:
        raise SystemExit(f"the runs used different episode counts: {sorted(episodes)}")
    args.episodes = episodes.pop()
    _write(args, names, results, timings, {"merged_from": sources})


def _pct(entry: dict | None, field: str) -> str:
    return f"{100 * entry[field]:.0f} %" if entry else "-"


def _write(args, names, results, timings, extra: dict | None = None) -> None:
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
        **(extra or {}),
    }
    stem = Path(args.out)
    write_results(stem.name, payload, "\n".join(lines), stem.parent)
    print("\n".join(lines), flush=True)


if __name__ == "__main__":
    main()
