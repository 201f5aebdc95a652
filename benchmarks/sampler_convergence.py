"""How often the executed correction of the guided sampler converges, on random scenes.

Scenes of the paper's family: the single-integrator predictor (0.01 m per unit per step),
H = 10, d = 7, N = 10 Euler steps of a field that flows the noise straight to a target
chunk heading into the first of K = 1-4 spheres (the others scattered along its path),
p_0 outside every margin; per draw gamma in [0.2, 1] and d_safe in [0, 0.05] m (or fixed
with --gamma / --d-safe). Every scene is padded to K = 4 with spheres 100 m away, so one
program serves all draws.

For each solver method it records the status of the correction whose result is executed
(the last Euler step's for "trajectory", the only one for "posthoc_trajectory"):
SUCCESS / MAX_ITERS / INFEASIBLE, the distribution of its iterations, the shares by gamma,
d_safe and K, and how much the executed chunk moves per 1e-4 change of gamma (the largest
over a few draws: a converged correction moves by O(1e-4), an unconverged one can jump).

Run from the repository root:
  python benchmarks/sampler_convergence.py                         # CPU float32, 4,096 draws
  python benchmarks/sampler_convergence.py --dtype float64 --tag cpu_float64
  python benchmarks/sampler_convergence.py --tag gpu               # on the device
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# The known hang of vmapped programs under XLA's multithreaded Eigen pool on the CPU.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

H, D, N, K_MAX = 10, 7, 10, 4
STEP = 0.01
SEMI_AXES = np.array([0.06, 0.12, 0.11])
STATUS_NAMES = ("SUCCESS", "MAX_ITERS", "INFEASIBLE", "START_UNSAFE", "NONFINITE_INPUT")


def _approx_distance(p, c, rho):
    v = c - p
    s = np.linalg.norm(v, axis=-1)
    t = np.linalg.norm(v / SEMI_AXES, axis=-1)
    return s - s / t - rho


def make_scenes(n, seed, gamma=None, d_safe=None):
    """n scenes: target chunks (n, H, D), p0 (n, 3), centers (n, 4, 3), radii (n, 4),
    gamma (n,), d_safe (n,), k (n,)."""
    rng = np.random.default_rng(seed)
    rows = []
    while len(rows) < n:
        g = rng.uniform(0.2, 1.0) if gamma is None else gamma
        ds = rng.uniform(0.0, 0.05) if d_safe is None else d_safe
        k = int(rng.integers(1, K_MAX + 1))
        p0 = rng.uniform(-0.3, 0.3, 3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        speed = rng.uniform(0.5, 2.0)
        target = rng.normal(0.0, 0.3, (H, D))
        target[:, :3] = speed * u + rng.normal(0.0, 0.15 * speed, (H, 3))
        path = p0 + STEP * np.cumsum(target[:, :3], axis=0)
        radii = rng.uniform(0.02, 0.06, k)
        centers = np.empty((k, 3))
        extent = 1.0 / np.linalg.norm(u / SEMI_AXES)
        centers[0] = p0 + (extent + radii[0] + ds + rng.uniform(0.005, 0.06)) * u
        centers[0] += rng.normal(0.0, 0.01, 3)
        for i in range(1, k):
            centers[i] = path[rng.integers(H)] + rng.normal(0.0, 0.08, 3)
        if np.min(_approx_distance(p0[None], centers, radii) - ds) <= 1e-3:
            continue  # p0 outside every margin: zero motion is feasible
        pad_c = np.tile(p0 + 100.0, (K_MAX - k, 1))
        rows.append(
            (
                target,
                p0,
                np.concatenate([centers, pad_c]),
                np.concatenate([radii, np.full(K_MAX - k, 0.01)]),
                g,
                ds,
                k,
            )
        )
    return [np.stack(col) for col in zip(*rows, strict=True)]


def _field(x, tau, target):
    """The straight flow from the noise to `target`: x_tau = tau noise + (1 - tau) target."""
    return (x - target) / tau


def build(method, solver, dtype, max_iters=None, polish=True):
    import jax
    import jax.numpy as jnp

    import jaxsafe

    predictor = jaxsafe.SingleIntegrator()
    options = {"method": solver, "polish": polish}
    if max_iters is not None:
        options["max_iters"] = max_iters

    def one(key, target, p0, centers, radii, gamma, d_safe):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe)
        out = jaxsafe.sample(
            _field,
            key,
            target,
            p0,
            jaxsafe.Spheres(centers, radii),
            config,
            predictor,
            method=method,
            num_steps=N,
            horizon=H,
            action_dim=D,
            solver_options=options,
        )
        return out.actions, out.status, out.solver_status[-1], out.max_violation

    fn = jax.jit(jax.vmap(one))

    def run(keys, *arrays):
        return fn(keys, *[jnp.asarray(a, dtype) for a in arrays])

    return run


def _share(mask, of):
    return float(np.sum(mask & of)) / max(int(np.sum(of)), 1)


def measure(method, solver, scenes, dtype, batch, seed, max_iters=None, polish=True):
    import jax

    run = build(method, solver, dtype, max_iters, polish)
    n = scenes[0].shape[0]
    keys = jax.random.split(jax.random.key(seed), n)
    status, viol = [], []
    t0 = time.perf_counter()
    for i in range(0, n, batch):
        sl = slice(i, i + batch)
        out = run(keys[sl], *[s[sl] for s in scenes[:6]])
        status.append(np.asarray(out[1]))
        viol.append(np.asarray(out[3]))
    seconds = time.perf_counter() - t0
    status, viol = np.concatenate(status), np.concatenate(viol)
    gamma, d_safe, k = scenes[4], scenes[5], scenes[6]
    row = {
        "method": method,
        "solver": solver,
        "max_iters": max_iters,
        "polish": polish,
        "draws": int(n),
        "seconds": seconds,
        "max_violation_m": float(np.max(viol)),
    }
    for code, name in enumerate(STATUS_NAMES[:3]):
        row[name] = float(np.mean(status == code))
    by = {}
    for label, values, edges in (
        ("gamma", gamma, (0.2, 0.4, 0.6, 0.8, 1.0001)),
        ("d_safe", d_safe, (0.0, 0.0125, 0.025, 0.0375, 0.0501)),
    ):
        by[label] = [
            {
                "range": [float(lo), float(hi)],
                "draws": int(np.sum((values >= lo) & (values < hi))),
                "SUCCESS": _share(status == 0, (values >= lo) & (values < hi)),
                "INFEASIBLE": _share(status == 2, (values >= lo) & (values < hi)),
            }
            for lo, hi in zip(edges[:-1], edges[1:], strict=True)
        ]
    by["K"] = [
        {
            "K": kk,
            "draws": int(np.sum(k == kk)),
            "SUCCESS": _share(status == 0, k == kk),
            "INFEASIBLE": _share(status == 2, k == kk),
        }
        for kk in range(1, K_MAX + 1)
    ]
    row["by"] = by
    return row, run, keys


def iteration_histogram(solver, scenes, dtype, batch, seed):
    """Iterations of the executed correction, recomputed with `jaxsafe.correct` on the
    chunk the last Euler step hands it (the "trajectory" schedule's last input): their
    distribution, and how many went past the method's budget into the fallbacks' SQP
    (`polished`; their count includes the SQP iterations)."""
    import jax
    import jax.numpy as jnp

    import jaxsafe

    predictor = jaxsafe.SingleIntegrator()

    def one(key, target, p0, centers, radii, gamma, d_safe):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe)
        obstacles = jaxsafe.Spheres(centers, radii)
        out = jaxsafe.sample(
            _field,
            key,
            target,
            p0,
            obstacles,
            config,
            predictor,
            method="trajectory",
            num_steps=N,
            horizon=H,
            action_dim=D,
            solver_options={"method": solver},
            return_trace=True,
        )
        before_last = out.trace[-2]
        chunk = before_last + (-1.0 / N) * _field(before_last, jnp.asarray(1.0 / N), target)
        c = jaxsafe.correct(chunk, p0, obstacles, config, predictor, method=solver)
        return c.iterations, c.status

    fn = jax.jit(jax.vmap(one))
    n = scenes[0].shape[0]
    keys = jax.random.split(jax.random.key(seed), n)
    iters = []
    for i in range(0, n, batch):
        sl = slice(i, i + batch)
        out = fn(keys[sl], *[jnp.asarray(s[sl], dtype) for s in scenes[:6]])
        iters.append(np.asarray(out[0]))
    iters = np.concatenate(iters)
    budget = jaxsafe.solvers.resolve_method(solver, predictor).resolved(False).max_iters
    return {
        "budget": int(budget),
        "polished": int(np.sum(iters > budget)),
        "median": float(np.median(iters)),
        "p90": float(np.percentile(iters, 90)),
        "p99": float(np.percentile(iters, 99)),
        "max": int(np.max(iters)),
        "counts": {int(v): int(c) for v, c in np.stack(np.unique(iters, return_counts=True), 1)},
    }


def gamma_jumps(run, scenes, keys, dtype, draws=16, span=10):
    """The largest change of the executed chunk (max abs, action units) per 1e-4 step of
    gamma, over `draws` scenes and `span` steps around each scene's gamma."""
    import jax.numpy as jnp

    worst = 0.0
    for i in range(draws):
        g0 = float(np.clip(scenes[4][i], 0.2 + span * 1e-4, 1.0 - span * 1e-4))
        gammas = g0 + 1e-4 * np.arange(-span, span + 1)
        m = gammas.shape[0]
        rep = [np.repeat(s[i : i + 1], m, axis=0) for s in scenes[:6]]
        rep[4] = gammas
        out = run(jnp.repeat(keys[i : i + 1], m, axis=0), *rep)
        actions = np.asarray(out[0], np.float64)
        worst = max(worst, float(np.max(np.abs(np.diff(actions, axis=0)))))
    return worst


def main(argv=None):
    from _common import write_results

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--draws", type=int, default=4096)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--solvers", nargs="+", default=["auto"])
    parser.add_argument("--methods", nargs="+", default=["trajectory", "posthoc_trajectory"])
    parser.add_argument("--max-iters", type=int, default=None)
    parser.add_argument("--gamma", type=float, default=None)
    parser.add_argument("--d-safe", type=float, default=None)
    parser.add_argument("--seed", type=int, default=20261217)
    parser.add_argument("--tag", default="cpu")
    parser.add_argument("--no-extras", action="store_true", help="skip iterations and jumps")
    parser.add_argument(
        "--no-polish", action="store_true", help="also measure without the fallbacks"
    )
    args = parser.parse_args(argv)
    import jaxsafe

    jaxsafe.configure_gpu()  # loops and branches in CUDA graphs (docs/solvers.md)
    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = np.dtype(args.dtype)
    scenes = make_scenes(args.draws, args.seed, args.gamma, args.d_safe)
    rows = []
    variants = [(s, True) for s in args.solvers]
    if args.no_polish:
        variants += [(s, False) for s in args.solvers]
    for solver, polish in variants:
        for method in args.methods:
            row, run, keys = measure(
                method, solver, scenes, dtype, args.batch, args.seed, args.max_iters, polish
            )
            if not args.no_extras and method == "trajectory" and polish:
                row["gamma_jump_per_1e-4"] = gamma_jumps(run, scenes, keys, dtype)
                row["iterations"] = iteration_histogram(
                    solver, scenes, dtype, args.batch, args.seed
                )
            print(
                f"{method:>20s} {solver:>8s} polish={polish!s:5s}: "
                f"SUCCESS {row['SUCCESS']:.4f}  MAX_ITERS "
                f"{row['MAX_ITERS']:.4f}  INFEASIBLE {row['INFEASIBLE']:.4f}  "
                f"({row['seconds']:.1f} s)",
                flush=True,
            )
            rows.append(row)
    lines = [
        f"# Executed-correction statuses, {args.draws} random scenes, {args.dtype}",
        "",
        "gamma in [0.2, 1], d_safe in [0, 0.05] m, K = 1-4, H = 10, N = 10 "
        "(benchmarks/sampler_convergence.py).",
        "",
        "| method | solver | fallbacks | SUCCESS | MAX_ITERS | INFEASIBLE "
        "| iterations median / p99 / max | max change per 1e-4 gamma |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        it = r.get("iterations")
        its = f"{it['median']:.0f} / {it['p99']:.0f} / {it['max']}" if it else "-"
        jump = r.get("gamma_jump_per_1e-4")
        lines.append(
            f"| {r['method']} | {r['solver']} | {'on' if r['polish'] else 'off'} "
            f"| {100 * r['SUCCESS']:.2f} % "
            f"| {100 * r['MAX_ITERS']:.2f} % | {100 * r['INFEASIBLE']:.2f} % | {its} "
            f"| {'-' if jump is None else f'{jump:.2e}'} |"
        )
    write_results(
        f"sampler_convergence_{args.tag}",
        {"args": vars(args), "rows": rows},
        "\n".join(lines),
    )


if __name__ == "__main__":
    main()
