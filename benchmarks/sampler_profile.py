"""Where the sampler's time goes on a GPU: the device's own work per call, from a trace.

For each program (unguided, `trajectory` with the executed correction's fallbacks, and
without them), `jax.jit(jax.vmap(sample))` in sampler_throughput.py's setting (4 x 512 MLP
field, H = 10, d = 7, N = 10, two obstacles) at one batch size: the median wall time per
call, then a `jax.profiler` trace of a few calls read back through
`jax.profiler.ProfileData`, which gives per call the device's busy time, the number of
kernels and copies it ran, and the kernels that took longest (the fused interior-point
kernel is `jaxsafe_interior_point`). Wall minus busy is what the card spent waiting:
launches, host round trips of loop and branch predicates.

On a CPU the trace has no device plane: the table then holds the wall times alone.

Run from the repository root:
  python3 benchmarks/sampler_profile.py                  # batch 1
  python3 benchmarks/sampler_profile.py --batch 8192 --tag gpu_8192
Writes benchmarks/results/sampler_profile_<tag>.json/.md (--out to change the folder).
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import numpy as np  # noqa: E402
from _common import add_fused_shape_argument, set_fused_shape, write_results  # noqa: E402

PROGRAMS = ("none", "trajectory", "trajectory_no_fallbacks")


def program(field, name):
    import jax
    import sampler_throughput as stp

    method = "none" if name == "none" else "trajectory"
    opts = {"solver_options": {"polish": False}} if name.endswith("no_fallbacks") else {}
    return jax.jit(
        jax.vmap(lambda key: stp._timed_outputs(stp.sample_in_setting(field, key, method, **opts)))
    )


def device_work(trace_dir, calls, top):
    """(busy ms per call, events per call, [(kernel, count per call, us per call)]) from
    the trace's GPU planes; None where the trace has none."""
    import jax

    files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not files:
        return None
    by_name = collections.defaultdict(lambda: [0, 0.0])
    seen = False
    for plane in jax.profiler.ProfileData.from_file(files[0]).planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        seen = True
        for line in plane.lines:
            for ev in line.events:
                by_name[ev.name][0] += 1
                by_name[ev.name][1] += ev.duration_ns
    if not seen:
        return None
    busy = sum(t for _, t in by_name.values()) / calls / 1e6
    events = sum(c for c, _ in by_name.values()) / calls
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
    return busy, events, [(k, c / calls, t / calls / 1e3) for k, (c, t) in ranked]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--programs", nargs="+", default=list(PROGRAMS), choices=PROGRAMS)
    parser.add_argument("--draws", type=int, default=16, help="keys timed in turn")
    parser.add_argument("--traced-calls", type=int, default=4)
    parser.add_argument("--top", type=int, default=12, help="kernels listed per program")
    parser.add_argument("--tag", default=None, help="default: <backend>_<batch>")
    parser.add_argument("--out", default=None)
    add_fused_shape_argument(parser)
    args = parser.parse_args()

    import jax
    import sampler_throughput as stp

    shape = set_fused_shape(args.fused_shape)
    field = stp._fields()["mlp_4x512"]
    keys = [jax.random.split(jax.random.key(i), args.batch) for i in range(args.draws)]
    rows = []
    for name in args.programs:
        fn = program(field, name)
        t = time.perf_counter()
        jax.block_until_ready(fn(keys[0]))
        first = time.perf_counter() - t
        times = []
        for _ in range(4):
            for k in keys:
                t = time.perf_counter()
                jax.block_until_ready(fn(k))
                times.append(time.perf_counter() - t)
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                for k in keys[: args.traced_calls]:
                    jax.block_until_ready(fn(k))
            work = device_work(d, args.traced_calls, args.top)
        row = {"program": name, "wall_ms": 1e3 * float(np.median(times)), "first_call_s": first}
        if work is not None:
            row.update(busy_ms=work[0], events=work[1], kernels=work[2])
        rows.append(row)
        busy = f", busy {work[0]:.3f} ms" if work else ""
        print(f"{name}: {row['wall_ms']:.3f} ms per call{busy}")

    backend = jax.default_backend()
    device = jax.devices()[0].device_kind
    lines = [
        f"# The sampler's time per call at batch {args.batch} ({device})",
        "",
        f"MLP field, 10 Euler steps, median over {args.draws} keys x 4; the device's work from "
        f"a trace of {args.traced_calls} calls; fused kernel's knobs {shape}.",
        "",
        "| program | wall ms per call | device busy ms | kernels and copies per call | "
        "first call s |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        busy = f"{r['busy_ms']:.3f}" if "busy_ms" in r else "-"
        events = f"{r['events']:.0f}" if "events" in r else "-"
        lines.append(
            f"| {r['program']} | {r['wall_ms']:.3f} | {busy} | {events} | {r['first_call_s']:.1f} |"
        )
    for r in rows:
        if r.get("kernels"):
            lines += ["", f"Longest kernels of `{r['program']}`, per call:", ""]
            lines += ["| kernel | count | us |", "| --- | --- | --- |"]
            lines += [f"| `{k[:60]}` | {c:.1f} | {us:.1f} |" for k, c, us in r["kernels"]]
    tag = args.tag or f"{backend}_{args.batch}"
    payload = {"batch": args.batch, "fused_shape": shape, "device": device, "rows": rows}
    write_results(f"sampler_profile_{tag}", payload, "\n".join(lines), args.out)


if __name__ == "__main__":
    main()
