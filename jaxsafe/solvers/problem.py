"""The correction problem that every solver shares (paper eq. 10), and what surrounds it.

Notation (single chunk; batch with `jax.vmap`):
  H, d         chunk length and action dimension (d >= 3; dims 0..2 are translational)
  K            number of obstacles;  Hc = H ("trajectory") or 1 ("single_step")
  m = Hc * K   number of CBF constraints;  n = 3 H correction variables
  a            (H, d) the input chunk, in the predictor's input units
  delta        (H, 3) the correction on a[:, :3], same units
  g(delta)     (m,) residuals of the CBF chain (eq. 9) of the chunk a + delta, metres;
               g >= 0 is safe. The chain's one definition is `jaxsafe.barriers.chain_weights`
  J            (m, n) dg/d delta, metres per action unit
  lam          (m,) multipliers of g >= 0 for the objective 1/2 ||delta||^2
  lo, hi       (H, 3) box on delta from |a[:, :3] + delta| <= action_bound (optional)

Problem:   min 1/2 ||delta||^2   s.t.  g(delta) >= 0,  lo <= delta <= hi.

This module holds what the algorithms (`sqp`, `auglag`, `interior`, `linearized`) have in
common: the problem's data (`Problem`) and static settings (`Settings`), its
linearisation, the box, the convergence test (`kkt`, `violation`), the early-stopping loop
every algorithm's step runs in (`iterate`), the statuses, the fallbacks for chunks an
algorithm leaves unconverged (`polish`, `restore`), and the optimality conditions that
implicit differentiation uses. An algorithm's options class declares what `correct` does
around it: `banded` (the integrator's structure; its Gauss-Newton fallback),
`dense_start` (one dense linearisation at the start, for cold multipliers and SQP's
regulariser), `measures_itself` (it returns the violation and KKT residual of its answer)
and `model_fallbacks` (its fallbacks ran on its own model: on the true predictor only
`restore`; the sequential linearisation).

Status codes (`Status`, one per chunk; diffrax-RESULTS style, the worst that applies; each
code's `message` says what happened and what to do).

Fallbacks, in order, for a chunk whose solve did not pass the KKT test (`correct` runs
each as a stage of its own through `on_lanes`, for the chunks still unconverged, behind one
`any_lane` branch; docs/solvers.md):
  banded   for the banded method (the interior point), its Gauss-Newton steps and then its
           Newton steps with the curvature, each warm-started from the answer.
  polish   SQP (`jaxsafe.solvers.sqp`), warm-started from the answer and its multipliers,
           and where that does not converge SQP again from zero (an answer stuck at a poor
           stationary point of the nonconvex chain, e.g. between passing an obstacle on
           its left and on its right, is not left from its own neighbourhood). Each
           stage's result is kept if it converged, or if it is feasible where the answer
           was not. Under vmap only the chunks a stage serves run it: they are gathered
           into a batch of their own (`on_lanes`), so the batch's cost stays that of its
           primary method.
  restore  if still infeasible: the answer's translation scaled towards zero motion,
           a <- (1 - t) (a + delta) on dims 0..2, with the smallest t on a grid that makes
           the chain hold. Zero motion (t = 1) satisfies every constraint whenever p_0 is
           outside every margin (B_j = B_0 >= (1 - gamma) B_0), so a chunk that starts safe
           is never returned INFEASIBLE; it is MAX_ITERS (safe, not minimal).

Derivatives: `diff="implicit"` (default) differentiates the KKT conditions at the returned
point (`jaxsafe.solvers._implicit`, reverse mode): on the active set A the root is
  delta_i - (J^T lam)_i = 0 (free i),  a_i + delta_i = +-bound (i at a bound),
  g_A(delta) = 0,  lam_i = 0 (i not in A),
with -reg on the active multipliers' diagonal of the linearisation only (weakly active or
redundant constraints make those rows singular). Exact where the solve converged; the
statuses say where it did not. `diff="unrolled"` differentiates through the iterations
(forward and reverse mode) and runs no fallback.
"""

from __future__ import annotations

import enum
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import barriers, geometry

# Backtracking factors tried in parallel by the line searches (a fixed-cost search).
ALPHAS = tuple(0.5**i for i in range(8))
ARMIJO = 1e-4


_MESSAGES = {
    0: "converged: feasible to feas_tol and the KKT residual below tol. A chunk that was "
    "already safe is returned unchanged (delta exactly 0).",
    1: "safe but not certified minimal: feasible to feas_tol, but the KKT test did not pass "
    "within the budget and its fallbacks. The chunk may be corrected more than needed; "
    "raise max_iters, or treat derivatives through this chunk as unreliable.",
    2: "unsafe: no point feasible to feas_tol was found; the last iterate is returned and "
    "max_violation says by how much it violates. Do not execute it (brake, or replan).",
    3: "p_0 is already inside some obstacle's margin (B_0 < 0): the chain was solved as "
    "posed (B_j must recover at rate gamma), but no correction can make p_0 itself safe.",
    4: "NaN or inf in the actions, state, obstacles, config or bounds: the chunk is returned "
    "with non-finite entries set to 0, delta = 0 and max_violation = inf. Check the inputs.",
}


class Status(enum.IntEnum):
    """Per-chunk outcome of `jaxsafe.correct` (and of `jaxsafe.sample`'s draws).

    `Status(code).message` says what happened and what to do.
    """

    SUCCESS = 0
    MAX_ITERS = 1
    INFEASIBLE = 2
    START_UNSAFE = 3
    NONFINITE_INPUT = 4

    @property
    def message(self) -> str:
        return _MESSAGES[int(self)]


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
      multipliers: (Hc, K) multipliers of the CBF constraints ((Hc, (1+L+C) K) for an arm
        predictor's `ArmTrajectory`; objective 1/2||delta||^2), action units^2 per metre;
        pass the whole `Correction` as `init` to warm-start.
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


class Settings(NamedTuple):
    """Static settings of one solve (hashable); changing any recompiles.

    mode: "trajectory" or "single_step"; method: the algorithm's options object
    (`SQP`, `AugLag` or `Interior`) with its defaults resolved; max_iters: its budget;
    diff: "implicit" or "unrolled"; has_bound: action bounds given; polish: run the
    fallbacks; tol, feas_tol: the KKT and feasibility tolerances (None: by dtype);
    resume: the method's outcome is the given start's (a correction of this very
    problem, `jaxsafe.solvers.polish`), so only the fallbacks run.
    """

    mode: str
    method: Any
    max_iters: int
    diff: str
    has_bound: bool
    polish: bool
    tol: float | None
    feas_tol: float | None
    resume: bool = False


class Problem(NamedTuple):
    """The differentiable data of one instance (a pytree of arrays)."""

    actions: jax.Array
    p0: Any
    obstacles: geometry.Spheres
    config: barriers.SafetyConfig
    predictor_leaves: list
    bound: jax.Array | None


# ----------------------------------------------------------------------------------------
# Constraints and their Jacobian.


def pad(delta: jax.Array, d: int) -> jax.Array:
    return jnp.concatenate([delta, jnp.zeros((delta.shape[0], d - 3), delta.dtype)], axis=1)


def shifted(prob: Problem, delta: jax.Array) -> jax.Array:
    return prob.actions + pad(delta, prob.actions.shape[1])


def residuals(prob, predictor, mode, delta):
    """g(delta): (m,) CBF residuals of a + delta, metres."""
    positions = predictor(shifted(prob, delta), prob.p0)
    values = barriers.barrier_values(positions, prob.obstacles, prob.config)
    return barriers.residuals_from_barriers(values, prob.config.gamma, mode).reshape(-1)


def linearize(prob, predictor, mode, delta, full=False):
    """g (m,) and J (m, n) at delta (and, with full=True, the positions (H+1, 3), the
    barrier values (H+1, K) and the predictor's Jacobian (H+1, 3, n)).

    The predictor's Jacobian comes from `jax.jacfwd` (generic in the predictor). Barriers
    are pointwise in the positions (B_jk depends on p_j only), so their Jacobian is block
    diagonal and three `jvp`s, one per axis applied to all points at once, give all of it;
    chaining the two is O(H^2 K) instead of jacfwd through the distance in 3H directions.
    """

    def positions_of(dlt):
        p = predictor(shifted(prob, dlt), prob.p0)
        return p, p

    shape = jax.eval_shape(lambda: predictor(shifted(prob, delta), prob.p0))
    if not isinstance(shape, jax.ShapeDtypeStruct):
        # Not points (an arm predictor's `ArmTrajectory`: link capsules as well): each
        # barrier is pointwise in its own capsule or box, so the predictor's Jacobian is
        # chained with the barriers' local derivatives (`arm_barrier_jacobian`); no
        # position Hessian (`lagrangian_hessian` then gives the identity).
        n = delta.size
        tangents, traj = jax.jacfwd(positions_of, has_aux=True)(delta)
        tangents = jax.tree_util.tree_map(
            lambda t, x: t.reshape(jnp.shape(x) + (n,)), tangents, traj
        )
        values, jac_b = barriers.arm_barrier_jacobian(traj, tangents, prob.obstacles, prob.config)
        gamma = prob.config.gamma
        g = barriers.residuals_from_barriers(values, gamma, mode).reshape(-1)
        jac = barriers.residuals_from_barriers(jac_b, gamma, mode).reshape(g.shape[0], n)
        return (g, jac, None, None, None) if full else (g, jac)
    jac_p, positions = jax.jacfwd(positions_of, has_aux=True)(delta)
    values, barrier_jvp = jax.linearize(
        lambda p: barriers.barrier_values(p, prob.obstacles, prob.config), positions
    )
    grad_b = jnp.moveaxis(jax.vmap(barrier_jvp)(axis_tangents(positions)), 0, -1)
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


def axis_tangents(positions):
    """(3, H+1, 3): tangent c moves every point along axis c."""
    axes = jnp.eye(3, dtype=positions.dtype)
    return jnp.broadcast_to(axes[:, None, :], (3,) + positions.shape)


def lagrangian_hessian(prob, mode, lam, positions, values, jac_p):
    """W = I - M^T (d^2/dP^2 lam.g) M  (n, n), the Hessian of 1/2||delta||^2 - lam.g with
    the predictor linearised (M = its Jacobian; exact for the single integrator).

    lam.g is a sum of pointwise barriers with coefficients c_jk (the adjoint of the CBF
    chain applied to lam), so its position Hessian is block diagonal, (H+1) 3x3 blocks,
    and three Hessian-vector products (one per axis, all points at once) give all of it.
    """
    if positions is None:  # `linearize` of a predictor that returns no points
        return jnp.eye(prob.actions.shape[0] * 3, dtype=prob.actions.dtype)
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
    blocks = jnp.moveaxis(hvp(axis_tangents(positions)), 0, -1)  # (H+1, 3, 3)
    n = jac_p.shape[-1]
    # The 3x3 blocks as broadcast products (XLA's CPU dot is slow on tiny batched
    # matrices), then one (n, 3(H+1)) x (3(H+1), n) product.
    curv = sum(blocks[:, :, b, None] * jac_p[:, None, b, :] for b in range(3))  # (H+1, 3, n)
    return jnp.eye(n, dtype=jac_p.dtype) - jnp.einsum("jan,jam->nm", jac_p, curv)


def box(prob: Problem):
    """lo, hi (H, 3) on delta; +-inf without bounds."""
    a = prob.actions[:, :3]
    if prob.bound is None:
        inf = jnp.full_like(a, jnp.inf)
        return -inf, inf
    bound = jnp.broadcast_to(prob.bound, a.shape)
    return -bound - a, bound - a


def violation(g, delta, lo, hi):
    """max(0, -g) and the box excess, () in metres / action units."""
    v = jnp.max(jnp.maximum(-g, 0.0), initial=0.0)
    box = jnp.maximum(jnp.max(delta - hi, initial=0.0), jnp.max(lo - delta, initial=0.0))
    return jnp.maximum(v, jnp.where(jnp.isfinite(box), box, 0.0))


def kkt(delta, lam, g, jac, lo, hi):
    """Scaled KKT residual: stationarity delta = clip(J^T lam, lo, hi) relative to
    1 + |delta|_inf, complementarity |lam_i g_i| relative to 1 + |delta|^2 (lam >= 0 holds
    by construction)."""
    return kkt_from(delta, lam, g, (jac.T @ lam).reshape(delta.shape), lo, hi)


def kkt_from(delta, lam, g, jt_lam, lo, hi, lanes=()):
    """`kkt` given J^T lam (delta's shape) instead of J. With `lanes`, every array's
    trailing axes of that shape are separate problems, and the residual has that shape."""
    shape = (-1,) + tuple(lanes)
    flat = delta.reshape(shape)
    target = jnp.clip(jt_lam.reshape(shape), lo.reshape(shape), hi.reshape(shape))
    scale = 1.0 + jnp.max(jnp.abs(flat), axis=0)
    stat = jnp.max(jnp.abs(flat - target), axis=0) / scale
    comp = jnp.max(jnp.abs(lam * g).reshape(shape), axis=0, initial=0.0) / (scale * scale)
    return jnp.maximum(stat, comp)


# ----------------------------------------------------------------------------------------
# The shared loop: line search and early stopping.


def merit_search(values, direction_derivative):
    """Index of the first Armijo-acceptable trial (values (T+1,): current, then ALPHAS),
    else the best finite one."""
    alphas = jnp.asarray(ALPHAS, values.dtype)
    ok = values[1:] <= values[0] + ARMIJO * alphas * direction_derivative
    ok = ok & jnp.isfinite(values[1:])
    first = jnp.argmax(ok)
    best = jnp.argmin(jnp.where(jnp.isfinite(values[1:]), values[1:], jnp.inf))
    return jnp.where(jnp.any(ok), first, best)


def iterate(step, state, opts, max_live=0, budget=None):
    """Applies `step` until the KKT test passes or `opts.max_iters` steps (or `budget`, a
    traced int scalar at most that, where given: the same program for any budget).

    `step(state) -> (proposal, ok)`: ok is the test at `state`, proposal the next iterate.
    Where ok, `state` is the answer and is kept as it is (with its multipliers), `done` is
    set and `iterations` records the step; `k` counts steps taken.

    Forward and implicit differentiation: a `while_loop`, so a chunk stops at the first
    iterate that passes (one step for an already safe chunk); under vmap the loop runs
    until every lane has stopped, with finished lanes frozen by the batching rule.
    `diff="unrolled"` needs reverse-mode through the iterations: a `scan` of the budget
    whose finished steps are a `cond` (skipped unbatched; under vmap a select that freezes
    the finished lanes), which gives the same iterates.

    A state's `measured` field, if it has one, takes the step's value wherever the lane
    ran, passed or not: what the step measured at the state it tested (the sequential
    linearisation's answer and its measures).

    A state may also hold several problems itself (`jaxsafe._interior`'s lanes): `done`,
    `iterations`, `k` and `ok` then have the lanes' shape, trailing in every other leaf, and
    the loop runs until every lane has stopped, freezing the others, or (forward and
    implicit modes) until at most `max_live` lanes are still running. A lane's `k` counts
    its own steps, so a loop may be resumed (or continued on a subset of the lanes).
    """

    limit = opts.max_iters
    if budget is not None:  # an unconverged answer reports the budget it had
        limit = jnp.minimum(budget, opts.max_iters)
        state = state._replace(iterations=jnp.minimum(state.iterations, limit))

    def live(s):
        return ~s.done & (s.k < limit)

    def advance(s):
        proposal, ok = step(s)
        running = live(s)
        passed = ok & running
        moved = running & ~ok
        kept = jax.tree_util.tree_map(lambda new, old: jnp.where(moved, new, old), proposal, s)
        if "measured" in s._fields:
            kept = kept._replace(
                measured=jax.tree_util.tree_map(
                    lambda new, old: jnp.where(running, new, old), proposal.measured, s.measured
                )
            )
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


def cold_multipliers(g, jac, delta0):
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
# The optimality function for implicit differentiation.


def optimality(predictor_def, mode, reg_rel, z, prob_args):
    """KKT conditions on the active set (see the module docstring), with the regulariser
    in the linearisation only: the term -reg (lam - stop_gradient(lam)) is zero in value,
    reg = reg_rel max_i ||J_i||^2 at the solution (the system that is solved). The last of
    `prob_args` is the forward solve's own data (its regulariser, the fallbacks' switch),
    unused here."""
    delta, lam = z
    prob = problem_from_args(prob_args[:-1])
    predictor = predictor_def(prob.predictor_leaves)
    lo, hi = box(prob)
    g, vjp = jax.vjp(lambda x: residuals(prob, predictor, mode, x), delta)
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


def problem_from_args(args):
    return Problem(*args)


def check_positive_int(name, value):
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be a positive int (static); got {value!r}")


# ----------------------------------------------------------------------------------------
# Fallbacks for unconverged chunks.


def _lane_group(num):
    """How many unconverged chunks of a batch of `num` one fallback pass gathers: one at a
    time on the CPU, where the dense SQP ran slower per chunk in small batches than alone
    (measured: docs/solvers.md); on accelerators, where a pass costs its kernel launches,
    a sixteenth of the batch (at least 16)."""
    if jax.default_backend() == "cpu":
        return 1
    return min(num, max(16, -(-num // 16)))


def any_lane(mask):
    """Whether `mask` (a bool scalar per chunk) holds for some chunk of the batch: under
    vmap (nested or not), one unbatched bool for the whole batch, so that a `lax.cond` on
    it stays a branch (a batched predicate would run both sides) and work that no chunk
    needs is skipped at the cost of one predicate. For work whose result is the identity
    on the chunks whose mask is false, such as `on_lanes`; no derivative (a bool)."""
    return _any_lane(jnp.asarray(mask, bool))


@jax.custom_batching.custom_vmap
def _any_lane(m):
    return m


@_any_lane.def_vmap
def _any_lane_rule(axis_size, in_batched, m):
    # Through `_any_lane` again, so that an enclosing vmap reduces its own axis as well.
    del axis_size
    return (_any_lane(jnp.any(m)) if in_batched[0] else m), False


def on_lanes(fn):
    """`fn(current, operands) -> current'` applied where `mask` holds: `apply(mask, current,
    operands)`. Unbatched, a `lax.cond`. Under vmap, the masked chunks are gathered into
    batches of `_lane_group(B)` (masked first), `jax.vmap(fn)` runs on each gathered batch
    in turn until none is left, and the results are scattered back: the cost is that of
    the masked chunks, not of the batch. No derivative rule: callers use it inside a solve
    that is differentiated implicitly.
    """

    @jax.custom_batching.custom_vmap
    def apply(mask, current, operands):
        return jax.lax.cond(mask, fn, lambda c, _: c, current, operands)

    @apply.def_vmap
    def rule(axis_size, in_batched, mask, current, operands):
        def full(x, batched):
            return x if batched else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x))

        mask = full(mask, in_batched[0])
        current = jax.tree_util.tree_map(full, current, in_batched[1])
        group = _lane_group(axis_size)

        def body_one(carry):
            # One lane at a time: the unbatched program, not a vmap of width 1.
            cur, todo = carry
            i = jnp.argmax(todo)
            ops = jax.tree_util.tree_map(lambda x, b: x[i] if b else x, operands, in_batched[2])
            new = fn(jax.tree_util.tree_map(lambda x: x[i], cur), ops)
            cur = jax.tree_util.tree_map(lambda x, n: x.at[i].set(n), cur, new)
            return cur, todo.at[i].set(False)

        def body(carry):
            cur, todo = carry
            idx = jnp.argsort(~todo, stable=True)[:group]
            sel = todo[idx]
            ops = jax.tree_util.tree_map(lambda x, b: x[idx] if b else x, operands, in_batched[2])
            axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched[2])
            part = jax.tree_util.tree_map(lambda x: x[idx], cur)
            new = jax.vmap(fn, in_axes=(0, axes))(part, ops)
            new = jax.tree_util.tree_map(
                lambda n, o: jnp.where(sel.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, part
            )
            cur = jax.tree_util.tree_map(lambda x, n: x.at[idx].set(n), cur, new)
            return cur, todo.at[idx].set(False)

        current, _ = jax.lax.while_loop(
            lambda c: jnp.any(c[1]), body_one if group == 1 else body, (current, mask)
        )
        return current, jax.tree_util.tree_map(lambda _: True, current)

    return apply


# Blends towards zero motion tried by `restore`, smallest first.
RESTORE_STEPS = tuple(i / 16 for i in range(1, 17))


def restore(prob, predictor, mode, delta, feas_tol):
    """The smallest t in RESTORE_STEPS for which a <- (1 - t)(a + delta) on dims 0..2 (the
    chunk's translation scaled towards zero motion) satisfies the chain and the box, as a
    correction delta' (H, 3) with that chunk = a + delta'; and whether one was found.
    t = 1 (zero motion) is feasible whenever p_0 is outside every margin."""
    a = prob.actions[:, :3]
    lo, hi = box(prob)
    ts = jnp.asarray(RESTORE_STEPS, delta.dtype)
    trials = (1.0 - ts)[:, None, None] * (a + delta)[None] - a[None]  # (T, H, 3)

    def feasible(d):
        g = residuals(prob, predictor, mode, d)
        return violation(g, d, lo, hi) <= feas_tol

    ok = jax.vmap(feasible)(trials)
    first = jnp.argmax(ok)
    return trials[first], jnp.any(ok)
