"""Sequential linearisation of the predictor, for predictors that are costly to evaluate.

The dense methods evaluate and differentiate the predictor at every inner step, line-search
trial and linearisation, so a costly one (an MJX rollout of the arm) appears in the
compiled program many times and is run dozens of times per correction. This method
linearises the predictor once per round, around the current answer a_r = a + delta_r,

  P_r(a') = P(a_r) + dP/da(a_r) (a' - a_r)[:, :3]      every output leaf (link capsules too),

keeps the barriers nonlinear, and solves the correction on that model with an inner method
(with `inner_fallbacks` its fallbacks too, all on the model, where a rollout is a matrix
product). The next round linearises at the answer. P_r agrees with P in value and first
derivative at a_r, so the KKT test of the true problem at (delta_r, lam_r) is the model's
at that point: a round measures the previous answer on the true problem and stops where
it passes. A fixed point
is a KKT point of the true problem, and implicit differentiation uses the true
predictor's optimality conditions (`jaxsafe.solvers.api`).

The predictor enters the program once per round's linearisation (`jax.jacfwd` over the
chunk's 3H translation entries), where the augmented Lagrangian holds it once per call
site; on the true predictor only the last fallback (`jaxsafe.solvers.problem.restore`)
runs. docs/solvers.md has the measurements.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe import barriers
from jaxsafe.solvers import auglag, problem

__all__ = ["Linearized", "LinearizedPredictor", "solver"]


@dataclasses.dataclass(frozen=True)
class Linearized:
    """Options of the sequential linearisation (static; hashable).

    Attributes:
      max_iters: rounds (linearisations of the predictor); 20 by default.
      inner: the method solving each round's model, with its own options and fallbacks
        (`AugLag()` by default; `SQP(...)` works too).
      unsafe_start_rounds: the rounds of a chunk whose start is already inside a margin
        (START_UNSAFE, where the chain's first row cannot hold and no round passes the
        test): its answer is a best effort, and under vmap the batch would otherwise wait
        for its full budget.
      inner_fallbacks: run the fallbacks (SQP from the model's answer, then from zero) on
        each round's model where its solve did not converge (off by default: the next
        round re-linearises and continues from the answer, and under vmap a fallback pass
        holds the whole batch; docs/solvers.md has the measurements). The last fallback
        on the true predictor (`problem.restore`) runs either way.
    """

    name: ClassVar[str] = "linearized"
    banded: ClassVar[bool] = False
    dense_start: ClassVar[bool] = False
    measures_itself: ClassVar[bool] = True
    # Its fallbacks run on the model inside each round; on the true predictor only the
    # last one (restore) runs.
    model_fallbacks: ClassVar[bool] = True
    max_iters: int = 20
    inner: Any = auglag.AugLag()
    unsafe_start_rounds: int = 3
    inner_fallbacks: bool = False

    def resolved(self, has_bound: bool) -> Linearized:
        return dataclasses.replace(self, inner=self.inner.resolved(has_bound))

    def validate(self) -> None:
        problem.check_positive_int("Linearized.max_iters", self.max_iters)
        problem.check_positive_int("unsafe_start_rounds", self.unsafe_start_rounds)
        if not isinstance(self.inner_fallbacks, bool):
            raise ValueError(
                f"Linearized.inner_fallbacks must be a bool; got {self.inner_fallbacks!r}"
            )
        if getattr(self.inner, "banded", True) or getattr(self.inner, "model_fallbacks", False):
            raise ValueError(
                "Linearized.inner must be a dense method's options (AugLag(...) or SQP(...)); "
                f"got {type(self.inner).__name__}"
            )
        self.inner.validate()


@dataclasses.dataclass(frozen=True)
class LinearizedPredictor:
    """`P(a_r) + J (a' - a_r)[:, :3]` for every output leaf of a predictor (a pytree of
    arrays, usable wherever a predictor is).

    Attributes:
      values: the predictor's output at a_r ((H+1, 3) positions or an `ArmTrajectory`).
      jacobian: per output leaf, its derivative in the chunk's translation: leaf shape +
        (H, 3).
      at: (H, 3) a_r[:, :3], the translation the model is exact at.
    """

    values: Any
    jacobian: Any
    at: jax.Array

    @classmethod
    def of(cls, predictor, actions: jax.Array, state: Any) -> LinearizedPredictor:
        """The linearisation of `predictor` at `actions` (H, d) from `state`."""
        at = actions[:, :3]

        def outputs(x):
            out = predictor(actions.at[:, :3].set(x), state)
            return out, out

        jacobian, values = jax.jacfwd(outputs, has_aux=True)(at)
        return cls(values, jacobian, at)

    def __call__(self, actions: jax.Array, state: Any) -> Any:
        del state  # the model is of one state
        dx = actions[:, :3] - self.at
        return jax.tree_util.tree_map(
            lambda v, j: v + jnp.tensordot(j, dx, axes=2), self.values, self.jacobian
        )


jax.tree_util.register_dataclass(
    LinearizedPredictor, data_fields=["values", "jacobian", "at"], meta_fields=[]
)


class _State(NamedTuple):
    delta: jax.Array
    lam: jax.Array
    mu: jax.Array
    # The last linearisation's point, multipliers and its measures on the true problem:
    # what `solve` returns, so that no rollout beyond the rounds' is needed to measure it.
    measured: tuple
    iterations: jax.Array
    done: jax.Array
    k: jax.Array


def solver(correct):
    """The method's `solve`, whose rounds solve their model with `correct` (the api's entry
    point, given by the api: this module does not import it)."""
    return functools.partial(solve, correct)


def solve(
    correct, prob, predictor, opts, delta0, lam0, tol, feas_tol, reg, polish_on=True, budget=None
):
    """Rounds of (linearise at a + delta, test, solve on the model, step); -> (delta, lam,
    linearisations, violation, KKT residual) at the last point linearised, which is the
    answer: `opts.max_iters` linearisations, the last of which only measures. The step to
    the model's answer is scaled by backtracking on the true predictor's l1 merit
    1/2 ||x||^2 + mu sum(g^-), as SQP's, except where the full step is feasible: a full
    step may cycle where the predictor bends within the correction.

    `polish_on` (bool, may be traced) is `correct`'s switch of the fallbacks, which this
    method runs inside each round on its model: off (the sampler's guidance steps), the
    rounds solve their models without them. A chunk whose start is inside a margin
    (START_UNSAFE: the chain's first row cannot hold, so the model's problem has no
    feasible point whenever the margin is deeper than one step can leave) runs its few
    rounds without them too: they would spend their whole budgets on it, and under vmap
    every other chunk of the batch would wait for them.
    """
    del reg
    hc = delta0.shape[0] if opts.mode == "trajectory" else 1
    k = lam0.shape[0] // hc
    lo, hi = problem.box(prob)
    alphas = jnp.asarray(problem.ALPHAS, delta0.dtype)

    def step(state):
        delta = state.delta
        model = LinearizedPredictor.of(predictor, problem.shifted(prob, delta), prob.p0)
        # The model's value and first derivative are the predictor's at delta: this is the
        # true problem's test.
        g, jac = problem.linearize(prob, model, opts.mode, delta)
        viol = problem.violation(g, delta, lo, hi)
        kkt = problem.kkt(delta, state.lam, g, jac, lo, hi)
        ok = (viol <= feas_tol) & (kkt <= tol)
        measured = (delta, state.lam, viol, kkt)
        # B_0 does not depend on the actions: a start inside a margin stays so.
        b0 = barriers.barrier_values(model.values, prob.obstacles, prob.config)[0]
        unsafe_start = jnp.any(b0 < 0)
        stop = ok | (unsafe_start & (state.k >= opts.method.unsafe_start_rounds - 1))
        zero = jnp.zeros((), delta.dtype)
        start = problem.Correction(
            actions=prob.actions,
            delta=delta,
            max_violation=zero,
            iterations=jnp.int32(0),
            converged=jnp.asarray(False),
            status=jnp.int32(0),
            multipliers=state.lam.reshape(hc, k),
            kkt_residual=zero,
        )
        inner = correct(
            prob.actions,
            prob.p0,
            prob.obstacles,
            prob.config,
            model,
            mode=opts.mode,
            method=opts.method.inner,
            init=start,
            action_bound=prob.bound,
            polish=(jnp.asarray(polish_on) & ~unsafe_start)
            if opts.method.inner_fallbacks
            else False,
            tol=tol,
            feas_tol=feas_tol,
        )
        lam = inner.multipliers.reshape(-1)
        p = inner.delta - delta
        mu = jnp.maximum(state.mu, 2.0 * jnp.max(lam, initial=0.0))
        slope = jnp.sum(delta * p) - mu * jnp.sum(jnp.maximum(-g, 0.0))
        # The full step and the backtracked ones on the predictor; at the current answer
        # g is the predictor's already (the model is exact there).
        trials = delta[None] + alphas[:, None, None] * p[None]
        g_trials = jax.vmap(lambda x: problem.residuals(prob, predictor, opts.mode, x))(trials)
        points = jnp.concatenate([delta[None], trials])
        gs = jnp.concatenate([g[None], g_trials])
        merits = 0.5 * jnp.sum(points * points, axis=(1, 2)) + mu * jnp.sum(
            jnp.maximum(-gs, 0.0), axis=1
        )
        # The full step wherever it is feasible (to the tolerance): near the answer a full
        # step may raise the l1 merit by the constraints' curvature (the Maratos effect)
        # and the Armijo test would stall the steps that converge fast; a step that
        # overshoots into an obstacle is still cut back.
        full = problem.violation(g_trials[0], trials[0], lo, hi) <= feas_tol
        alpha = jnp.where(full, 1.0, alphas[problem.merit_search(merits, slope)])
        new = delta + alpha * p
        finite = jnp.all(jnp.isfinite(new)) & jnp.all(jnp.isfinite(lam))
        new = jnp.where(finite, new, delta)
        lam = jnp.where(finite, lam, state.lam)
        # Where ok, `iterate` keeps the state but takes `measured`: the answer's measures.
        return state._replace(delta=new, lam=lam, mu=mu, measured=measured), stop

    inf = jnp.asarray(jnp.inf, delta0.dtype)
    state = _State(
        delta0,
        lam0,
        jnp.zeros((), delta0.dtype),
        (delta0, lam0, inf, inf),
        jnp.int32(opts.max_iters),
        jnp.asarray(False),
        jnp.int32(0),
    )
    state = problem.iterate(step, state, opts, budget=budget)
    delta, lam, viol, kkt = state.measured
    return delta, lam, state.iterations, viol, kkt
