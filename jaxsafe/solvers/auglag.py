"""Safeguarded augmented Lagrangian for the minimum-norm correction, for any predictor.

Gauss-Newton inner steps on the augmented Lagrangian (its Hessian I + rho J_A^T J_A is
positive definite by construction, no eigenvalue fix), first-order multiplier updates, and
the penalty raised x10 only when the violation did not fall to a quarter (a fixed x5-x10
schedule makes the multipliers blow up on this problem). Action bounds enter as linear
constraints. Cheap per iteration and robust from far away; its answers are polished by SQP
where they do not pass the KKT test (`jaxsafe.solvers.problem.polish`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe.solvers import problem

__all__ = ["AugLag", "solve"]


@dataclasses.dataclass(frozen=True)
class AugLag:
    """Options of the augmented Lagrangian (static; hashable).

    Attributes:
      max_iters: outer iterations (multiplier updates); 12 by default.
      inner_iters: Gauss-Newton steps on the augmented Lagrangian per outer iteration.
    """

    name: ClassVar[str] = "auglag"
    banded: ClassVar[bool] = False
    dense_start: ClassVar[bool] = True
    measures_itself: ClassVar[bool] = False
    model_fallbacks: ClassVar[bool] = False
    max_iters: int = 12
    inner_iters: int = 3

    def resolved(self, has_bound: bool) -> AugLag:
        del has_bound
        return self

    def validate(self) -> None:
        problem.check_positive_int("AugLag.max_iters", self.max_iters)
        problem.check_positive_int("inner_iters", self.inner_iters)


class _AlState(NamedTuple):
    delta: jax.Array
    lam: jax.Array  # (m + box,) all constraints, box rows last
    rho: jax.Array
    prev_viol: jax.Array
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def solve(prob, predictor, opts, delta0, lam0, tol, feas_tol, reg, budget=None):
    del reg
    lo, hi = problem.box(prob)
    mode = opts.mode
    n = delta0.size
    alphas = jnp.asarray(problem.ALPHAS, delta0.dtype)
    eye = jnp.eye(n, dtype=delta0.dtype)

    def full(x):
        g = problem.residuals(prob, predictor, mode, x)
        if opts.has_bound:
            flat = x.reshape(-1)
            g = jnp.concatenate([g, hi.reshape(-1) - flat, flat - lo.reshape(-1)])
        return g

    def full_lin(x):
        g, jac = problem.linearize(prob, predictor, mode, x)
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
        alpha = alphas[problem.merit_search(values, grad @ p)]
        new = x + alpha * p.reshape(x.shape)
        return (jnp.where(jnp.all(jnp.isfinite(new)), new, x), lam, rho), None

    def outer(state):
        g, jac = full_lin(state.delta)
        m = g.shape[0] - (2 * n if opts.has_bound else 0)
        lam_bar = state.lam[:m]
        viol = jnp.max(jnp.maximum(-g, 0.0), initial=0.0)
        kkt = problem.kkt(state.delta, lam_bar, g[:m], jac[:m], lo, hi)
        ok = (viol <= feas_tol) & (kkt <= tol)
        (x, _, _), _ = jax.lax.scan(
            inner, (state.delta, state.lam, state.rho), None, length=opts.method.inner_iters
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
    state = problem.iterate(outer, state, opts, budget=budget)
    m = lam0.shape[0]
    return state.delta, state.lam[:m], state.iterations
