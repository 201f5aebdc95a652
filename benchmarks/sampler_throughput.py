"""Throughput of the guided sampler: chunks per second and per-chunk latency.

For every method ("none", "single_step", "posthoc_trajectory", "trajectory", and
"trajectory_full": every step at the full solver budget, guide_iters=None), two velocity
fields (the analytic Gaussian-mixture field, and an MLP of 4 x 512 units with random
weights standing in for a policy network's cost) and batch sizes 1, 64, 1024, 8192, it
times `jax.jit(jax.vmap(jaxsafe.sample))` on the paper's setting (H = 10, d = 7, N = 10
Euler steps, the single integrator, two sphere obstacles ahead of the chunk) after
compilation: the median of repeated calls, each ended by `block_until_ready`. Batch 1 is
the single-chunk latency, taken over 16 draws in turn (a draw the field aims clear of the
obstacles needs no correction and costs only the safety checks, so one draw's time says
little); every row records the share of its draws that were corrected. It also reports
guided / unguided time ratios.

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
from _common import RESULTS, add_fused_shape_argument, set_fused_shape, write_results  # noqa: E402

import jaxsafe  # noqa: E402

jaxsafe.configure_cpu()  # XLA's CPU flags, before JAX starts (docs/cpu.md)
jaxsafe.configure_gpu()  # loops and branches in CUDA graphs (docs/solvers.md)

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


def sample_in_setting(field, key, method="trajectory", **options):
    """`jaxsafe.sample` of one chunk in this benchmark's setting (`_scene()`, H, D, N, a
    zero observation) with `field`; `options` go to `sample` (solver_options, guide_iters).
    Shared by compile_and_run.py and xla_cpu_flags.py, so that all three time one program."""
    obstacles, config, predictor = _scene()
    return jaxsafe.sample(
        field,
        key,
        jnp.zeros((OBS_DIM,)),
        jnp.zeros(3),
        obstacles,
        config,
        predictor,
        method=method,
        num_steps=N,
        horizon=H,
        action_dim=D,
        **options,
    )


# Batch 1 cycles over this many draws (keys), one per call.
SINGLE_DRAWS = 16


def _timed_outputs(sample):
    """What the timed program returns: the chunk and its per-step correction norms (N,),
    from which the share of corrected draws is read without a second program."""
    return sample.actions, sample.correction_norm


def _time(fn, arg_sets, min_repeats=3, min_seconds=1.0, max_repeats=50):
    """Median seconds per call of `fn`, calling it on each of `arg_sets` in turn (at least
    once each), and the number of calls."""
    jax.block_until_ready(fn(*arg_sets[0]))  # warm-up after compilation
    times = []
    start = time.perf_counter()
    min_repeats = max(min_repeats, len(arg_sets))
    while len(times) < min_repeats or time.perf_counter() - start < min_seconds:
        args = arg_sets[len(times) % len(arg_sets)]
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
        if len(times) >= max(max_repeats, len(arg_sets)):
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
    parser.add_argument(
        "--guide-iters",
        default="auto",
        help="guidance budget of the 'trajectory' rows: auto (the solver's default), none "
        "(the full budget) or N iterations",
    )
    parser.add_argument(
        "--interior-kernel",
        choices=["auto", "xla", "pallas"],
        default="auto",
        help="jaxsafe.solvers.Interior(kernel=...) of the corrections (default: auto, the "
        "solver's own choice); xla or pallas implies the interior point",
    )
    parser.add_argument(
        "--no-fallbacks",
        action="store_true",
        help="the executed correction without its fallbacks (solver_options polish=False): "
        "what they cost, set against the default rows",
    )
    add_fused_shape_argument(parser)
    parser.add_argument("--tag", default=None, help="results name suffix (default: backend)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    args.fused_shape = set_fused_shape(args.fused_shape)
    if args.interior_kernel != "auto" and args.solver is not None:
        parser.error("--interior-kernel xla/pallas picks the interior point; drop --solver")
    guide = args.guide_iters
    guide = None if guide == "none" else guide if guide == "auto" else int(guide)

    fields = _fields()
    rows = []
    from tqdm.auto import tqdm  # a runtime dependency

    combos = [(f, m, b) for f in args.fields for m in args.methods for b in args.batch_sizes]
    table = ""
    for field_name, method, batch in tqdm(combos, desc="configurations"):
        field = fields[field_name]

        guide_of = None if method == "trajectory_full" else guide

        def one(key, field=field, method=method, guide_of=guide_of):
            budget = {"guide_iters": guide_of}
            options = {}
            if args.interior_kernel != "auto":
                options["method"] = jaxsafe.solvers.Interior(kernel=args.interior_kernel)
            elif args.solver is not None:
                options["method"] = args.solver
            if args.no_fallbacks:
                options["polish"] = False
            if options:
                budget["solver_options"] = options
            return sample_in_setting(field, key, method.removesuffix("_full"), **budget)

        fn = jax.jit(jax.vmap(lambda key, one=one: _timed_outputs(one(key))))
        draws = SINGLE_DRAWS if batch == 1 else 1
        keys = jax.random.split(jax.random.key(1), draws * batch).reshape(draws, batch)
        t = time.perf_counter()
        fn.lower(keys[0]).compile()
        compile_s = time.perf_counter() - t
        seconds, repeats = _time(fn, [(k,) for k in keys])
        # The timed program's own outputs: (draws, batch, N) correction norms.
        norms = np.stack([np.asarray(fn(k)[1]) for k in keys])
        corrected = float(np.mean(np.any(norms > 0, axis=-1)))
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
                "draws_timed": draws * batch,
                "corrected_share": corrected,
                "guide_iters": guide_of,
            }
        )

        tqdm.write(
            f"{field_name} {method} batch {batch}: {batch / seconds:,.0f}/s, "
            f"{1e3 * seconds / batch:.3g} ms per chunk (compile {compile_s:.0f} s)"
        )
        # Written after every configuration: a run stopped at a time limit keeps its rows.
        table = _report(rows, args)
    print(table)


def _report(rows, args) -> str:
    """Ratios to unguided, the markdown table (a cell not measured yet: "-"), and the
    results files; returns the table."""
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
                r = next(
                    (x for x in rows if (x["field"], x["method"], x["batch"]) == (f, m, b)), None
                )
                if r is None:
                    cells.append("-")
                    continue
                ratio = f" ({r['ratio_to_unguided']:.1f}x)" if r["ratio_to_unguided"] else ""
                share = f", {100 * r['corrected_share']:.0f} % corrected" if m != "none" else ""
                cells.append(
                    f"{r['chunks_per_second']:,.0f}/s, {r['latency_ms_per_chunk']:.3g} ms"
                    f"{ratio}{share}"
                )
            lines.append(f"| {f} | {m} | {' | '.join(cells)} |")
    table = (
        f"Chunks per second, per-chunk latency, (in brackets) time relative to unguided and "
        f"the share of draws whose chunk was corrected at some Euler step, on {backend}, "
        f"corrections by the {args.solver or 'default'} solver, interior-point kernel "
        f"{args.interior_kernel}, fused kernel's knobs (rows x warps x row trips x point "
        f"trips) {args.fused_shape}, "
        f"{'without' if args.no_fallbacks else 'with'} the fallbacks (guidance budget of the "
        f"trajectory rows: {args.guide_iters}); batch 1 over "
        f"{SINGLE_DRAWS} draws in turn:\n\n" + "\n".join(lines)
    )
    write_results(
        f"sampler_throughput_{tag}",
        {
            "setting": {
                "H": H,
                "d": D,
                "num_steps": N,
                "K": 2,
                "solver": args.solver or "default",
                "interior_kernel": args.interior_kernel,
                "fused_shape": args.fused_shape,
                "fallbacks": not args.no_fallbacks,
                "guide_iters": args.guide_iters,
            },
            "rows": rows,
        },
        table,
        args.out,
    )
    return table


if __name__ == "__main__":
    main()
