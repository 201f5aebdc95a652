"""jaxsafe.correct against scipy SLSQP on the paper's problem (eq. 10), and its throughput.

Instances: H = 10 actions of dimension 7, K = 1-4 sphere obstacles, the single-integrator
predictor, chunks heading into the first obstacle (the others scattered along the path),
p_0 outside every margin (B_0 > 0). Two settings:
  paper  semi-axes (0.06, 0.12, 0.11) m, d_safe 0.01 m, gamma 0.9, 0.01 m per unit per step,
         speeds 0.5-1.5 units (the normalised action space of pi0.5-LIBERO)
  hard   gamma 0.2 (a much tighter chain), speeds 1.5-3 units, obstacles closer
Reference: SLSQP with analytic Jacobians (the authors' settings: maxiter 50, ftol 1e-8) from
delta = 0, and the best of that and 4 random starts ("best-of-starts").
Throughput: jit(vmap(correct)) at each batch size, every instance padded to K = 4 (dummy
obstacles 100 m away), against SLSQP's one-by-one rate on the same machine (BLAS threads 1).
With --host-devices N the CPU is split into N XLA devices and each batch is sharded over
them (one per core: XLA runs one device's elementwise loops on one thread).

Run from the repository root:
  python benchmarks/solver_vs_slsqp.py                       # CPU: writes *_cpu.json/.md
  python benchmarks/solver_vs_slsqp.py --batch-sizes 1 64 1024 8192 65536   # e.g. on a GPU
  python benchmarks/solver_vs_slsqp.py --host-devices 2 --out ...            # both CPU cores
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

# SLSQP solves 30-variable problems: BLAS threads only contend (measured ~5x slower with the
# default thread pool on the shared 2-core CPU). Set before numpy loads OpenBLAS.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import add_fused_shape_argument, set_fused_shape, write_results  # noqa: E402

SETTINGS = {
    "paper": dict(gamma=0.9, d_safe=0.01, speed=(0.5, 1.5), clearance=(0.005, 0.06)),
    "hard": dict(gamma=0.2, d_safe=0.01, speed=(1.5, 3.0), clearance=(0.0, 0.04)),
}
SEMI_AXES = np.array([0.06, 0.12, 0.11])
STEP = 0.01  # metres per unit per step: dt 0.05 s x scale 0.2 (the paper's released code)
H, D = 10, 7


# ----------------------------------------------------------------------------------------
# Instances and the numpy reference (analytic Jacobians).


def _approx_distance(p, c, rho):
    """Paper eqs. 4-6 (as simplified in jaxsafe.geometry): (..., 3) p, c -> (...)."""
    v = c - p
    s = np.linalg.norm(v, axis=-1)
    t = np.linalg.norm(v / SEMI_AXES, axis=-1)
    return s - s / t - rho


def _approx_distance_grad_p(p, c):
    v = c - p
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    t = np.linalg.norm(v / SEMI_AXES, axis=-1, keepdims=True)
    dv = v / s * (1.0 - 1.0 / t) + s * v / (SEMI_AXES**2 * t**3)
    return -dv


def make_instances(n, setting, seed):
    """n instances: dicts with actions (H, D), p0 (3,), centers (K, 3), radii (K,)."""
    cfg = SETTINGS[setting]
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        k = int(rng.integers(1, 5))
        p0 = rng.uniform(-0.3, 0.3, 3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        speed = rng.uniform(*cfg["speed"])
        actions = rng.normal(0.0, 0.3, (H, D))
        actions[:, :3] = speed * u + rng.normal(0.0, 0.15 * speed, (H, 3))
        path = p0 + STEP * np.cumsum(actions[:, :3], axis=0)
        radii = rng.uniform(0.02, 0.06, k)
        centers = np.empty((k, 3))
        # The first obstacle straight ahead, its surface `clearance` beyond the margin.
        extent = 1.0 / np.linalg.norm(u / SEMI_AXES)
        ahead = extent + radii[0] + cfg["d_safe"] + rng.uniform(*cfg["clearance"])
        centers[0] = p0 + ahead * u + rng.normal(0.0, 0.01, 3)
        for i in range(1, k):
            centers[i] = path[rng.integers(H)] + rng.normal(0.0, 0.08, 3)
        b0 = _approx_distance(p0[None], centers, radii) - cfg["d_safe"]
        if np.min(b0) <= 1e-3:
            continue  # p0 must start outside every margin
        out.append(dict(actions=actions, p0=p0, centers=centers, radii=radii))
    return out


def residuals_np(delta, inst, gamma, d_safe):
    """(H*K,) residuals B_j - (1-gamma) B_{j-1} of actions + delta (flat (3H,))."""
    a = inst["actions"][:, :3] + delta.reshape(H, 3)
    pos = inst["p0"] + STEP * np.concatenate([np.zeros((1, 3)), np.cumsum(a, axis=0)])
    b = _approx_distance(pos[:, None], inst["centers"][None], inst["radii"][None]) - d_safe
    return (b[1:] - (1.0 - gamma) * b[:-1]).reshape(-1)


def jacobian_np(delta, inst, gamma):
    """(H*K, 3H) analytic Jacobian of `residuals_np`."""
    a = inst["actions"][:, :3] + delta.reshape(H, 3)
    pos = inst["p0"] + STEP * np.concatenate([np.zeros((1, 3)), np.cumsum(a, axis=0)])
    k = inst["radii"].shape[0]
    grad = _approx_distance_grad_p(pos[:, None], inst["centers"][None])  # (H+1, K, 3)
    # dp_j/d delta_i = STEP * I for i < j.
    lower = np.tril(np.ones((H + 1, H)), -1)  # (H+1, H): 1 where i < j
    jb = STEP * grad[:, :, None, :] * lower[:, None, :, None]  # (H+1, K, H, 3)
    jr = jb[1:] - (1.0 - gamma) * jb[:-1]
    return jr.reshape(H * k, 3 * H)


def slsqp(inst, gamma, d_safe, x0=None, maxiter=50, ftol=1e-8):
    """SLSQP with analytic Jacobians; returns (delta (3H,), success, nit)."""
    from scipy.optimize import minimize

    x0 = np.zeros(3 * H) if x0 is None else x0
    res = minimize(
        lambda x: x @ x,
        x0,
        jac=lambda x: 2.0 * x,
        method="SLSQP",
        constraints=[
            dict(
                type="ineq",
                fun=lambda x: residuals_np(x, inst, gamma, d_safe),
                jac=lambda x: jacobian_np(x, inst, gamma),
            )
        ],
        options=dict(maxiter=maxiter, ftol=ftol),
    )
    return res.x, bool(res.success), int(res.nit)


def violation_np(delta, inst, gamma, d_safe):
    return float(max(0.0, -np.min(residuals_np(delta, inst, gamma, d_safe))))


# ----------------------------------------------------------------------------------------
# The benchmark.


K_MAX = 4


def _stack(instances, dtype):
    """Stacks instances, padding every one to K_MAX obstacles with dummies 100 m away (their
    constraints are never active, so the solution is unchanged; the solver does the K = 4
    work for every instance, a conservative measure of its throughput)."""
    import jax.numpy as jnp

    out = {key: [] for key in ("actions", "p0", "centers", "radii")}
    for inst in instances:
        k = inst["radii"].shape[0]
        pad = K_MAX - k
        out["actions"].append(inst["actions"])
        out["p0"].append(inst["p0"])
        out["centers"].append(
            np.concatenate([inst["centers"], inst["p0"] + np.full((pad, 3), 100.0)])
        )
        out["radii"].append(np.concatenate([inst["radii"], np.full(pad, 0.01)]))
    return {key: jnp.asarray(np.stack(v), dtype) for key, v in out.items()}


# Benchmarked variants: name -> (method, options of its options object).
VARIANTS = {
    "auto": ("auto", {}),
    "sqp": ("sqp", {}),
    "sqp-euclid": ("sqp", {"curvature": False}),
    "auglag": ("auglag", {}),
    "interior": ("interior", {}),
    # The interior point's two kernels (`Interior.kernel`): XLA's while loop (the CPU's) and
    # the fused Pallas one (the GPU's; jaxsafe.solvers.interior_fused).
    "interior-xla": ("interior", {"kernel": "xla"}),
    "interior-pallas": ("interior", {"kernel": "pallas"}),
    # The interior point at a smaller budget: what the default's 30 iterations buy.
    "interior-budget20": ("interior", {"max_iters": 20}),
}


def _solver(method, gamma, d_safe, dtype, max_iters=None, polish=True):
    import jax
    import jax.numpy as jnp

    import jaxsafe

    config = jaxsafe.SafetyConfig(
        semi_axes=jnp.asarray(SEMI_AXES, dtype),
        d_safe=jnp.asarray(d_safe, dtype),
        gamma=jnp.asarray(gamma, dtype),
    )
    predictor = jaxsafe.SingleIntegrator(
        dt=jnp.asarray(0.05, dtype), scale=jnp.asarray(STEP / 0.05, dtype)
    )

    name, fields = VARIANTS[method]
    variant = jaxsafe.solvers.resolve_method(name, predictor)
    if fields:
        variant = dataclasses.replace(variant, **fields)

    def one(actions, p0, centers, radii):
        return jaxsafe.correct(
            actions,
            p0,
            jaxsafe.Spheres(centers, radii),
            config,
            predictor,
            method=variant,
            max_iters=max_iters,
            polish=polish,
        )

    batched = jax.vmap(one)
    devices = jax.devices()
    if len(devices) == 1:
        return jax.jit(batched)
    # Several (host) devices: each solves its share of the batch (shard_map; the solver's
    # lanes are independent, so no device waits on another's), batches the devices do not
    # divide on the first device alone.
    from jax.sharding import Mesh, PartitionSpec

    spec = PartitionSpec("b")
    sharded = jax.jit(
        jax.shard_map(
            batched,
            mesh=Mesh(np.array(devices), ("b",)),
            in_specs=spec,
            out_specs=spec,
            check_vma=False,
        )
    )
    plain = jax.jit(batched)

    def fn(*args):
        return (sharded if args[0].shape[0] % len(devices) == 0 else plain)(*args)

    return fn


def _solve_all(fn, instances, dtype):
    """Runs `fn` on all instances as one batch; returns per-instance numpy results."""
    batch = _stack(instances, dtype)
    res = fn(batch["actions"], batch["p0"], batch["centers"], batch["radii"])
    res = {f: np.asarray(getattr(res, f)) for f in res._fields}
    return [{f: v[i] for f, v in res.items()} for i in range(len(instances))]


def _slsqp_rate(instances, gamma, d_safe):
    """SLSQP's instances per second, one by one from zero (one timing)."""
    t0 = time.perf_counter()
    for inst in instances:
        slsqp(inst, gamma, d_safe)
    return len(instances) / (time.perf_counter() - t0)


def _throughput(fn, instances, batch, dtype, min_time=1.0):
    """Instances per second at `batch` (instances tiled to fill it), excluding compilation."""
    import jax

    args = batch_args(instances, batch, dtype)
    jax.block_until_ready(fn(*args))  # compile
    return batch / seconds_per_call(fn, args, min_time)


def batch_args(instances, batch, dtype):
    """`fn`'s arguments (actions, p0, centers, radii) for `batch` chunks: the instances
    tiled to fill it, stacked and padded to K_MAX obstacles."""
    b = _stack([instances[i % len(instances)] for i in range(batch)], dtype)
    return b["actions"], b["p0"], b["centers"], b["radii"]


def seconds_per_call(fn, args, min_time=1.0):
    """Mean seconds per call of `fn(*args)` (compiled already) over at least `min_time`
    seconds and two calls."""
    import jax

    calls, start = 0, time.perf_counter()
    while True:
        jax.block_until_ready(fn(*args))
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_time and calls >= 2:
            return elapsed / calls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--instances", type=int, default=1000)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 8192])
    parser.add_argument("--methods", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS))
    parser.add_argument(
        "--throughput-settings", nargs="+", default=["paper"], help="settings timed"
    )
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    parser.add_argument("--max-iters", type=int, default=None, help="default: the library's")
    parser.add_argument("--starts", type=int, default=4, help="random SLSQP starts beyond 0")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-time", type=float, default=1.0, help="seconds per timing")
    parser.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="timings of SLSQP and of each batch size; the tables give their medians and the "
        "speed-up's range over the rounds",
    )
    parser.add_argument("--out", default=None, help="output stem (default: results/..._<backend>)")
    parser.add_argument(
        "--note", default="", help="what else ran on the machine (recorded with the results)"
    )
    parser.add_argument(
        "--host-devices",
        type=int,
        default=1,
        help="CPU: split the host into this many XLA devices and shard each batch over them "
        "(shard_map), one per core",
    )
    add_fused_shape_argument(parser)
    args = parser.parse_args(argv)
    import jaxsafe

    jaxsafe.configure_gpu()  # loops and branches in CUDA graphs (docs/solvers.md)
    if args.host_devices > 1:
        # Must be set before jax starts its backend.
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "")
            + f" --xla_force_host_platform_device_count={args.host_devices}"
        ).strip()

    import jax

    if "float64" in args.dtypes:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from tqdm import tqdm

    backend = jax.default_backend()
    here = os.path.dirname(os.path.abspath(__file__))
    stem = args.out or os.path.join(here, "results", f"solver_vs_slsqp_{backend}")
    report = dict(args=vars(args), fused_shape=set_fused_shape(args.fused_shape), settings={})

    for setting in args.settings:
        cfg = SETTINGS[setting]
        gamma, d_safe = cfg["gamma"], cfg["d_safe"]
        instances = make_instances(args.instances, setting, args.seed)
        rng = np.random.default_rng(args.seed + 1)
        ref, best, ref_time, ref_nit = [], [], 0.0, []
        for inst in tqdm(instances, desc=f"SLSQP ({setting})"):
            t0 = time.perf_counter()
            x, ok, nit = slsqp(inst, gamma, d_safe)
            ref_time += time.perf_counter() - t0
            feas = violation_np(x, inst, gamma, d_safe) <= 1e-6
            ref.append(dict(obj=float(x @ x), solved=ok and feas, nit=nit))
            ref_nit.append(nit)
            cands = [float(x @ x)] if feas else []
            scale = max(np.linalg.norm(x) / np.sqrt(3 * H), 0.1)
            for _ in range(args.starts):
                xs, _, _ = slsqp(inst, gamma, d_safe, x0=rng.normal(0.0, scale, 3 * H))
                if violation_np(xs, inst, gamma, d_safe) <= 1e-6:
                    cands.append(float(xs @ xs))
            best.append(min(cands) if cands else np.inf)
        # The machine's speed drifts by up to 2x over seconds (docs/solvers.md), so one
        # timing of either side is not a ratio to quote: each round of ours below is paired
        # with a timing of the reference (from zero, as the first) just before it.
        ref_rates = [len(instances) / ref_time]
        if setting not in args.throughput_settings:
            ref_rates += [_slsqp_rate(instances, gamma, d_safe) for _ in range(args.rounds - 1)]
        solved = np.array([r["solved"] for r in ref])
        ref_obj = np.array([r["obj"] for r in ref])
        best = np.array(best)
        entry = dict(
            slsqp=dict(
                solved=float(solved.mean()),
                nit_median=float(np.median(ref_nit)),
            ),
            methods={},
        )
        for method in args.methods:
            for dtype_name in args.dtypes:
                dtype = jnp.dtype(dtype_name)
                fn = _solver(method, gamma, d_safe, dtype, args.max_iters)
                res = _solve_all(fn, instances, dtype)
                # Feasibility and objective re-evaluated in float64 numpy (independent code).
                delta = [np.asarray(r["delta"], np.float64).reshape(-1) for r in res]
                viol = np.array(
                    [
                        violation_np(d, i, gamma, d_safe)
                        for d, i in zip(delta, instances, strict=True)
                    ]
                )
                obj = np.array([d @ d for d in delta])
                feas_tol = 1e-6 if dtype_name == "float64" else 1e-4
                safe0 = ref_obj <= 0.0
                ratio = np.where(
                    safe0, np.where(obj <= 0.0, 1.0, np.inf), obj / np.maximum(ref_obj, 1e-300)
                )
                ratio_best = np.where(
                    best <= 0.0, np.where(obj <= 0.0, 1.0, np.inf), obj / np.maximum(best, 1e-300)
                )
                s = solved
                row = dict(
                    feasible_on_solved=float(np.mean(viol[s] <= feas_tol)),
                    feas_tol_m=feas_tol,
                    max_violation_m=float(viol.max()),
                    obj_le_1p01_slsqp=float(np.mean(ratio[s] <= 1.01)),
                    obj_le_1p02_best=float(np.mean(ratio_best[s & np.isfinite(best)] <= 1.02)),
                    obj_ratio_median=float(np.median(ratio[s])),
                    obj_ratio_p99=float(np.quantile(ratio[s], 0.99)),
                    converged=float(np.mean([r["converged"] for r in res])),
                    status_counts=np.bincount(
                        [int(r["status"]) for r in res], minlength=5
                    ).tolist(),
                    iterations_median=float(np.median([r["iterations"] for r in res])),
                    throughput={},
                )
                for bs in args.batch_sizes if setting in args.throughput_settings else []:
                    rates, ratios = [], []
                    for _ in range(args.rounds):
                        ref_now = _slsqp_rate(instances, gamma, d_safe)
                        rates.append(_throughput(fn, instances, bs, dtype, args.min_time))
                        ref_rates.append(ref_now)
                        ratios.append(rates[-1] / ref_now)
                    row["throughput"][str(bs)] = dict(
                        per_s=float(np.median(rates)),
                        per_s_rounds=rates,
                        speedup_vs_slsqp=float(np.median(ratios)),
                        speedup_rounds=ratios,
                        speedup_range=[min(ratios), max(ratios)],
                    )
                    print(
                        f"{setting} {method} {dtype_name} batch {bs}: {np.median(rates):,.0f}/s",
                        flush=True,
                    )
                entry["methods"][f"{method}/{dtype_name}"] = row
                print(
                    setting,
                    method,
                    dtype_name,
                    json.dumps({k: v for k, v in row.items() if k != "throughput"}),
                    flush=True,
                )
        ref_rate = float(np.median(ref_rates))
        entry["slsqp"].update(
            rate_per_s=ref_rate, rate_per_s_rounds=ref_rates, ms_per_solve=1e3 / ref_rate
        )
        report["settings"][setting] = entry

    path = write_results(
        os.path.basename(stem),
        report,
        _markdown(report, args.batch_sizes),
        os.path.dirname(stem) or ".",
        note=args.note,
    )
    print(path.with_suffix(".md").read_text())


def _rate_cell(c):
    """'rate (ratio x)', with the ratio's range over the rounds when there were several."""
    text = f"{c['per_s']:,.0f} ({c['speedup_vs_slsqp']:.1f}x"
    lo_hi = c.get("speedup_range")
    if lo_hi and len(c.get("per_s_rounds", ())) > 1:
        text += f"; {lo_hi[0]:.0f}-{lo_hi[1]:.0f}x"
    return text + ")"


def _markdown(report, batch_sizes):
    lines = []
    rounds = report["args"].get("rounds", 1)
    if rounds > 1:
        lines.append(
            f"Rates are medians of {rounds} timings; SLSQP's is the median of all its timings. "
            "Each of our timings is paired with an SLSQP timing just before it: the ratio is "
            "the median of the paired ratios, the range their spread.\n"
        )
    cols = " | ".join(f"batch {b} /s (x SLSQP)" for b in batch_sizes)
    lines.append(
        f"| setting | solver | feasible | obj <= 1.01 SLSQP | obj <= 1.02 best | median ratio "
        f"| converged | iters | {cols} |"
    )
    lines.append("|" + " --- |" * (8 + len(batch_sizes)))
    for setting, entry in report["settings"].items():
        s = entry["slsqp"]
        lines.append(
            f"| {setting} | SLSQP (analytic Jacobians) | {s['solved']:.1%} solved | - | - | 1 | - "
            f"| {s['nit_median']:.0f} | {s['rate_per_s']:,.0f}/s one by one "
            f"({s['ms_per_solve']:.2f} ms)" + " |" * len(batch_sizes)
        )
        for name, r in entry["methods"].items():
            cells = [r["throughput"].get(str(b)) for b in batch_sizes]
            tp = " | ".join(_rate_cell(c) if c else "-" for c in cells)
            lines.append(
                f"| {setting} | {name} | {r['feasible_on_solved']:.1%} (<= {r['feas_tol_m']:g} m) "
                f"| {r['obj_le_1p01_slsqp']:.1%} | {r['obj_le_1p02_best']:.1%} "
                f"| {r['obj_ratio_median']:.4f} | {r['converged']:.1%} "
                f"| {r['iterations_median']:.0f} | {tp} |"
            )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
