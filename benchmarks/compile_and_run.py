"""Compile time and run time of `jaxsafe.correct` and `jaxsafe.sample` by batch size.

Each configuration runs in its own process under its own time limit, so that one slow
compile cannot take the others with it, and the results are written after every
configuration. Per configuration: seconds to trace and lower, to compile, the first call
and the median of repeated calls (one program), the statuses of the solver's chunks, and
the sampler's share of corrected draws (batch 1 cycles over 16 draws, as
sampler_throughput.py does, so that it times corrections rather than one draw that may
need none). `--settings` runs every configuration once per XLA flag setting
(`NAME=FLAGS`, appended to XLA_FLAGS in that configuration's process; `default` adds none).

  python benchmarks/compile_and_run.py --parts correct sample --batch-sizes 1 1024 8192
  python benchmarks/compile_and_run.py --parts sample --batch-sizes 1 \
      --settings default "graphs_off=--xla_gpu_enable_command_buffer="

The corrections are the solver benchmark's "paper" instances (benchmarks/solver_vs_slsqp.py,
padded to K = 4); the sampler is sampler_throughput.py's (the 4 x 512 MLP field, two
spheres, `method="trajectory"`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS, reached, stage, write_results  # noqa: E402

PARTS = ("correct", "correct_nopolish", "correct_fused", "sample", "sample_nopolish")
# Batch 1 of the sampler cycles over this many draws (keys), one per call.
SINGLE_DRAWS = 16


def _timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def _one(part: str, batch: int) -> dict:
    """Measures one configuration in this process; returns its row."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxsafe

    # correct_fused: the interior point's fused Pallas kernel (jaxsafe.solvers.interior_fused)
    # alone, without fallbacks; on a CPU through Pallas's interpreter.
    polish = not part.endswith(("_nopolish", "_fused"))
    method = jaxsafe.solvers.Interior(kernel="pallas") if part.endswith("_fused") else "auto"
    if part.startswith("correct"):
        import solver_vs_slsqp as bench

        instances = bench.make_instances(max(batch, 256), "paper", seed=0)
        reps = [instances[i % len(instances)] for i in range(batch)]
        b = bench._stack(reps, jnp.float32)
        config = jaxsafe.SafetyConfig(
            semi_axes=jnp.asarray(bench.SEMI_AXES, jnp.float32),
            d_safe=jnp.float32(0.01),
            gamma=jnp.float32(0.5),
        )
        predictor = jaxsafe.SingleIntegrator(dt=0.05, scale=bench.STEP / 0.05)

        def one(actions, p0, centers, radii):
            c = jaxsafe.correct(
                actions,
                p0,
                jaxsafe.Spheres(centers, radii),
                config,
                predictor,
                method=method,
                polish=polish,
            )
            return c.actions, c.status

        fn = jax.jit(jax.vmap(one))
        args = (b["actions"], b["p0"], b["centers"], b["radii"])
        arg_sets = [args]
    else:
        import sampler_throughput as st

        field = st._fields()["mlp_4x512"]

        def one(key):
            s = st.sample_in_setting(field, key, solver_options={"polish": polish})
            return s.actions, s.correction_norm

        fn = jax.jit(jax.vmap(one))
        draws = SINGLE_DRAWS if batch == 1 else 1
        key_sets = jax.random.split(jax.random.key(1), draws * batch).reshape(draws, batch)
        arg_sets = [(k,) for k in key_sets]
        args = arg_sets[0]

    stage("traced inputs ready")
    lowered, lower_s = _timed(fn.lower, *args)
    stage(f"lowered in {lower_s:.1f} s")
    compiled, compile_s = _timed(lowered.compile)
    stage(f"compiled in {compile_s:.1f} s")
    t = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - t
    times = []
    start = time.perf_counter()
    while len(times) < max(3, len(arg_sets)) or (
        time.perf_counter() - start < 1.0 and len(times) < 50
    ):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*arg_sets[len(times) % len(arg_sets)]))
        times.append(time.perf_counter() - t)
    run_s = statistics.median(times)
    row = {
        "part": part,
        "batch": batch,
        "lower_seconds": lower_s,
        "compile_seconds": compile_s,
        "first_call_seconds": first_s,
        "seconds_per_call": run_s,
        "chunks_per_second": batch / run_s,
        "repeats": len(times),
        "draws_timed": len(arg_sets) * batch,
    }
    if part.startswith("correct"):
        status = np.asarray(out[1])
        row["status_counts"] = {
            jaxsafe.Status(int(v)).name: int((status == v).sum()) for v in np.unique(status)
        }
    else:
        norms = np.stack([np.asarray(compiled(*a)[1]) for a in arg_sets])
        row["corrected_share"] = float(np.mean(np.any(norms > 0, axis=-1)))
    return row


def _markdown(rows) -> str:
    lines = [
        "| setting | part | batch | lower s | compile s | first call s | per call ms | chunks/s "
        "| statuses or corrected |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        head = f"| {r['setting']} | {r['part']} | {r['batch']} |"
        if "error" in r:
            lines.append(f"{head} {r['error']} | | | | | |")
            continue
        statuses = ", ".join(f"{k} {v}" for k, v in r.get("status_counts", {}).items())
        if "corrected_share" in r:
            statuses = f"{100 * r['corrected_share']:.0f} % of {r['draws_timed']} corrected"
        lines.append(
            f"{head} {r['lower_seconds']:.1f} | "
            f"{r['compile_seconds']:.1f} | {r['first_call_seconds']:.2f} | "
            f"{1e3 * r['seconds_per_call']:.3g} | {r['chunks_per_second']:,.0f} | {statuses} |"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 1024, 8192])
    parser.add_argument(
        "--timeout", type=float, default=150.0, help="seconds per configuration (its process)"
    )
    parser.add_argument("--tag", default=None, help="results name suffix (default: backend)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument(
        "--settings",
        nargs="+",
        default=["default"],
        help="XLA flag settings, each NAME=FLAGS (appended to XLA_FLAGS) or default",
    )
    parser.add_argument("--note", default="", help="what the record cannot see (shared machine)")
    parser.add_argument("--child", nargs=2, metavar=("PART", "BATCH"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.child:
        print(json.dumps(_one(args.child[0], int(args.child[1]))), flush=True)
        return

    import jax

    tag = args.tag or jax.default_backend()
    settings = []
    for item in args.settings:
        name, _, flags = item.partition("=")
        if name != "default" and not flags:
            parser.error(f"--settings: {item!r} is not NAME=FLAGS")
        settings.append((name, flags))
    rows = []
    combos = [(s, p, b) for p in args.parts for b in args.batch_sizes for s in settings]
    for (setting, flags), part, batch in combos:
        cmd = [sys.executable, __file__, "--child", part, str(batch)]
        env = dict(os.environ)
        env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
        t = time.perf_counter()
        try:
            proc = subprocess.run(
                cmd, capture_output=True, text=True, timeout=args.timeout, env=env
            )
            lines = [x for x in proc.stdout.splitlines() if x.startswith('{"part"')]
            if proc.returncode == 0 and lines:
                row = json.loads(lines[-1])
            else:
                tail = proc.stderr.strip().splitlines()[-1:] or ["no output"]
                row = {"part": part, "batch": batch, "error": f"failed: {tail[0][:120]}"}
        except subprocess.TimeoutExpired as stopped:
            last = reached(stopped.stdout)
            row = {"part": part, "batch": batch, "error": f"over {args.timeout:.0f} s ({last})"}
        row.update(setting=setting, xla_flags=env["XLA_FLAGS"])
        row["wall_seconds"] = time.perf_counter() - t
        rows.append(row)
        print(json.dumps(row), flush=True)
        table = _markdown(rows)
        write_results(
            f"compile_and_run_{tag}",
            {"rows": rows, "timeout_seconds": args.timeout},
            "# Compile and run time by batch size\n\n" + table,
            args.out,
            note=args.note,
        )
    print(table)


if __name__ == "__main__":
    main()
