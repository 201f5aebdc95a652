"""Which training recipe makes the tabletop flow policy succeed: train, then roll out.

Each recipe is a set of `TrainConfig` overrides. For each, `trained.train` collects the
obstacle-unaware expert's demonstrations (MJX, obstacle-free) and fits the velocity field;
the policy is then rolled out unguided (`trained.rollout`, method "none") on the
benchmark's seeded obstacle-free episodes 0..E-1 of the 16 tasks, for each `--execute`
(actions run per 10-action chunk). Weights go to `<out>/<recipe>.npz/.json`; results to
`<out>/policy_recipe_<recipe>.json/.md`. `--merge` gathers those files into one table
(benchmarks/results/policy_recipes.md).

One recipe per process, so several can share one GPU (the device call runs them side by
side):

    python benchmarks/policy_recipes.py --recipe drift_clean --slots 16 --out /tmp/r
    python benchmarks/policy_recipes.py --merge /tmp/r
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
from _common import RESULTS, recorded_provenance, write_results  # noqa: I001  (benchmarks/ is the script's directory)

import jaxsafe

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

from jaxsafe.policies import trained  # noqa: E402

# Session 3's recipe, spelled out (TrainConfig's defaults have moved on since).
_V3 = {
    "episodes_per_task": 32,
    "action_noise": 0.3,
    "drift_rate": 0.0,
    "drift_scale": 0.0,
    "clean_windows": False,
}
# name -> (what it tests, TrainConfig overrides)
RECIPES: dict[str, tuple[str, dict]] = {
    "default": ("TrainConfig's defaults (drift bursts, glitches, clean windows, 64 eps)", {}),
    "v3": (
        "session 3's recipe (DART noise 0.3 every step, glitches 0.02, 32 eps/task)",
        _V3,
    ),
    "plain": (
        "no perturbation at all, 32 eps",
        {**_V3, "action_noise": 0.0, "grip_glitch": 0.0},
    ),
    "v3_128": ("session 3's recipe, 128 eps/task", {**_V3, "episodes_per_task": 128}),
    "drift_clean": (
        "drift bursts (rate 0.03, up to 0.5 units) + glitches, clean label windows, 32 eps",
        {"episodes_per_task": 32},
    ),
    "drift_clean_128": ("drift_clean at 128 eps/task", {"episodes_per_task": 128}),
    "drift_128": (
        "drift_clean_128 keeping every window (perturbed ones too)",
        {"episodes_per_task": 128, "clean_windows": False},
    ),
    "drift_clean_128_big": (
        "drift_clean_128, width 512, 40k steps, batch 512",
        {"episodes_per_task": 128, "width": 512, "steps": 40000, "batch_size": 512},
    ),
    "noise_clean_128": (
        "smaller, more frequent drift bursts (rate 0.05, up to 0.3 units), 128 eps",
        {"episodes_per_task": 128, "drift_rate": 0.05, "drift_scale": 0.3},
    ),
}


def run_recipe(args) -> None:
    what, overrides = RECIPES[args.recipe]
    config = dataclasses.replace(trained.TrainConfig(), **overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    policy, meta = trained.train(
        seed=args.seed, config=config, out=out / args.recipe, slots_per_task=args.slots
    )
    train_s = time.perf_counter() - start
    free = [f"{t}_level_I" for t in trained.TASKS]
    evals = {}
    for execute in args.execute:
        t0 = time.perf_counter()
        r = trained.rollout(
            policy,
            free,
            args.episodes,
            True,
            jax.random.PRNGKey(args.eval_seed),
            execute=execute,
            slots=args.slots,
        )
        evals[str(execute)] = {
            "mean_success": float(r["success"].mean()),
            "per_task": {t: float(r["success"][i].mean()) for i, t in enumerate(trained.TASKS)},
            "seconds": time.perf_counter() - t0,
        }
        print(f"{args.recipe} execute {execute}: {100 * evals[str(execute)]['mean_success']:.1f} %")
    d = meta["data"]
    payload = {
        "recipe": args.recipe,
        "what": what,
        "overrides": overrides,
        "seed": args.seed,
        "episodes_per_task_eval": args.episodes,
        "data": {k: v for k, v in d.items() if k != "expert_success_per_task"},
        "final_loss": meta["training"]["final_loss"],
        "train_seconds": train_s,
        "eval": evals,
    }
    lines = [
        f"# Recipe {args.recipe}: {what}",
        "",
        f"{d['samples']} samples ({d.get('samples_trained', d['samples'])} trained on), "
        f"final loss {payload['final_loss']:.4f}, {train_s:.0f} s to collect and train.",
        "",
        "| execute | mean obstacle-free success |",
        "| --- | --- |",
        *(f"| {k} | {100 * v['mean_success']:.1f} % |" for k, v in evals.items()),
    ]
    write_results(f"policy_recipe_{args.recipe}", payload, "\n".join(lines), out)


def merge(folder: Path) -> None:
    runs = [json.loads(p.read_text()) for p in sorted(folder.glob("policy_recipe_*.json"))]
    if not runs:
        raise SystemExit(f"no policy_recipe_*.json under {folder}")
    executes = sorted({k for r in runs for k in r["eval"]}, key=int)
    head = "| recipe | what | samples trained | final loss | " + " | ".join(
        f"success, execute {k}" for k in executes
    )
    lines = [
        "# Training recipes of the tabletop flow policy (unguided, obstacle-free)",
        "",
        f"{runs[0]['episodes_per_task_eval']} seeded episodes per task x 16 tasks per cell; "
        f"training seed {runs[0]['seed']}. `python benchmarks/policy_recipes.py --recipe NAME`.",
        "",
        head + " |",
        "| --- " * (4 + len(executes)) + "|",
    ]
    for r in runs:
        d = r["data"]
        cells = [
            f"{100 * r['eval'][k]['mean_success']:.1f} %" if k in r["eval"] else "-"
            for k in executes
        ]
        lines.append(
            f"| {r['recipe']} | {r['what']} | {d.get('samples_trained', d['samples'])} | "
            f"{r['final_loss']:.4f} | " + " | ".join(cells) + " |"
        )
    best = max(runs, key=lambda r: max(v["mean_success"] for v in r["eval"].values()))
    k_best = max(best["eval"], key=lambda k: best["eval"][k]["mean_success"])
    lines += [
        "",
        f"Per task, best ({best['recipe']}, execute {k_best}):",
        "",
        "| task | success |",
        "| --- | --- |",
        *(f"| {t} | {100 * s:.0f} % |" for t, s in best["eval"][k_best]["per_task"].items()),
    ]
    payload = {"runs": runs, "provenance_of_runs": [recorded_provenance(r) for r in runs]}
    write_results("policy_recipes", payload, "\n".join(lines), RESULTS)
    print("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", choices=sorted(RECIPES))
    parser.add_argument("--merge", type=Path, default=None, help="folder of recipe results")
    parser.add_argument("--episodes", type=int, default=16, help="eval episodes per task")
    parser.add_argument("--execute", type=int, nargs="+", default=[5, 8])
    parser.add_argument("--slots", type=int, default=2, help="worlds per task / scenario")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--eval-seed", type=int, default=0, help="sampler noise seed")
    parser.add_argument("--out", default=str(RESULTS / "policy_recipes"))
    args = parser.parse_args()
    if args.merge is not None:
        merge(args.merge)
    elif args.recipe:
        run_recipe(args)
    else:
        parser.error("give --recipe NAME or --merge FOLDER")


if __name__ == "__main__":
    main()
