"""The fused interior-point kernel (`jaxsafe.solvers.interior_fused`) against the XLA one.

Both run the same iterations from the same start, so on the same problems they must give
the same iterates up to the order of floating-point sums. Run here through Pallas's
interpreter (the CPU has no Triton); on a GPU `Interior(kernel="pallas")` compiles the
same kernel with Triton (benchmarks/solver_vs_slsqp.py's "interior-pallas" and
"interior-xla" rows compare the two there). Small shapes (H = 4, K = 2) keep the
interpreted program's compile short; the kernel's loops are the same for any H and K.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe.solvers import interior

H, K = 4, 2


def _random_problems(n, seed, dtype, k=K):
    """n chunks of H steps pulled through k spheres placed on and beside their paths, with
    gamma in [0.2, 1] and d_safe in [0, 0.05] m drawn per chunk."""
    rng = np.random.default_rng(seed)
    actions = rng.normal(0.0, 0.3, (n, H, 7))
    actions[:, :, 0] += rng.uniform(5.0, 10.0, (n, 1))  # 0.05-0.1 m a step along x
    p0 = rng.normal(0.0, 0.01, (n, 3))
    along = rng.uniform(0.2, 0.35, (n, k, 1)) * np.array([1.0, 0.0, 0.0])
    centers = p0[:, None] + along + rng.normal(0.0, 0.04, (n, k, 3))
    radii = rng.uniform(0.02, 0.05, (n, k))
    gamma = rng.uniform(0.2, 1.0, n)
    d_safe = rng.uniform(0.0, 0.05, n)
    as_array = functools.partial(jnp.asarray, dtype=dtype)
    return tuple(map(as_array, (actions, p0, centers, radii, gamma, d_safe)))


def _solver(kernel, mode, action_bound, args, warm=False):
    """`correct` by the interior point alone, vmapped, compiled for `args`; with `warm`,
    two more arguments: a previous `Correction` to start from and a traced iteration
    budget per chunk."""
    predictor = jaxsafe.SingleIntegrator()
    method = interior.Interior(kernel=kernel)

    def one(a, p, c, r, gamma, d_safe, init=None, budget=None):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe)
        return jaxsafe.correct(
            a,
            p,
            jaxsafe.Spheres(c, r),
            config,
            predictor,
            method=method,
            mode=mode,
            action_bound=action_bound,
            polish=False,
            init=init,
            max_iters=budget,
        )

    del warm  # the arguments' count says it
    return jax.jit(jax.vmap(one)).lower(*args).compile()


def _agree(fused, xla):
    # float64: the two kernels' sums run in different orders, so their iterates differ by
    # rounding, about 1e-16 relative per operation, amplified by the Newton matrix's
    # conditioning (lam / s up to about 1e10 near the end): deltas agree to well under
    # 1e-6 action units and every lane stops at the same iteration, unless it stops on
    # the other side of the KKT tolerance (then one iteration apart).
    statuses = np.asarray(xla.status)
    assert (statuses == jaxsafe.Status.SUCCESS).mean() >= 0.75  # mostly solved problems
    assert (np.asarray(xla.iterations) > interior._GAUSS_NEWTON_ITERS).sum() >= 5  # curvature
    np.testing.assert_array_equal(np.asarray(fused.status), statuses)
    assert np.abs(np.asarray(fused.iterations) - np.asarray(xla.iterations)).max() <= 1
    np.testing.assert_allclose(fused.delta, xla.delta, atol=1e-6, rtol=0)
    np.testing.assert_allclose(fused.max_violation, xla.max_violation, atol=1e-9)


def _dense_measures(args, res, mode, action_bound):
    """The violation and KKT residual of `res`'s answers by the dense linearisation
    (`jaxsafe.solvers.api._measures`, the measures of the methods that do not measure
    themselves)."""
    from jaxsafe.solvers import api, problem

    predictor = jaxsafe.SingleIntegrator()
    leaves, _ = api._partition(predictor)

    def one(a, p, c, r, gamma, d_safe, delta, lam):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe)
        bound = jnp.asarray(action_bound, a.dtype)
        prob = problem.Problem(a, p, jaxsafe.Spheres(c, r), config, leaves, bound)
        return api._measures(prob, predictor, mode, delta, lam.reshape(-1))

    return jax.jit(jax.vmap(one))(*args, res.delta, res.multipliers)


def test_fused_kernel_takes_the_xla_kernels_iterates_and_keeps_lanes_apart(x64):
    # The chain over the whole chunk, with the box rows. 48 chunks: a block of 32 lanes and
    # one of 16 padded with 16 copies of the batch's first chunk.
    args = _random_problems(48, 7, jnp.float64)
    fused_solve = _solver("pallas", "trajectory", 1.5, args)
    fused = fused_solve(*args)
    _agree(fused, _solver("xla", "trajectory", 1.5, args)(*args))

    # The kernel reports its own test's measures at its answer: those of the dense
    # linearisation at the same point, up to the order of float64 sums (terms O(1), tens
    # of them: 1e-13), far below the float64 KKT tolerance of 1e-7. At the answers and
    # after 2 iterations, where the residual (complementarity above all) is far from zero.
    def two_iterations(a, p, c, r, gamma, d_safe):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe)
        predictor, method = jaxsafe.SingleIntegrator(), interior.Interior(kernel="pallas")
        obstacles = jaxsafe.Spheres(c, r)
        return jaxsafe.correct(
            a, p, obstacles, config, predictor, method=method, max_iters=2, action_bound=1.5,
            polish=False,
        )  # fmt: skip

    short = jax.jit(jax.vmap(two_iterations))(*args)
    for res in (fused, short):
        viol, kkt = _dense_measures(args, res, "trajectory", 1.5)
        np.testing.assert_allclose(res.max_violation, viol, atol=1e-12, rtol=0)
        np.testing.assert_allclose(res.kkt_residual, kkt, atol=1e-12, rtol=0)
    assert float(np.median(kkt)) > 1e-6  # short: far from done, far above 1e-12
    # Each lane's iterates are its own: permuted chunks (so other blocks, other
    # neighbours and other padding) give the permuted answers, bit for bit.
    perm = np.random.default_rng(0).permutation(48)
    permuted = fused_solve(*[x[perm] for x in args])
    np.testing.assert_array_equal(permuted.delta, np.asarray(fused.delta)[perm])
    np.testing.assert_array_equal(permuted.iterations, np.asarray(fused.iterations)[perm])


def test_fused_kernel_single_step_without_bounds(x64):
    # Only the chain's first row, no box rows: the Newton blocks beyond row 0 hold the
    # objective alone.
    args = _random_problems(48, 9, jnp.float64)
    _agree(
        _solver("pallas", "single_step", None, args)(*args),
        _solver("xla", "single_step", None, args)(*args),
    )


def test_fused_kernel_warm_started_under_a_traced_budget(x64):
    # The sampler's use: each Euler step's correction starts from the previous step's
    # answer and multipliers (warm lanes take curvature steps from the first iteration)
    # under a traced budget, here drawn per chunk (2-12), so some lanes stop at it.
    args = _random_problems(48, 13, jnp.float64)
    first = _solver("xla", "trajectory", 1.5, args)(*args)
    a, p, c, r, gamma, d_safe = args
    budget = jnp.asarray(np.random.default_rng(1).integers(2, 13, 48), jnp.int32)
    nearby = (a + 0.3, p, c, r, jnp.clip(gamma - 0.05, 0.2, 1.0), d_safe, first, budget)
    xla = _solver("xla", "trajectory", 1.5, nearby, warm=True)(*nearby)
    fused = _solver("pallas", "trajectory", 1.5, nearby, warm=True)(*nearby)
    statuses = np.asarray(xla.status)
    assert (statuses == jaxsafe.Status.SUCCESS).sum() >= 24
    assert (np.asarray(xla.iterations) >= 1).sum() >= 24  # the start was not the answer
    assert (statuses == jaxsafe.Status.MAX_ITERS).sum() >= 1  # a budget ran out
    np.testing.assert_array_equal(np.asarray(fused.status), statuses)
    assert np.abs(np.asarray(fused.iterations) - np.asarray(xla.iterations)).max() <= 1
    np.testing.assert_allclose(fused.delta, xla.delta, atol=1e-6, rtol=0)


def test_row_tiles_and_unrolled_loops_leave_the_iterates_alone(x64, monkeypatch):
    # The GPU tuning knobs of interior_fused: the rows' sweeps on tiles of 4 rows, 4 tiles
    # written out per trip (three obstacles' chain rows and the box rows of a trajectory,
    # 36 rows in three trips of 16, the last padded with 12 masked rows), and the sweeps
    # over the H = 4 points 3 per trip (a remainder of 1, of 2 for the H + 1 points). The
    # same iterates as the XLA kernel's.
    from jaxsafe.solvers import interior_fused

    monkeypatch.setattr(interior_fused, "ROW_TILE", 4)
    monkeypatch.setattr(interior_fused, "ROW_UNROLL", 4)
    monkeypatch.setattr(interior_fused, "POINT_UNROLL", 3)
    jax.clear_caches()  # the kernel reads the knobs when traced
    args = _random_problems(40, 17, jnp.float64, k=3)
    _agree(
        _solver("pallas", "trajectory", 1.5, args)(*args),
        _solver("xla", "trajectory", 1.5, args)(*args),
    )


def test_pallas_kernel_needs_the_approximate_distance():
    a = jnp.zeros((H, 7)).at[:, 0].set(3.0)
    config = jaxsafe.SafetyConfig(distance="exact")
    with pytest.raises(ValueError, match="approximate distance"):
        jaxsafe.correct(
            a,
            jnp.zeros(3),
            jaxsafe.Spheres(jnp.asarray([[0.06, 0.0, 0.0]]), jnp.asarray([0.02])),
            config,
            jaxsafe.SingleIntegrator(),
            method=interior.Interior(kernel="pallas"),
        )
    with pytest.raises(ValueError, match="Interior.kernel"):
        jaxsafe.correct(
            a,
            jnp.zeros(3),
            jaxsafe.Spheres(jnp.asarray([[0.06, 0.0, 0.0]]), jnp.asarray([0.02])),
            config,
            jaxsafe.SingleIntegrator(),
            method=interior.Interior(kernel="triton"),
        )


def test_kernel_choice(monkeypatch):
    # "auto" is the fused kernel on GPUs with the approximate distance and the XLA kernel
    # elsewhere; "pallas" asks for the fused kernel, except where derivatives run through
    # the iterations.
    st = interior._Static(10, 2, 10, False, True, "approximate", False)
    exact = st._replace(distance="exact")
    assert not interior._fused(st, "auto")  # the CPU
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert interior._fused(st, "auto")
    assert not interior._fused(exact, "auto")
    assert not interior._fused(st._replace(unrolled=True), "auto")
    assert not interior._fused(st, "xla")
    assert interior._fused(st, "pallas")
    assert not interior._fused(st._replace(unrolled=True), "pallas")
