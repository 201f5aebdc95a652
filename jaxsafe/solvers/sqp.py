"""Sequential projection (SQP) for the minimum-norm correction, for any predictor.

At each iterate, linearise g and solve the QP
  min 1/2 ||d||^2  s.t.  g + J (d - delta) >= 0,  lo <= d <= hi
through its dual  max_{lam >= 0}  b.lam - 1/2||d(lam)||^2  with d(lam) = clip(J^T lam, lo, hi):
Jacobi-scaled projected-gradient ascent (monotone, because diag(row sums |J J^T|) majorises
J J^T), then semismooth-Newton active-set refinement (the reduced system on the active set,
regularised, accepted only when the dual objective rises). The step to the QP solution is
scaled by backtracking on the l1 merit 1/2||x||^2 + mu sum(g^-). With `curvature`, each QP
is preconditioned by the damped Hessian of the Lagrangian.

Dense in the correction (O(m n^2) per iteration), generic in the predictor: the method for
predictors without banded structure, and the polish of every other method's unconverged
chunks (`jaxsafe.solvers.problem.polish`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe.solvers import problem

__all__ = ["SQP", "solve"]


@dataclasses.dataclass(frozen=True)
class SQP:
    """Options of the SQP method (static; hashable).

    Attributes:
      max_iters: outer iterations (linearisations); 30 by default.
      qp_iters: (projected-gradient, active-set) steps of each dual QP; None: (0, 6), or
        (0, 15) with action bounds, whose 6H rows need more active-set steps to settle.
      curvature: precondition each QP with the damped Hessian of the Lagrangian (True), or
        project in the plain Euclidean metric (False: no factorisation per iteration;
        linear convergence where the barriers' curvature times the multipliers is small).
    """

    name: ClassVar[str] = "sqp"
    banded: ClassVar[bool] = False
    dense_start: ClassVar[bool] = True
    measures_itself: ClassVar[bool] = False
    model_fallbacks: ClassVar[bool] = False
    max_iters: int = 30
    qp_iters: tuple[int, int] | None = None
    curvature: bool = True

    def resolved(self, has_bound: bool) -> SQP:
        """These options with the defaults that depend on the problem filled in."""
        if self.qp_iters is not None:
            return self
        return dataclasses.replace(self, qp_iters=(0, 15) if has_bound else (0, 6))

    def validate(self) -> None:
        problem.check_positive_int("SQP.max_iters", self.max_iters)
        q = self.qp_iters
        if q is not None and (len(q) != 2 or min(q) < 0 or sum(q) < 1):
            raise ValueError(f"qp_iters must be two non-negative ints, not both 0; got {q!r}")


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

    lam, _ = jax.lax.scan(pg_step, lam0, None, length=opts.method.qp_iters[0])
    lam, _ = jax.lax.scan(as_step, lam, None, length=opts.method.qp_iters[1])
    return lam


class _SqpState(NamedTuple):
    delta: jax.Array
    lam: jax.Array  # (m + box rows,)
    mu: jax.Array
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def solve(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg, budget=None):
    lo, hi = problem.box(prob)
    mode = opts.mode
    n = delta0.size
    alphas = jnp.asarray(problem.ALPHAS, delta0.dtype)
    eye = jnp.eye(n, dtype=delta0.dtype)

    def merit(x, mu):
        g = problem.residuals(prob, predictor, mode, x)
        return 0.5 * jnp.sum(x * x) + mu * jnp.sum(jnp.maximum(-g, 0.0))

    def step(state):
        x = state.delta.reshape(-1)
        g, jac, positions, values, jac_p = problem.linearize(
            prob, predictor, mode, state.delta, True
        )
        m = g.shape[0]
        lam_g = state.lam[:m]
        ok = (problem.violation(g, state.delta, lo, hi) <= feas_tol) & (
            problem.kkt(state.delta, lam_g, g, jac, lo, hi) <= tol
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
        if opts.method.curvature:
            w = problem.lagrangian_hessian(prob, mode, lam_g, positions, values, jac_p)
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
        if opts.method.curvature:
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
        alpha = alphas[problem.merit_search(merits, slope)]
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
    state = problem.iterate(step, state, opts, budget=budget)
    return state.delta, state.lam[: lam0.shape[0]], state.iterations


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
