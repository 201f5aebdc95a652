"""The interior point's two kernels (`Interior.kernel`) by batch size: where a solve's time goes.

For each configuration (kernel, fallbacks on or off, batch size), `jit(vmap(correct))` on the
solver benchmark's paper instances (float32, every instance padded to K = 4; see
solver_vs_slsqp.py), timed after compilation: milliseconds per batch, chunks per second, and
the iterations of its lanes (mean, 99th percentile, largest). A lane-per-thread kernel such
as the fused one takes as long as its slowest lane, so the time per iteration of the
largest count is the number to compare across batch sizes: flat while the card has room,
rising once the lanes' working sets no longer fit its caches.

--fused-shapes sweeps the fused kernel's tile settings (`interior_fused.ROW_TILE` rows per
tile of the row sweeps, `interior_fused.NUM_WARPS` warps per program), e.g. 32x1 32x4: each
shape is set on the module before its configurations are traced.

Run from the repository root (a GPU for the fused kernel; on a CPU it runs in Pallas's
interpreter, for a check of the script only):
  python benchmarks/interior_kernels.py --kernels pallas xla --batch-sizes 256 2048 8192
Writes benchmarks/results/interior_kernels_<backend>.json/.md (--out to change); the table
is rewritten after every configuration, so a run stopped at its time limit keeps the rows
it finished.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import set_fused_shape, write_results  # noqa: E402
from solver_vs_slsqp import (  # noqa: E402
    SETTINGS,
    _solver,
    batch_args,
    make_instances,
    seconds_per_call,
)


def _timed(fn, args, min_time, rounds):
    """Median seconds per call over `rounds` timings of at least `min_time` each."""
    return float(np.median([seconds_per_call(fn, args, min_time) for _ in range(rounds)]))


def _row(kernel, polish, batch, instances, setting, min_time, rounds):
    import jax
    import jax.numpy as jnp

    from jaxsafe.solvers import Status

    cfg = SETTINGS[setting]
    variant = {"xla": "interior-xla", "pallas": "interior-pallas"}[kernel]
    fn = _solver(variant, cfg["gamma"], cfg["d_safe"], jnp.float32, polish=polish)
    args = batch_args(instances, batch, jnp.float32)
    t = time.perf_counter()
    res = jax.block_until_ready(fn(*args))
    first_s = time.perf_counter() - t
    seconds = _timed(fn, args, min_time, rounds)
    iters = np.asarray(res.iterations)
    status = np.asarray(res.status)
    max_iters = int(iters.max())
    return dict(
        kernel=kernel,
        fallbacks=polish,
        batch=batch,
        first_call_s=round(first_s, 1),
        ms_per_batch=seconds * 1e3,
        chunks_per_s=batch / seconds,
        iters_mean=float(iters.mean()),
        iters_p99=float(np.percentile(iters, 99)),
        iters_max=max_iters,
        us_per_max_iteration=seconds * 1e6 / max(max_iters, 1),
        statuses={s.name: int((status == s.value).sum()) for s in Status},
    )


def _markdown(rows, device):
    lines = [
        f"# The interior point's kernels by batch size ({device})",
        "",
        "| kernel | rows x warps | fallbacks | batch | ms / batch | chunks/s "
        "| iterations mean / p99 / max | us per iteration of the slowest lane | first call s "
        "| statuses |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        st = ", ".join(f"{k} {v}" for k, v in r["statuses"].items() if v)
        lines.append(
            f"| {r['kernel']} | {r.get('fused_shape', '-')} "
            f"| {'on' if r['fallbacks'] else 'off'} | {r['batch']} "
            f"| {r['ms_per_batch']:.2f} | {r['chunks_per_s']:,.0f} "
            f"| {r['iters_mean']:.1f} / {r['iters_p99']:.0f} / {r['iters_max']} "
            f"| {r['us_per_max_iteration']:.1f} | {r['first_call_s']} | {st} |"
        )
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--kernels", nargs="+", default=["pallas", "xla"], choices=["pallas", "xla"]
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 2048, 8192])
    parser.add_argument(
        "--fallbacks",
        nargs="+",
        default=["off", "on"],
        choices=["off", "on"],
        help="time with the fallbacks off (the kernel's own iterations), on (the default), or both",
    )
    parser.add_argument(
        "--fused-shapes",
        nargs="+",
        default=None,
        help="ROWSxWARPS settings of the fused kernel to sweep (default: the module's)",
    )
    parser.add_argument("--setting", default="paper", choices=list(SETTINGS))
    parser.add_argument("--instances", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per timing")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=None, help="output stem (default: results/..._<backend>)")
    parser.add_argument("--note", default="")
    args = parser.parse_args(argv)
    import jaxsafe

    jaxsafe.configure_gpu()  # loops and branches in CUDA graphs (docs/solvers.md)
    import jax

    backend = jax.default_backend()
    device = jax.devices()[0].device_kind
    here = os.path.dirname(os.path.abspath(__file__))
    stem = args.out or os.path.join(here, "results", f"interior_kernels_{backend}")
    instances = make_instances(args.instances, args.setting, args.seed)
    default_shape = set_fused_shape(None)
    runs = [
        (kernel, shape)
        for kernel in args.kernels
        for shape in (args.fused_shapes or [default_shape] if kernel == "pallas" else [None])
    ]
    rows = []
    for kernel, shape in runs:
        if shape:
            set_fused_shape(shape)
        for fallbacks in args.fallbacks:
            for batch in args.batch_sizes:
                row = _row(
                    kernel,
                    fallbacks == "on",
                    batch,
                    instances,
                    args.setting,
                    args.min_time,
                    args.rounds,
                )
                row["fused_shape"] = shape or "-"
                rows.append(row)
                print(_markdown(rows[-1:], device).splitlines()[-1], flush=True)
                write_results(
                    os.path.basename(stem),
                    dict(args=vars(args), device=device, rows=rows),
                    _markdown(rows, device),
                    out_dir=os.path.dirname(stem) or ".",
                    note=args.note,
                )


if __name__ == "__main__":
    main()
