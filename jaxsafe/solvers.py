"""The minimum-norm correction of an action chunk (paper eq. 11), batched and differentiable.

Notation (single chunk; batch with `jax.vmap`):
  H, d         chunk length and action dimension (d >= 3; dims 0..2 are translational)
  K            number of obstacles;  Hc = H ("trajectory") or 1 ("single_step")
  m = Hc * K   number of CBF constraints;  n = 3 H correction variables
  a            (H, d) the input chunk, in the predictor's input units
  delta        (H, 3) the correction on a[:, :3], same units
  g(delta)     (m,) residuals  B_j - (1 - gamma) B_{j-1}  of the chunk a + delta, metres;
               g >= 0 is safe (`jaxsafe.barriers.residuals_from_barriers`)
  J            (m, n) dg/d delta, metres per action unit, by `jax.jacfwd` through the
               predictor and three `jax.jvp`s through the (pointwise) barriers
  lam          (m,) multipliers of g >= 0 for the objective 1/2 ||delta||^2
  lo, hi       (H, 3) box on delta from |a[:, :3] + delta| <= action_bound (optional)

Problem:   min 1/2 ||delta||^2   s.t.  g(delta) >= 0,  lo <= delta <= hi.

Methods (one interface, fixed static iteration budgets, so they live inside jit/vmap/scan):
  "sqp"     sequential projection. At each iterate, linearise g and solve the QP
              min 1/2 ||d||^2  s.t.  g + J (d - delta) >= 0,  lo <= d <= hi
            through its dual  max_{lam >= 0}  b.lam - 1/2||d(lam)||^2 ... with
            d(lam) = clip(J^T lam, lo, hi): Jacobi-scaled projected-gradient ascent (monotone,
            because diag(row sums |J J^T|) majorises J J^T), then semismooth-Newton
            active-set refinement (the reduced system on the active set, regularised,
            accepted only when the dual objective rises). A single active constraint is the
            closed form lam = b_i / ||J_i||^2, which starts a cold solve. The step to the
            QP solution is scaled by backtracking on the l1 merit 1/2||x||^2 + mu sum(g^-).
  "auglag"  safeguarded augmented Lagrangian: Gauss-Newton inner steps on the augmented
            Lagrangian (its Hessian I + rho J_A^T J_A is positive definite by construction,
            no eigenvalue fix), first-order multiplier updates, and the penalty raised x10
            only when the violation did not fall to a quarter (a fixed x5-x10 schedule
            makes the multipliers blow up on this problem). Action bounds enter as linear
            constraints.
  "interior" primal-dual interior point with Mehrotra's predictor-corrector, for the
            `SingleIntegrator` predictor only: in the points' displacements the problem is
            banded, so each Newton step is a block-tridiagonal (3x3 blocks) Cholesky, O(H K)
            instead of the O(m n^2) of a dense step (`jaxsafe._interior`). Under vmap the
            batch runs as one kernel call with the batch as the minor axis, and from 128
            chunks on the chunks still iterating are gathered into smaller batches (lane
            compaction): the throughput choice on the CPU, about 80x SLSQP at batch 1024 on
            one core and 78-111x on two (benchmarks/solver_vs_slsqp.py). Its Newton path
            can cross to the far side of an obstacle, a farther local optimum, more often
            than SQP's (0.8 % against 0.3 % of the paper-setting instances).

Status codes (`Status`, one per chunk; diffrax-RESULTS style, the worst that applies):
  SUCCESS          converged: feasible to `feas_tol` and the KKT residual below `tol`.
                   A chunk that is already safe returns delta exactly 0.
  MAX_ITERS        feasible, but the KKT test did not pass within the budget: the chunk is
                   safe, the correction may be larger than the minimum.
  INFEASIBLE       no point feasible to `feas_tol` was reached: the last iterate is returned
                   (finite) and `max_violation` says by how much it still violates.
  START_UNSAFE     p_0 is already inside the margin of some obstacle (B_0 < 0). The chain is
                   solved as posed (it asks B_j to recover at rate gamma), but no correction
                   can make p_0 safe; `converged` reports the solve.
  NONFINITE_INPUT  NaN/inf in the actions, state, obstacles, config or bounds. Fallback:
                   the input chunk with non-finite entries set to 0, delta = 0, multipliers
                   0, max_violation = +inf (unknown). The solve runs on sanitised inputs,
                   so neither values nor gradients of other chunks in a batch are touched.

Derivatives: `diff="implicit"` (default) differentiates the KKT conditions at the returned
point (`jaxsafe._implicit`, reverse mode): on the active set A the root is
  delta_i - (J^T lam)_i = 0 (free i),  a_i + delta_i = +-bound (i at a bound),
  g_A(delta) = 0,  lam_i = 0 (i not in A),
with -reg on the active multipliers' diagonal of the linearisation only (weakly active or
redundant constraints make those rows singular). `diff="unrolled"` differentiates through
the iterations instead (forward and reverse mode).
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _checks, _implicit, _interior, barriers, geometry

__all__ = ["correct", "Correction", "Status", "METHODS", "DEFAULT_METHOD"]

METHODS = ("sqp", "auglag", "interior")
DEFAULT_METHOD = "sqp"
_DIFFS = ("implicit", "unrolled")
# SQP: 10 left 0.2 % of the paper-setting benchmark (and one test instance, 16 needed)
# short of feasibility; 20 left a chunk SLSQP solves at 5-8e-4 m in the reliability
# property test (paper instances, gamma down to 0.2); 30 solves it.
# Interior point: 20 passes the KKT test on 99.1 % of the paper-setting benchmark (median 5;
# 30 adds 0.3 %), and a batch under vmap runs until its slowest chunk stops.
_DEFAULT_ITERS = {"sqp": 30, "auglag": 12, "interior": 20}
# Backtracking factors tried in parallel by the line searches (a fixed-cost search).
_ALPHAS = tuple(0.5**i for i in range(8))
_ARMIJO = 1e-4


class Status(enum.IntEnum):
    """Per-chunk outcome of `correct`; see the module docstring for the fallbacks."""

    SUCCESS = 0
    MAX_ITERS = 1
    INFEASIBLE = 2
    START_UNSAFE = 3
    NONFINITE_INPUT = 4


class Correction(NamedTuple):
    """Result of `correct` for one chunk (leading batch axes under vmap).

    Attributes:
      actions: (H, d) corrected chunk a + [delta, 0], same dtype as the input.
      delta: (H, 3) correction on the translational dims, in the actions' units.
      max_violation: () max_j,k max(0, -(B_j - (1-gamma) B_{j-1})) of `actions`, metres,
        and the action-bound excess in action units when bounds are given; +inf for
        NONFINITE_INPUT.
      iterations: () int32, iterations until the KKT test first passed (the budget if never;
        0 for a chunk that was already safe).
      converged: () bool, feasible and KKT residual below tolerance.
      status: () int32, a `Status` code.
      multipliers: (Hc, K) multipliers of the CBF constraints (objective 1/2||delta||^2),
        action units^2 per metre; pass the whole `Correction` as `init` to warm-start.
      kkt_residual: () the scaled KKT residual at `actions` (stationarity and
        complementarity, dimensionless).
    """

    actions: jax.Array
    delta: jax.Array
    max_violation: jax.Array
    iterations: jax.Array
    converged: jax.Array
    status: jax.Array
    multipliers: jax.Array
    kkt_residual: jax.Array


class _Options(NamedTuple):
    """Static settings (hashable); changing any recompiles."""

    mode: str
    method: str
    max_iters: int
    inner_iters: int
    pg_iters: int
    as_iters: int
    diff: str
    has_bound: bool
    curvature: bool
    tol: float | None
    feas_tol: float | None


class _Problem(NamedTuple):
    """The differentiable data of one instance (a pytree of arrays)."""

    actions: jax.Array
    p0: Any
    obstacles: geometry.Spheres
    config: barriers.SafetyConfig
    predictor_leaves: list
    bound: jax.Array | None


# ----------------------------------------------------------------------------------------
# Constraints and their Jacobian.


def _pad(delta: jax.Array, d: int) -> jax.Array:
    return jnp.concatenate([delta, jnp.zeros((delta.shape[0], d - 3), delta.dtype)], axis=1)


def _shifted(prob: _Problem, delta: jax.Array) -> jax.Array:
    return prob.actions + _pad(delta, prob.actions.shape[1])


def _residuals(prob, predictor, mode, delta):
    """g(delta): (m,) CBF residuals of a + delta, metres."""
    positions = predictor(_shifted(prob, delta), prob.p0)
    values = barriers.barrier_values(positions, prob.obstacles, prob.config)
    return barriers.residuals_from_barriers(values, prob.config.gamma, mode).reshape(-1)


def _linearize(prob, predictor, mode, delta, full=False):
    """g (m,) and J (m, n) at delta (and, with full=True, the positions (H+1, 3), the
    barrier values (H+1, K) and the predictor's Jacobian (H+1, 3, n)).

    The predictor's Jacobian comes from `jax.jacfwd` (generic in the predictor). Barriers
    are pointwise in the positions (B_jk depends on p_j only), so their Jacobian is block
    diagonal and three `jvp`s, one per axis applied to all points at once, give all of it;
    chaining the two is O(H^2 K) instead of jacfwd through the distance in 3H directions.
    """

    def positions_of(dlt):
        p = predictor(_shifted(prob, dlt), prob.p0)
        return p, p

    jac_p, positions = jax.jacfwd(positions_of, has_aux=True)(delta)
    values, barrier_jvp = jax.linearize(
        lambda p: barriers.barrier_values(p, prob.obstacles, prob.config), positions
    )
    grad_b = jnp.moveaxis(jax.vmap(barrier_jvp)(_axis_tangents(positions)), 0, -1)
    n = delta.size
    jac_p = jac_p.reshape(positions.shape + (n,))
    # (H+1, K, n) as three broadcast products: XLA's CPU dot for these tiny batched
    # matrices was 2.4x slower than the fused elementwise form (measured, batch 1024).
    jac_b = sum(grad_b[:, :, c, None] * jac_p[:, None, c, :] for c in range(3))
    gamma = prob.config.gamma
    g = barriers.residuals_from_barriers(values, gamma, mode).reshape(-1)
    jac = barriers.residuals_from_barriers(jac_b, gamma, mode).reshape(g.shape[0], n)
    if full:
        return g, jac, positions, values, jac_p
    return g, jac


def _axis_tangents(positions):
    """(3, H+1, 3): tangent c moves every point along axis c."""
    axes = jnp.eye(3, dtype=positions.dtype)
    return jnp.broadcast_to(axes[:, None, :], (3,) + positions.shape)


def _lagrangian_hessian(prob, mode, lam, positions, values, jac_p):
    """W = I - M^T (d^2/dP^2 lam.g) M  (n, n), the Hessian of 1/2||delta||^2 - lam.g with
    the predictor linearised (M = its Jacobian; exact for the single integrator).

    lam.g is a sum of pointwise barriers with coefficients c_jk (the adjoint of the CBF
    chain applied to lam), so its position Hessian is block diagonal, (H+1) 3x3 blocks,
    and three Hessian-vector products (one per axis, all points at once) give all of it.
    """
    _, adjoint = jax.vjp(
        lambda b: barriers.residuals_from_barriers(b, prob.config.gamma, mode).reshape(-1),
        values,
    )
    (coef,) = adjoint(lam)

    def grad_phi(p):
        return jax.grad(
            lambda q: jnp.sum(coef * barriers.barrier_values(q, prob.obstacles, prob.config))
        )(p)

    hvp = jax.vmap(lambda t: jax.jvp(grad_phi, (positions,), (t,))[1])
    blocks = jnp.moveaxis(hvp(_axis_tangents(positions)), 0, -1)  # (H+1, 3, 3)
    n = jac_p.shape[-1]
    # The 3x3 blocks as broadcast products (XLA's CPU dot is slow on tiny batched
    # matrices), then one (n, 3(H+1)) x (3(H+1), n) product.
    curv = sum(blocks[:, :, b, None] * jac_p[:, None, b, :] for b in range(3))  # (H+1, 3, n)
    return jnp.eye(n, dtype=jac_p.dtype) - jnp.einsum("jan,jam->nm", jac_p, curv)


def _box(prob: _Problem):
    """lo, hi (H, 3) on delta; +-inf without bounds."""
    a = prob.actions[:, :3]
    if prob.bound is None:
        inf = jnp.full_like(a, jnp.inf)
        return -inf, inf
    bound = jnp.broadcast_to(prob.bound, a.shape)
    return -bound - a, bound - a


def _violation(g, delta, lo, hi):
    """max(0, -g) and the box excess, () in metres / action units."""
    v = jnp.max(jnp.maximum(-g, 0.0), initial=0.0)
    box = jnp.maximum(jnp.max(delta - hi, initial=0.0), jnp.max(lo - delta, initial=0.0))
    return jnp.maximum(v, jnp.where(jnp.isfinite(box), box, 0.0))


def _kkt(delta, lam, g, jac, lo, hi):
    """Scaled KKT residual: stationarity delta = clip(J^T lam, lo, hi) relative to
    1 + |delta|_inf, complementarity |lam_i g_i| relative to 1 + |delta|^2 (lam >= 0 holds
    by construction)."""
    return _kkt_from(delta, lam, g, (jac.T @ lam).reshape(delta.shape), lo, hi)


def _kkt_from(delta, lam, g, jt_lam, lo, hi, lanes=()):
    """`_kkt` given J^T lam (delta's shape) instead of J. With `lanes`, every array's
    trailing axes of that shape are separate problems, and the residual has that shape."""
    shape = (-1,) + tuple(lanes)
    flat = delta.reshape(shape)
    target = jnp.clip(jt_lam.reshape(shape), lo.reshape(shape), hi.reshape(shape))
    scale = 1.0 + jnp.max(jnp.abs(flat), axis=0)
    stat = jnp.max(jnp.abs(flat - target), axis=0) / scale
    comp = jnp.max(jnp.abs(lam * g).reshape(shape), axis=0, initial=0.0) / (scale * scale)
    return jnp.maximum(stat, comp)


# ----------------------------------------------------------------------------------------
# SQP: the dual QP and the outer iteration.


def _dual_qp(a_mat, b, lam0, opts, reg):
    """max_{lam >= 0} q(lam) = b.lam - 1/2 lam.Q lam,  Q = A A^T  (A: (M, n)), whose primal
    is x = A^T lam. Jacobi-scaled projected-gradient ascent (monotone: the diagonal of row
    sums |Q| majorises Q), then semismooth-Newton active-set steps: the reduced system
    Q_AA lam_A = b_A on A = {lam - (Q lam - b) / diag Q > 0}, regularised by reg, accepted
    only when q rises. Returns lam (M,)."""
    # Projected-gradient steps first would spread small multipliers over many rows and
    # give the Newton steps a worse active set than the warm start (measured): they run
    # only as the fallback of a rejected Newton step unless qp_iters asks for them.
    q_mat = a_mat @ a_mat.T
    tiny = jnp.finfo(a_mat.dtype).tiny
    safe_diag = jnp.maximum(jnp.diagonal(q_mat), tiny)
    majorant = jnp.maximum(jnp.sum(jnp.abs(q_mat), axis=1), tiny)
    eye = jnp.eye(b.shape[0], dtype=a_mat.dtype)

    def dual(lam):
        return b @ lam - 0.5 * lam @ (q_mat @ lam)

    def pg_step(lam, _):
        return jnp.maximum(lam + (b - q_mat @ lam) / majorant, 0.0), None

    def as_step(lam, _):
        active = (lam - (q_mat @ lam - b) / safe_diag) > 0
        both = active[:, None] & active[None, :]
        system = jnp.where(both, q_mat, 0.0) + eye * jnp.where(active, reg, 1.0)[:, None]
        chol = jnp.linalg.cholesky(system)
        sol = jax.scipy.linalg.cho_solve((chol, True), jnp.where(active, b, 0.0))
        newton = jnp.where(active, sol, 0.0)
        newton = jnp.where(jnp.isfinite(newton), newton, lam)
        # Projected search along the Newton step, plus a projected-gradient step: the
        # best of them by the dual objective, so the ascent is monotone and cannot stall
        # (plain active-set Newton may cycle: Q is not an M-matrix here).
        trials = [jnp.maximum(lam + t * (newton - lam), 0.0) for t in (1.0, 0.5, 0.25)]
        trials.append(pg_step(lam, None)[0])
        trials = jnp.stack(trials)
        values = jax.vmap(dual)(trials)
        best = jnp.argmax(jnp.where(jnp.isfinite(values), values, -jnp.inf))
        return trials[best], None

    lam, _ = jax.lax.scan(pg_step, lam0, None, length=opts.pg_iters)
    lam, _ = jax.lax.scan(as_step, lam, None, length=opts.as_iters)
    return lam


class _SqpState(NamedTuple):
    delta: jax.Array
    lam: jax.Array  # (m + box rows,)
    mu: jax.Array
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def _merit_search(values, direction_derivative):
    """Index of the first Armijo-acceptable trial (values (T+1,): current, then _ALPHAS),
    else the best finite one."""
    alphas = jnp.asarray(_ALPHAS, values.dtype)
    ok = values[1:] <= values[0] + _ARMIJO * alphas * direction_derivative
    ok = ok & jnp.isfinite(values[1:])
    first = jnp.argmax(ok)
    best = jnp.argmin(jnp.where(jnp.isfinite(values[1:]), values[1:], jnp.inf))
    return jnp.where(jnp.any(ok), first, best)


def _sqp(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg):
    lo, hi = _box(prob)
    mode = opts.mode
    n = delta0.size
    alphas = jnp.asarray(_ALPHAS, delta0.dtype)
    eye = jnp.eye(n, dtype=delta0.dtype)

    def merit(x, mu):
        g = _residuals(prob, predictor, mode, x)
        return 0.5 * jnp.sum(x * x) + mu * jnp.sum(jnp.maximum(-g, 0.0))

    def step(state):
        x = state.delta.reshape(-1)
        g, jac, positions, values, jac_p = _linearize(prob, predictor, mode, state.delta, True)
        m = g.shape[0]
        lam_g = state.lam[:m]
        ok = (_violation(g, state.delta, lo, hi) <= feas_tol) & (
            _kkt(state.delta, lam_g, g, jac, lo, hi) <= tol
        )
        # Constraint rows of the QP in the step p:  A p >= r.
        if opts.has_bound:
            a_mat = jnp.concatenate([jac, -eye, eye])
            r = jnp.concatenate([-g, x - hi.reshape(-1), lo.reshape(-1) - x])
        else:
            a_mat, r = jac, -g
        # Curvature of the constraints (Lagrangian Hessian); a preconditioner only, so it
        # is held out of derivatives, and where it is not positive definite (Cholesky
        # gives NaN) the identity replaces it. No eigh: its derivative is NaN there.
        if opts.curvature:
            w = _lagrangian_hessian(prob, mode, lam_g, positions, values, jac_p)
            chol_w = jnp.linalg.cholesky(_damped(jax.lax.stop_gradient(w)))
            chol = jnp.where(jnp.all(jnp.isfinite(chol_w)), chol_w, eye)
            solve_lower = lambda v: jax.scipy.linalg.solve_triangular(chol, v, lower=True)  # noqa: E731
            # min 1/2 p^T W p + x.p  s.t. A p >= r; with W = L L^T, u = L^T p, A~ = A L^-T.
            a_t = solve_lower(a_mat.T).T
            x_t = solve_lower(x)
        else:
            # W = I: the step is the projection of 0 onto the linearised feasible set (no
            # factorisation of W, no triangular solves).
            a_t, x_t = a_mat, x
        b = r + a_t @ x_t
        lam = _dual_qp(a_t, b, state.lam, opts, reg)
        u = a_t.T @ lam - x_t
        if opts.curvature:
            p = jax.scipy.linalg.solve_triangular(chol, u, lower=True, trans="T")
        else:
            p = u
        p = jnp.clip(x + p, lo.reshape(-1), hi.reshape(-1)) - x  # exact box, up to rounding
        p = p.reshape(state.delta.shape)
        mu = jnp.maximum(state.mu, 2.0 * jnp.max(lam[:m], initial=0.0))
        # Directional derivative of the l1 merit along the QP step.
        slope = x @ p.reshape(-1) - mu * jnp.sum(jnp.maximum(-g, 0.0))
        trials = state.delta[None] + alphas[:, None, None] * p[None]
        merits = jax.vmap(merit, in_axes=(0, None))(
            jnp.concatenate([state.delta[None], trials]), mu
        )
        alpha = alphas[_merit_search(merits, slope)]
        new = state.delta + alpha * p
        finite = jnp.all(jnp.isfinite(new)) & jnp.all(jnp.isfinite(lam))
        new = jnp.where(finite, new, state.delta)
        lam = jnp.where(finite, lam, state.lam)
        return state._replace(delta=new, lam=lam, mu=mu), ok

    rows = lam0.shape[0] + (2 * n if opts.has_bound else 0)
    lam_full = jnp.zeros((rows,), delta0.dtype).at[: lam0.shape[0]].set(lam0)
    state = _SqpState(
        delta0,
        lam_full,
        jnp.asarray(0.0, delta0.dtype),
        jnp.int32(opts.max_iters),
        jnp.asarray(False),
        jnp.int32(0),
    )
    state = _iterate(step, state, opts)
    return state.delta, state.lam[: lam0.shape[0]], state.iterations


def _iterate(step, state, opts, max_live=0):
    """Applies `step` until the KKT test passes or `opts.max_iters` steps.

    `step(state) -> (proposal, ok)`: ok is the test at `state`, proposal the next iterate.
    Where ok, `state` is the answer and is kept as it is (with its multipliers), `done` is
    set and `iterations` records the step; `k` counts steps taken.

    Forward and implicit differentiation: a `while_loop`, so a chunk stops at the first
    iterate that passes (one step for an already safe chunk); under vmap the loop runs
    until every lane has stopped, with finished lanes frozen by the batching rule.
    `diff="unrolled"` needs reverse-mode through the iterations: a `scan` of the budget
    whose finished steps are a `cond` (skipped unbatched; under vmap a select that freezes
    the finished lanes), which gives the same iterates.

    A state may also hold several problems itself (`jaxsafe._interior`'s lanes): `done`,
    `iterations`, `k` and `ok` then have the lanes' shape, trailing in every other leaf, and
    the loop runs until every lane has stopped, freezing the others, or (forward and
    implicit modes) until at most `max_live` lanes are still running. A lane's `k` counts
    its own steps, so a loop may be resumed (or continued on a subset of the lanes).
    """

    def live(s):
        return ~s.done & (s.k < opts.max_iters)

    def advance(s):
        proposal, ok = step(s)
        running = live(s)
        passed = ok & running
        moved = running & ~ok
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(moved, new, old), proposal, s)
        return kept._replace(
            iterations=jnp.where(passed, s.k, s.iterations),
            done=s.done | passed,
            k=jnp.where(moved, s.k + 1, s.k),
        )

    if opts.diff == "unrolled":

        def frozen(s, _):
            return jax.lax.cond(jnp.any(live(s)), advance, lambda t: t, s), None

        state, _ = jax.lax.scan(frozen, state, None, length=opts.max_iters)
        return state
    return jax.lax.while_loop(lambda s: jnp.sum(live(s)) > max_live, advance, state)


def _damped(w, iters=24, floor=0.2):
    """(1 - t) I + t W with the largest t <= 1 that keeps lambda_min >= floor, from a power
    iteration estimate of lambda_max(I - W) (matrix-vector products only: no eigh, whose
    derivative is NaN at repeated eigenvalues, and cheap under vmap)."""
    n = w.shape[0]
    s = jnp.eye(n, dtype=w.dtype) - w
    shift = jnp.sqrt(jnp.sum(s * s))  # ||S||_F >= |lambda| for all: S + shift I is PSD

    def power(v, _):
        v = s @ v + shift * v
        return v / jnp.maximum(jnp.linalg.norm(v), jnp.finfo(w.dtype).tiny), None

    v0 = jnp.ones((n,), w.dtype) / jnp.sqrt(n)
    v, _ = jax.lax.scan(power, v0, None, length=iters)
    top = v @ (s @ v)  # Rayleigh quotient: a lower bound on lambda_max(S)
    t = jnp.where(top > 1.0 - floor, (1.0 - floor) / jnp.maximum(top, 1e-30), 1.0)
    return jnp.eye(n, dtype=w.dtype) - t * s


def _cold_multipliers(g, jac, delta0):
    """Closed form for a single active constraint: lam_i = -g_i / ||J_i||^2 for the most
    violated i, zero elsewhere (the exact QP solution when only i is active); g, J at
    delta0."""
    i = jnp.argmin(g)
    row = jac[i]
    lam_i = jnp.maximum(-(g[i] - row @ delta0.reshape(-1)), 0.0) / jnp.maximum(
        row @ row, jnp.finfo(g.dtype).tiny
    )
    return jnp.zeros_like(g).at[i].set(lam_i)


# ----------------------------------------------------------------------------------------
# Safeguarded augmented Lagrangian.


class _AlState(NamedTuple):
    delta: jax.Array
    lam: jax.Array  # (m + box,) all constraints, box rows last
    rho: jax.Array
    prev_viol: jax.Array
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def _auglag(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg):
    del reg
    lo, hi = _box(prob)
    mode = opts.mode
    n = delta0.size
    alphas = jnp.asarray(_ALPHAS, delta0.dtype)
    eye = jnp.eye(n, dtype=delta0.dtype)

    def full(x):
        g = _residuals(prob, predictor, mode, x)
        if opts.has_bound:
            flat = x.reshape(-1)
            g = jnp.concatenate([g, hi.reshape(-1) - flat, flat - lo.reshape(-1)])
        return g

    def full_lin(x):
        g, jac = _linearize(prob, predictor, mode, x)
        if opts.has_bound:
            flat = x.reshape(-1)
            g = jnp.concatenate([g, hi.reshape(-1) - flat, flat - lo.reshape(-1)])
            jac = jnp.concatenate([jac, -eye, eye])
        return g, jac

    def lagrangian(x, lam, rho):
        shifted = jnp.maximum(lam - rho * full(x), 0.0)
        return 0.5 * jnp.sum(x * x) + jnp.sum(shifted * shifted - lam * lam) / (2.0 * rho)

    def inner(carry, _):
        x, lam, rho = carry
        g, jac = full_lin(x)
        s = jnp.maximum(lam - rho * g, 0.0)
        grad = x.reshape(-1) - jac.T @ s
        ja = jac * (s > 0)[:, None].astype(jac.dtype)
        hess = eye + rho * ja.T @ ja  # Gauss-Newton: positive definite, no eigh fix needed
        p = -jnp.linalg.solve(hess, grad)
        trials = x[None] + alphas[:, None, None] * p.reshape(x.shape)[None]
        values = jax.vmap(lagrangian, in_axes=(0, None, None))(
            jnp.concatenate([x[None], trials]), lam, rho
        )
        alpha = alphas[_merit_search(values, grad @ p)]
        new = x + alpha * p.reshape(x.shape)
        return (jnp.where(jnp.all(jnp.isfinite(new)), new, x), lam, rho), None

    def outer(state):
        g, jac = full_lin(state.delta)
        m = g.shape[0] - (2 * n if opts.has_bound else 0)
        lam_bar = state.lam[:m]
        viol = jnp.max(jnp.maximum(-g, 0.0), initial=0.0)
        kkt = _kkt(state.delta, lam_bar, g[:m], jac[:m], lo, hi)
        ok = (viol <= feas_tol) & (kkt <= tol)
        (x, _, _), _ = jax.lax.scan(
            inner, (state.delta, state.lam, state.rho), None, length=opts.inner_iters
        )
        g_new = full(x)
        lam = jnp.maximum(state.lam - state.rho * g_new, 0.0)
        viol_new = jnp.max(jnp.maximum(-g_new, 0.0), initial=0.0)
        # Raise the penalty only when the violation did not fall to a quarter.
        raise_rho = viol_new > 0.25 * state.prev_viol
        rho = jnp.where(raise_rho, jnp.minimum(10.0 * state.rho, rho_max), state.rho)
        lam = jnp.where(jnp.all(jnp.isfinite(lam)), lam, state.lam)
        return state._replace(delta=x, lam=lam, rho=rho, prev_viol=viol_new), ok

    g0, jac0 = full_lin(delta0)
    row = jnp.max(jnp.sum(jac0 * jac0, axis=1), initial=0.0)
    rho0 = 10.0 / jnp.maximum(row, jnp.finfo(delta0.dtype).tiny)
    rho_max = rho0 * (1e8 if delta0.dtype == jnp.float64 else 1e5)
    lam_full = jnp.zeros_like(g0).at[: lam0.shape[0]].set(lam0)
    state = _AlState(
        delta0,
        lam_full,
        rho0,
        jnp.max(jnp.maximum(-g0, 0.0), initial=0.0),
        jnp.int32(opts.max_iters),
        jnp.asarray(False),
        jnp.int32(0),
    )
    state = _iterate(outer, state, opts)
    m = lam0.shape[0]
    return state.delta, state.lam[:m], state.iterations


def _interior_method(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg):
    """Returns delta, lam, iterations and, computed on its banded structure, the violation
    and KKT residual at the answer."""
    return _interior.solve(
        prob,
        predictor,
        opts,
        delta0,
        lam0,
        tol,
        feas_tol,
        reg,
        box=_box,
        kkt=_kkt_from,
        iterate=_iterate,
    )


_SOLVERS = {"sqp": _sqp, "auglag": _auglag, "interior": _interior_method}
# Methods that compute their own start (the cold multipliers) and their own violation and
# KKT residual at the answer: no dense linearisation before or after the solve, which costs
# about one of their iterations.
_BANDED = frozenset({"interior"})


# ----------------------------------------------------------------------------------------
# The optimality function for implicit differentiation.


def _optimality(predictor_def, mode, reg_rel, z, prob_args):
    """KKT conditions on the active set (see the module docstring), with the regulariser
    in the linearisation only: the term -reg (lam - stop_gradient(lam)) is zero in value,
    reg = reg_rel max_i ||J_i||^2 at the solution (the system that is solved). The last of
    `prob_args` is the forward solver's own regulariser, unused here."""
    delta, lam = z
    prob = _problem_from_args(prob_args[:-1])
    predictor = predictor_def(prob.predictor_leaves)
    lo, hi = _box(prob)
    g, vjp = jax.vjp(lambda x: _residuals(prob, predictor, mode, x), delta)
    (jtl,) = vjp(lam)
    (jac,) = jax.vmap(vjp)(jnp.eye(g.shape[0], dtype=g.dtype))
    reg = jax.lax.stop_gradient(
        reg_rel * jnp.maximum(jnp.max(jnp.sum(jac * jac, axis=(1, 2))), jnp.finfo(g.dtype).tiny)
    )
    jtl_c = jax.lax.stop_gradient(jtl)
    at_hi = jtl_c >= jax.lax.stop_gradient(hi)
    at_lo = jtl_c <= jax.lax.stop_gradient(lo)
    a = prob.actions[:, :3]
    if prob.bound is None:
        stationarity = delta - jtl
    else:
        bound = jnp.broadcast_to(prob.bound, delta.shape)
        stationarity = jnp.where(
            at_hi, a + delta - bound, jnp.where(at_lo, a + delta + bound, delta - jtl)
        )
    active = jax.lax.stop_gradient(lam) > 0
    lam_rows = jnp.where(active, g - reg * (lam - jax.lax.stop_gradient(lam)), lam)
    return stationarity, lam_rows


def _problem_from_args(args):
    return _Problem(*args)


# ----------------------------------------------------------------------------------------
# The public entry point.


def _tolerances(dtype, opts):
    f64 = dtype == jnp.float64
    tol = opts.tol if opts.tol is not None else (1e-7 if f64 else 1e-4)
    feas = opts.feas_tol if opts.feas_tol is not None else (1e-7 if f64 else 1e-5)
    reg_rel = 1e-13 if f64 else 1e-6
    return tol, feas, reg_rel


def _all_finite(tree) -> jax.Array:
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if _is_float_array(x)]
    return jnp.all(jnp.asarray([jnp.all(jnp.isfinite(x)) for x in leaves] + [True]))


def _is_float_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.inexact)


def _sanitize(tree, fill=0.0):
    return jax.tree_util.tree_map(
        lambda x: jnp.where(jnp.isfinite(x), x, fill) if _is_float_array(x) else x, tree
    )


def _partition(predictor):
    """Array leaves of the predictor (differentiable) and a function rebuilding it."""
    leaves, treedef = jax.tree_util.tree_flatten(predictor)
    is_arr = [isinstance(x, (jax.Array, np.ndarray)) for x in leaves]
    dyn = [x for x, a in zip(leaves, is_arr, strict=True) if a]
    static = [None if a else x for x, a in zip(leaves, is_arr, strict=True)]

    def rebuild(dyn_leaves):
        it = iter(dyn_leaves)
        full = [next(it) if a else s for s, a in zip(static, is_arr, strict=True)]
        return jax.tree_util.tree_unflatten(treedef, full)

    return dyn, rebuild


def _solve(opts, actions, p0, obstacles, config, predictor, init, bound):
    # Full-precision matmuls: a GPU's default for float32 (TF32, 10-bit mantissa) leaves
    # errors near 1e-3 relative in the linearisations, far above the KKT tolerances, and the
    # test then fails on instances it passes on the CPU (SQP converged on 76.8 % of the
    # benchmark's instances on an H100 against 97.9 % on the CPU). No effect on CPUs.
    with jax.default_matmul_precision("highest"):
        return _solve_at_full_precision(
            opts, actions, p0, obstacles, config, predictor, init, bound
        )


def _solve_at_full_precision(opts, actions, p0, obstacles, config, predictor, init, bound):
    dtype = actions.dtype
    h = actions.shape[0]
    k = obstacles.centers.shape[0]
    hc = h if opts.mode == "trajectory" else 1
    tol, feas_tol, reg_rel = _tolerances(dtype, opts)
    pred_leaves, rebuild = _partition(predictor)

    warm = None if init is None else (init.delta, init.multipliers)
    raw = (actions, p0, obstacles, config, pred_leaves, bound, warm)
    finite = _all_finite(raw)
    # Sanitise before solving so that a non-finite chunk computes on harmless numbers: its
    # output is replaced below, and its gradient contributions are exact zeros, not NaN.
    actions_s = _sanitize(actions)
    p0_s = _sanitize(p0)
    obstacles_s = geometry.Spheres(
        _sanitize(obstacles.centers), _sanitize(obstacles.radii, fill=1.0)
    )
    config_s = jax.tree_util.tree_map(
        lambda x, fill: jnp.where(jnp.isfinite(x), x, fill),
        config,
        barriers.SafetyConfig(
            semi_axes=jnp.full_like(config.semi_axes, 0.1),
            d_safe=jnp.zeros_like(config.d_safe),
            gamma=jnp.ones_like(config.gamma),
            distance=config.distance,
        ),
    )
    pred_s = _sanitize(pred_leaves, fill=1.0)
    bound_s = None if bound is None else _sanitize(bound, fill=1.0)
    prob = _Problem(actions_s, p0_s, obstacles_s, config_s, pred_s, bound_s)

    zeros = jnp.zeros((h, 3), dtype)
    lo, hi = _box(prob)

    if k == 0:
        # Nothing to avoid: the bounds alone, whose min-norm answer is the projection.
        delta = jnp.clip(zeros, lo, hi)
        lam = jnp.zeros((hc, 0), dtype)
        viol = _violation(jnp.zeros((0,), dtype), delta, lo, hi)
        return _finish(
            opts,
            prob,
            finite,
            actions_s,
            delta,
            lam,
            jnp.int32(0),
            viol,
            jnp.asarray(0.0, dtype),
            jnp.asarray(True),
            jnp.asarray(False),
        )

    predictor_s = rebuild(pred_s)
    positions0 = predictor_s(actions_s, p0_s)
    b0 = barriers.barrier_values(positions0[:1], obstacles_s, config_s)
    start_unsafe = jnp.any(b0 < 0)

    in_box = jnp.all(lo <= 0) & jnp.all(hi >= 0)
    if init is None:
        delta0 = jnp.clip(zeros, lo, hi)
    else:
        delta0 = jnp.clip(_sanitize(init.delta).astype(dtype), lo, hi)
    banded = opts.method in _BANDED
    # The banded methods start themselves (zero multipliers ask for their cold start) and
    # need no regulariser; the others get one linearisation at the start, which serves the
    # safety test, the cold multipliers and SQP's regulariser (each used to cost its own: a
    # third of a short solve's time).
    reg = jnp.zeros((), dtype)
    if not banded:
        g_start, jac0 = _linearize(prob, predictor_s, opts.mode, delta0)
        # Scale-aware regulariser for SQP's reduced systems: relative to the largest ||J_i||^2.
        reg = jax.lax.stop_gradient(
            reg_rel * jnp.maximum(jnp.max(jnp.sum(jac0 * jac0, axis=1)), jnp.finfo(dtype).tiny)
        )
    if init is not None:
        lam0 = jnp.maximum(_sanitize(init.multipliers).astype(dtype).reshape(-1), 0.0)
    elif banded:
        lam0 = jnp.zeros((hc * k,), dtype)
    else:
        lam0 = _cold_multipliers(g_start, jac0, delta0)
    # A cold dense start has g(0) already (delta0 = 0 whenever the chunk is inside the box).
    cold_dense = init is None and not banded
    g_zero = g_start if cold_dense else _residuals(prob, predictor_s, opts.mode, zeros)
    safe0 = (jnp.min(g_zero) >= 0) & in_box

    solver = _SOLVERS[opts.method]

    def run(z0, *args):
        p = _Problem(*args[:-1])
        out = solver(p, rebuild(p.predictor_leaves), opts, z0[0], z0[1], tol, feas_tol, args[-1])
        return out[:2], out[2:]

    args = tuple(prob) + (reg,)
    z0 = (delta0, lam0)
    if opts.diff == "implicit":
        # Positional array pytrees only: jaxopt would trace keyword defaults.
        opt_fun = lambda z, *a: _optimality(rebuild, opts.mode, reg_rel, z, a)  # noqa: E731
        (delta, lam), aux = _implicit.custom_root(opt_fun)(
            lambda z, *a: run(jax.lax.stop_gradient(z), *a)
        )(z0, *args)
    else:
        (delta, lam), aux = run(z0, *args)

    delta = jnp.where(safe0, zeros, delta)
    lam = jnp.where(safe0, 0.0, lam)
    iters = jnp.where(safe0, 0, aux[0])
    if banded:
        # At delta = 0 (safe0) every row holds and the box contains 0.
        viol = jnp.where(safe0, 0.0, aux[1])
        kkt = jnp.where(safe0, 0.0, aux[2])
    else:
        g, jac = _linearize(prob, predictor_s, opts.mode, delta)
        viol = _violation(g, delta, lo, hi)
        kkt = jnp.where(safe0, 0.0, _kkt(delta, lam, g, jac, lo, hi))
    converged = safe0 | ((viol <= feas_tol) & (kkt <= tol))
    return _finish(
        opts,
        prob,
        finite,
        actions_s,
        delta,
        lam.reshape(hc, k),
        iters,
        viol,
        kkt,
        converged,
        start_unsafe,
        feas_tol=feas_tol,
    )


def _finish(
    opts,
    prob,
    finite,
    actions_s,
    delta,
    lam,
    iters,
    viol,
    kkt,
    converged,
    start_unsafe,
    feas_tol=None,
):
    dtype = actions_s.dtype
    feasible = viol <= (feas_tol if feas_tol is not None else 0.0)
    status = jnp.where(converged, Status.SUCCESS, Status.MAX_ITERS)
    status = jnp.where(feasible | converged, status, Status.INFEASIBLE)
    status = jnp.where(start_unsafe, Status.START_UNSAFE, status)
    status = jnp.where(finite, status, Status.NONFINITE_INPUT).astype(jnp.int32)
    delta = jnp.where(finite, delta, 0.0).astype(dtype)
    corrected = actions_s + _pad(delta, actions_s.shape[1])
    return Correction(
        actions=corrected,
        delta=delta,
        max_violation=jnp.where(finite, viol, jnp.inf).astype(dtype),
        iterations=jnp.where(finite, iters, 0).astype(jnp.int32),
        converged=finite & converged,
        status=status,
        multipliers=jnp.where(finite, lam, 0.0).astype(dtype),
        kkt_residual=jnp.where(finite, kkt, 0.0).astype(dtype),
    )


def _validate(
    actions, p0, obstacles, config, predictor, mode, method, max_iters, action_bound, diff, init
):
    if mode not in barriers._MODES:
        raise ValueError(f"mode must be one of {barriers._MODES}; got {mode!r}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if diff not in _DIFFS:
        raise ValueError(f"diff must be one of {_DIFFS}; got {diff!r}")
    if not isinstance(max_iters, (int, np.integer)) or isinstance(max_iters, bool) or max_iters < 1:
        raise ValueError(f"max_iters must be a positive int (static); got {max_iters!r}")
    if not hasattr(actions, "shape") or len(actions.shape) != 2 or actions.shape[1] < 3:
        shape = getattr(actions, "shape", None)
        raise ValueError(f"actions must have shape (H, d) with d >= 3; got shape {shape}")
    if actions.shape[0] < 1:
        raise ValueError(f"actions must have at least one row (H >= 1); got shape {actions.shape}")
    if not jnp.issubdtype(actions.dtype, jnp.floating):
        raise ValueError(f"actions must be a floating-point array; got dtype {actions.dtype}")
    if not isinstance(obstacles, geometry.Spheres):
        raise ValueError(f"obstacles must be jaxsafe.Spheres; got {type(obstacles).__name__}")
    _checks.check_type("config", config, barriers.SafetyConfig, "jaxsafe.SafetyConfig")
    from jaxsafe.dynamics import SingleIntegrator  # local: dynamics does not import solvers

    if method == "interior" and not isinstance(predictor, SingleIntegrator):
        raise ValueError(
            "method='interior' solves the single integrator's banded problem and needs a "
            f"jaxsafe.SingleIntegrator predictor; got {type(predictor).__name__}. Use "
            "method='sqp' or 'auglag' for other predictors."
        )
    if isinstance(predictor, SingleIntegrator) and _checks.is_concrete(p0):
        _checks.check_shape("p0", p0, (3,))
    _checks.check_finite_tree("p0", p0)
    _checks.check_predictor_output(predictor, *actions.shape, actions.dtype, p0)
    if action_bound is not None and _checks.is_concrete(action_bound):
        arr = np.asarray(action_bound)
        if arr.shape not in ((), (3,)):
            raise ValueError(f"action_bound must be a scalar or shape (3,); got shape {arr.shape}")
        _checks.check_range("action_bound", arr, low=0.0, low_inclusive=False)
    if init is not None:
        if not isinstance(init, Correction):
            raise ValueError(f"init must be a Correction (or None); got {type(init).__name__}")
        if tuple(init.delta.shape) != (actions.shape[0], 3):
            raise ValueError(
                f"init.delta must have shape ({actions.shape[0]}, 3); got {init.delta.shape}"
            )


def correct(
    actions: jax.Array,
    p0: Any,
    obstacles: geometry.Spheres,
    config: barriers.SafetyConfig,
    predictor: Callable[[jax.Array, Any], jax.Array],
    *,
    mode: str = "trajectory",
    method: str = DEFAULT_METHOD,
    max_iters: int | None = None,
    init: Correction | None = None,
    action_bound: Any = None,
    diff: str = "implicit",
    inner_iters: int = 3,
    qp_iters: tuple[int, int] | None = None,
    curvature: bool = True,
    tol: float | None = None,
    feas_tol: float | None = None,
) -> Correction:
    """The minimum-norm correction of one action chunk (paper eq. 11).

    Solves  min ||delta||^2  s.t.  B_j(a + delta) >= (1 - gamma) B_{j-1}(a + delta)  for
    j = 1..H ("trajectory") or j = 1 ("single_step") and every obstacle, and optionally
    |a[:, :3] + delta| <= action_bound. Works under jit, vmap, scan and grad; batch by vmap.

    Args:
      actions: (H, d) chunk, d >= 3, in the predictor's input units.
      p0: the predictor's state ((3,) end-effector position, metres, for SingleIntegrator).
      obstacles: K spheres; K = 0 returns the chunk unchanged (up to the action bounds).
      config: safety parameters; gamma, d_safe, semi_axes are differentiable.
      predictor: `(actions (H, d), p0) -> (H+1, 3)` positions, metres, differentiable by jax.
      mode: "trajectory" (paper) or "single_step". Static.
      method: "sqp" (default), "auglag" or "interior" (`SingleIntegrator` only). Static.
      max_iters: SQP iterations / AL outer iterations / interior-point iterations (static;
        30 / 12 / 20 by default, 30 for the interior point with action bounds).
      init: a previous `Correction` (delta and multipliers) to warm-start from, e.g. the
        previous Euler step's. Same H, K and mode.
      action_bound: () or (3,) > 0: |a[:, :3] + delta| <= action_bound, action units.
      diff: "implicit" (KKT implicit function theorem, reverse mode) or "unrolled".
      inner_iters: AL inner Gauss-Newton steps per outer step. Static.
      qp_iters: (projected-gradient, active-set) steps of the SQP's dual QP; (0, 6), or
        (0, 15) with action bounds, by default. Static.
      curvature: SQP: precondition each QP with the (damped) Hessian of the
        Lagrangian (True, default), or project in the plain Euclidean metric (False:
        no factorisations per iteration; converges linearly where the barriers' curvature
        times the multipliers is small). Interior point: keep the Lagrangian curvature in
        the Newton matrix where it stays positive definite (True), or Gauss-Newton steps
        (False). Static.
      tol: KKT tolerance for `converged` (1e-7 float64, 1e-4 float32 by default).
      feas_tol: feasibility tolerance, metres (1e-7 float64, 1e-5 float32 by default).
    Returns:
      A `Correction`; see its docstring and `Status` for the fallbacks.
    Raises:
      ValueError: for malformed concrete input (checked eagerly; traced values pass).
    """
    if max_iters is None:
        max_iters = _DEFAULT_ITERS.get(method, 10)
        if method == "interior" and action_bound is not None:
            # The 6H bound rows start far inside; a binding bound took 23 iterations on the
            # hard-setting test case.
            max_iters = 30
    _validate(
        actions, p0, obstacles, config, predictor, mode, method, max_iters, action_bound, diff, init
    )
    for name, value in (("inner_iters", inner_iters),):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int; got {value!r}")
    if qp_iters is None:
        # Bound rows (6H of them) need more active-set steps to settle (measured).
        qp_iters = (0, 15) if action_bound is not None else (0, 6)
    if len(qp_iters) != 2 or min(qp_iters) < 0 or sum(qp_iters) < 1:
        raise ValueError(f"qp_iters must be two non-negative ints, not both 0; got {qp_iters!r}")
    opts = _Options(
        mode=mode,
        method=method,
        max_iters=int(max_iters),
        inner_iters=int(inner_iters),
        pg_iters=int(qp_iters[0]),
        as_iters=int(qp_iters[1]),
        diff=diff,
        has_bound=action_bound is not None,
        curvature=bool(curvature),
        tol=tol,
        feas_tol=feas_tol,
    )
    bound = None
    if action_bound is not None:
        bound = jnp.asarray(action_bound, actions.dtype)
    return _solve(opts, actions, p0, obstacles, config, predictor, init, bound)
