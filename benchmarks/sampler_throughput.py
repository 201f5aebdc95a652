"""Throughput of the guided sampler: chunks per second and per-chunk latency.

For every method ("none", "single_step", "posthoc_trajectory", "trajectory", and
"trajectory_full": every step at the full solver budget, guide_iters=None), two velocity
fields (the analytic Gaussian-mixture field, and an MLP of 4 x 512 units with random
weights standing in for a policy network's cost) and batch sizes 1, 64, 1024, 8192, it
times `jax.jit(jax.vmap(jaxsafe.sample))` on the paper's setting (H = 10, d = 7, N = 10
Euler steps, the single integrator, two sphere obstacles ahead of the chunk) after
compilation: the median of repeated calls, each ended by `block_until_ready`. Batch 1 is
the single-chunk latency. It also reports guided / unguided time ratios.

    python benchmarks/sampler_throughput.py                     # this machine
    python benchmarks/sampler_throughput.py --batch-sizes 1 64 1024 8192 --tag gpu

Writes benchmarks/results/sampler_throughput_<backend>.{json,md}.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, write_results  # noqa: E402

import jaxsafe  # noqa: E402

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)

from jaxsafe import policies  # noqa: E402

H, D, N, OBS_DIM = 10, 7, 10, 16
# Rows: sampler methods, plus "trajectory_full", the paper's method with the full solver
# budget at every Euler step (guide_iters=None) instead of the default guidance budget.
METHODS = ("none", "single_step", "posthoc_trajectory", "trajectory", "trajectory_full")


def _scene():
    obstacles = jaxsafe.Spheres([[0.12, 0.02, 0.0], [0.05, 0.2, 0.05]], [0.04, 0.05])
    return obstacles, jaxsafe.SafetyConfig(), jaxsafe.SingleIntegrator()


def _fields():
    means = np.zeros((3, H, D))
    means[0, :, 0] = 1.2  # straight at the first obstacle
    means[1, :, :2] = (1.0, 0.5)
    means[2, :, :2] = (1.0, -0.5)
    mixture = policies.GaussianMixture(
        jnp.asarray(means, jnp.float32),
        jnp.full((3,), 0.2),
        jnp.log(jnp.asarray([0.5, 0.25, 0.25])),
    )

    def analytic(x, tau, obs):
        return policies.gaussian_mixture_velocity(x, tau, mixture)

    params = policies.init_mlp(jax.random.key(0), H, D, OBS_DIM, width=512, depth=4)

    def mlp(x, tau, obs):
        return policies.mlp_velocity(params, x, tau, obs)

    return {"analytic": analytic, "mlp_4x512": mlp}


def _time(fn, args, min_repeats=3, min_seconds=1.0):
    jax.block_until_ready(fn(*args))  # warm-up after compilation
    times = []
    start = time.perf_counter()
    while len(times) < min_repeats or time.perf_counter() - start < min_seconds:
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
        if len(times) >= 50:
            break
    return statistics.median(times), len(times)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 8192])
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument("--fields", nargs="+", default=["analytic", "mlp_4x512"])
    parser.add_argument(
        "--solver",
        default=None,
        help="jaxsafe.correct method of the corrections (default: the sampler's own)",
    )
    parser.add_argument("--tag", default=None, help="results name suffix (default: backend)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    obstacles, config, predictor = _scene()
    fields = _fields()
    obs = jnp.zeros((OBS_DIM,))
    p0 = jnp.zeros(3)
    rows = []
    from tqdm.auto import tqdm  # a runtime dependency

    combos = [(f, m, b) for f in args.fields for m in args.methods for b in args.batch_sizes]
    for field_name, method, batch in tqdm(combos, desc="configurations"):
        field = fields[field_name]

        def one(key, field=field, method=method):
            budget = {"guide_iters": None} if method == "trajectory_full" else {}
            if args.solver is not None:
                budget["solver_options"] = {"method": args.solver}
            return jaxsafe.sample(
                field,
                key,
                obs,
                p0,
                obstacles,
                config,
                predictor,
                method=method.removesuffix("_full"),
                num_steps=N,
                horizon=H,
                action_dim=D,
                **budget,
            ).actions

        fn = jax.jit(jax.vmap(one))
        keys = jax.random.split(jax.random.key(1), batch)
        t = time.perf_counter()
        fn.lower(keys).compile()
        compile_s = time.perf_counter() - t
        seconds, repeats = _time(fn, (keys,))
        rows.append(
            {
                "field": field_name,
                "method": method,
                "batch": batch,
                "seconds_per_call": seconds,
                "chunks_per_second": batch / seconds,
                "latency_ms_per_chunk": 1e3 * seconds / batch,
                "compile_seconds": compile_s,
                "repeats": repeats,
            }
        )

    base = {(r["field"], r["batch"]): r["seconds_per_call"] for r in rows if r["method"] == "none"}
    for r in rows:
        ref = base.get((r["field"], r["batch"]))
        r["ratio_to_unguided"] = r["seconds_per_call"] / ref if ref else None

    backend = jax.default_backend()
    tag = args.tag or backend
    lines = [
        f"| field | method | {' | '.join(f'batch {b}' for b in args.batch_sizes)} |",
        "| --- | --- | " + " | ".join("---" for _ in args.batch_sizes) + " |",
    ]
    for f in args.fields:
        for m in args.methods:
            cells = []
            for b in args.batch_sizes:
                r = next(x for x in rows if (x["field"], x["method"], x["batch"]) == (f, m, b))
                ratio = f" ({r['ratio_to_unguided']:.1f}x)" if r["ratio_to_unguided"] else ""
                cells.append(
                    f"{r['chunks_per_second']:,.0f}/s, {r['latency_ms_per_chunk']:.3g} ms{ratio}"
                )
            lines.append(f"| {f} | {m} | {' | '.join(cells)} |")
    table = (
        f"Chunks per second, per-chunk latency and (in brackets) time relative to unguided, "
        f"on {backend}, corrections by the {args.solver or 'default'} solver:\n\n"
        + "\n".join(lines)
    )
    write_results(
        f"sampler_throughput_{tag}",
        {
            "setting": {"H": H, "d": D, "num_steps": N, "K": 2, "solver": args.solver or "default"},
            "rows": rows,
        },
        table,
        args.out,
    )
    print(table)


if __name__ == "__main__":
    main()
