"""`jaxsafe.correct`: the minimum-norm correction of one action chunk (paper eq. 10).

The entry point validates the input eagerly, picks the algorithm (`method="auto"`: by the
predictor's structure), sanitises non-finite input so that it cannot touch a batch's other
chunks, runs the algorithm with its fallbacks inside implicit differentiation, and turns
the outcome into a `Correction` with a `Status` per chunk (`jaxsafe.solvers.problem`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _checks, _jit, barriers, geometry
from jaxsafe.dynamics.protocol import AffinePredictor, compiler_options, is_costly
from jaxsafe.solvers import _implicit, auglag, interior, linearized, problem, sqp
from jaxsafe.solvers.problem import Correction, Status

__all__ = ["correct", "polish", "resolve_method", "METHODS", "DEFAULT_METHOD"]

METHODS = ("auto", "sqp", "auglag", "interior", "linearized")
DEFAULT_METHOD = "auto"
_OPTIONS = {
    "sqp": sqp.SQP,
    "auglag": auglag.AugLag,
    "interior": interior.Interior,
    "linearized": linearized.Linearized,
}
_SOLVE = {
    "sqp": sqp.solve,
    "auglag": auglag.solve,
    "interior": interior.solve,
    # Its rounds solve their model with `correct` itself (defined below).
    "linearized": linearized.solver(lambda *args, **kwargs: correct(*args, **kwargs)),
}
_DIFFS = ("implicit", "unrolled")
# Predictors without banded structure that are cheap to evaluate (learned models, analytic
# arms): docs/solvers.md records the measurements behind the choice.
_DENSE_DEFAULT = "auglag"
# The fallbacks' SQP, warm-started from an unconverged answer and then from zero: the
# chunks a method leaves unconverged are the hard ones (a farther local optimum, long
# chains of active rows, a chunk aimed at an obstacle's centre), on which SQP converges
# only linearly in float32; it runs on those chunks alone (tests/test_solvers.py).
_POLISH = sqp.SQP(max_iters=100)
# Before SQP, the banded method's chunks get its Gauss-Newton steps (no Lagrangian
# curvature) from their unconverged answer: on the few chunks where the curvature's Newton
# steps cycle without converging, these converge linearly, and at a fraction of SQP's cost
# per chunk (docs/solvers.md).
_GAUSS_NEWTON = interior.Interior(max_iters=60, curvature=False)
# Then its Newton steps again, with the curvature, warm from the Gauss-Newton answer: a
# restart resets the centring that the first run drove down, and settles some of the
# chunks Gauss-Newton leaves, each at a fraction of SQP's cost on a GPU (docs/solvers.md).
_RESTART = interior.Interior(max_iters=30)


def resolve_method(method, predictor):
    """The options object `correct` runs for `method` and `predictor`.

    Args:
      method: "auto", "sqp", "auglag", "interior", "linearized", or an options object
        (`SQP(...)`, `AugLag(...)`, `Interior(...)`, `Linearized(...)`) used as given.
      predictor: the predictor; "auto" picks the banded interior point for a
        `jaxsafe.dynamics.AffinePredictor`, the sequential linearisation for a predictor
        that declares itself costly (`costly = True`: `MJXPredictor`), and the augmented
        Lagrangian otherwise.
    Returns:
      `SQP`, `AugLag`, `Interior` or `Linearized` options (defaults not yet resolved for
      bounds).
    Raises:
      ValueError: for an unknown method, or the interior point with a predictor that does
        not declare the structure it needs.
    """
    if isinstance(method, str):
        if method not in METHODS:
            raise ValueError(
                f"method must be one of {METHODS} or an options object; got {method!r}"
            )
        if method == "auto":
            if isinstance(predictor, AffinePredictor):
                method = "interior"
            elif is_costly(predictor):
                method = "linearized"
            else:
                method = _DENSE_DEFAULT
        method = _OPTIONS[method]()
    if not isinstance(method, tuple(_OPTIONS.values())):
        raise ValueError(
            "method must be one of "
            f"{METHODS} or an options object (SQP, AugLag, Interior, Linearized); got "
            f"{type(method).__name__}"
        )
    if method.banded and not isinstance(predictor, AffinePredictor):
        raise ValueError(
            "method='interior' solves the banded problem of an integrator predictor and needs "
            "a jaxsafe.dynamics.AffinePredictor (one with step_gains(actions), as "
            f"jaxsafe.SingleIntegrator); got {type(predictor).__name__}. Use method='auto', "
            "'sqp' or 'auglag' for other predictors."
        )
    method.validate()
    return method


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


def _regulariser(jac, reg_rel):
    """SQP's scale-aware regulariser: reg_rel times the largest ||J_i||^2."""
    return jax.lax.stop_gradient(
        reg_rel * jnp.maximum(jnp.max(jnp.sum(jac * jac, axis=1)), jnp.finfo(jac.dtype).tiny)
    )


def _measures(prob, predictor, mode, delta, lam):
    """The violation and the KKT residual at (delta, lam), by a dense linearisation."""
    lo, hi = problem.box(prob)
    g, jac = problem.linearize(prob, predictor, mode, delta)
    return problem.violation(g, delta, lo, hi), problem.kkt(delta, lam, g, jac, lo, hi)


def _solve(opts, actions, p0, obstacles, config, predictor, init, bound, polish_on, budget):
    # Full-precision matmuls: a GPU's default for float32 (TF32, 10-bit mantissa) leaves
    # errors near 1e-3 relative in the linearisations, far above the KKT tolerances, and the
    # test then fails on instances it passes on the CPU. No effect on CPUs.
    with jax.default_matmul_precision("highest"):
        return _solve_at_full_precision(
            opts, actions, p0, obstacles, config, predictor, init, bound, polish_on, budget
        )


def _solve_at_full_precision(
    opts, actions, p0, obstacles, config, predictor, init, bound, polish_on, budget
):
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
    prob = problem.Problem(actions_s, p0_s, obstacles_s, config_s, pred_s, bound_s)

    zeros = jnp.zeros((h, 3), dtype)
    lo, hi = problem.box(prob)

    if k == 0:
        # Nothing to avoid: the bounds alone, whose min-norm answer is the projection.
        delta = jnp.clip(zeros, lo, hi)
        lam = jnp.zeros((hc, 0), dtype)
        viol = problem.violation(jnp.zeros((0,), dtype), delta, lo, hi)
        return _finish(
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
    # Row 0 of all the barriers, not the barriers of positions0[:1]: an arm predictor's
    # `ArmTrajectory` is no array to slice.
    values0 = barriers.barrier_values(positions0, obstacles_s, config_s)
    b0 = values0[:1]
    start_unsafe = jnp.any(b0 < 0)
    # Barriers per point: K, or (1 + L + C) K for an arm (end effector, links, boxes).
    k = b0.shape[1]

    in_box = jnp.all(lo <= 0) & jnp.all(hi >= 0)
    if init is None:
        delta0 = jnp.clip(zeros, lo, hi)
    else:
        delta0 = jnp.clip(_sanitize(init.delta).astype(dtype), lo, hi)
    banded = opts.method.banded
    # The banded method and the sequential linearisation start themselves (zero
    # multipliers ask for their cold start) and need no regulariser; SQP and the augmented
    # Lagrangian get one linearisation at the start, for their cold multipliers and SQP's
    # regulariser.
    reg = jnp.zeros((), dtype)
    dense_start = opts.method.dense_start and not opts.resume
    if dense_start:
        g_start, jac0 = problem.linearize(prob, predictor_s, opts.mode, delta0)
        reg = _regulariser(jac0, reg_rel)
    if init is not None:
        lam0 = jnp.maximum(_sanitize(init.multipliers).astype(dtype).reshape(-1), 0.0)
    elif dense_start:
        lam0 = problem.cold_multipliers(g_start, jac0, delta0)
    else:
        lam0 = jnp.zeros((hc * k,), dtype)
    # g(0), the safety test, from the rollout above (the chunk as given is a + 0).
    g_zero = barriers.residuals_from_barriers(values0, config_s.gamma, opts.mode).reshape(-1)
    safe0 = (jnp.min(g_zero) >= 0) & in_box

    solver = _SOLVE[opts.method.name]
    polish_opts = opts._replace(
        method=_POLISH.resolved(opts.has_bound), max_iters=_POLISH.max_iters, polish=False
    )

    def warm(method):
        """A banded stage: `method` warm-started from the unconverged answer."""
        stage_opts = opts._replace(method=method, max_iters=method.max_iters, polish=False)

        def attempt(p, pred, current):
            delta, lam = current[:2]
            return _SOLVE[method.name](p, pred, stage_opts, delta, lam, tol, feas_tol, None)

        return attempt

    def settled(state):
        """Whether (delta, lam, iterations, violation, KKT residual) passes the test."""
        return (state[3] <= feas_tol) & (state[4] <= tol)

    def keep_better(state, attempt):
        """`attempt` where it converged, or is feasible where `state` is not; `state`
        otherwise. Iterations add up."""
        delta, lam, iters, viol, kkt = state
        d2, l2, it2, v2, k2 = attempt
        better = settled(attempt) | ((v2 <= feas_tol) & (viol > feas_tol))
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return pick(d2, delta), pick(l2, lam), iters + it2, pick(v2, viol), pick(k2, kkt)

    def primary(p, pred, z0, reg, on, limit, measured):
        if opts.resume:  # the start is the method's outcome, with its measures
            return (z0[0], z0[1], measured[0].astype(jnp.int32), *measured[1:])
        # A traced budget (a float here, as the switch) reaches the method's loop.
        extra = {} if limit is None else {"budget": limit.astype(jnp.int32)}
        if on_model:  # its fallbacks run inside, on its model: they take the switch
            extra["polish_on"] = on > 0
        out = solver(p, pred, opts, z0[0], z0[1], tol, feas_tol, reg, **extra)
        if opts.method.measures_itself:
            return out
        return out + _measures(p, pred, opts.mode, out[0], out[1])

    # A method that runs its fallbacks on its own model gets only the last one here.
    on_model = opts.method.model_fallbacks

    def sqp_twice(p, pred, current):
        """SQP from the answer, then, where that did not converge, SQP from zero."""
        delta, lam = current[:2]
        lo_p, hi_p = problem.box(p)
        cold = jnp.clip(jnp.zeros_like(delta), lo_p, hi_p)

        def attempt(i, state):
            # The answer's own neighbourhood first; an answer stuck at a poor stationary
            # point of the nonconvex chain (e.g. a chunk aimed at an obstacle's centre,
            # where left and right are equally good) is left from zero instead.
            d0 = jnp.where(i == 0, delta, cold)
            g0, jac = problem.linearize(p, pred, opts.mode, d0)
            l0 = jnp.where(i == 0, lam, problem.cold_multipliers(g0, jac, d0))
            d2, l2, it2 = sqp.solve(
                p, pred, polish_opts, d0, l0, tol, feas_tol, _regulariser(jac, reg_rel)
            )
            v2, k2 = _measures(p, pred, opts.mode, d2, l2)
            return keep_better(state, (d2, l2, it2, v2, k2))

        def unconverged(carry):
            i, state = carry
            return (i < 2) & ~settled(state)

        return jax.lax.while_loop(
            unconverged, lambda c: (c[0] + 1, attempt(c[0], c[1])), (0, current)
        )[1]

    def restored(p, pred, current):
        """The chunk scaled towards zero motion (`problem.restore`), where one is found."""
        delta, lam, iters, viol, kkt = current
        d3, found = problem.restore(p, pred, opts.mode, delta, feas_tol)
        zero_lam = jnp.zeros_like(lam)
        v3, k3 = _measures(p, pred, opts.mode, d3, zero_lam)
        pick = lambda new, old: jnp.where(found, new, old)  # noqa: E731
        return pick(d3, delta), pick(zero_lam, lam), iters, pick(v3, viol), pick(k3, kkt)

    def stage(attempt, keep=True):
        """`attempt(problem, predictor, current)` as one fallback stage: under vmap it runs
        on the chunks that need it alone (`problem.on_lanes`), gathered anew for each
        stage, so a batch pays each stage for the chunks that reach it."""

        def apply(current, prob_args):
            p = problem.Problem(*prob_args)
            new = attempt(p, rebuild(p.predictor_leaves), current)
            return keep_better(current, new) if keep else new

        return problem.on_lanes(apply)

    # The fallback stages, each for the chunks still unconverged after the ones before it
    # (docs/solvers.md, "The executed correction converges"): for the banded method its
    # Gauss-Newton steps, then its Newton steps restarted (both warm, from the answer);
    # SQP from the answer and from zero (not for a method whose fallbacks ran on its
    # model); and, for a chunk still infeasible, the chunk scaled towards zero motion.
    stages = []
    if banded:
        stages += [stage(warm(_GAUSS_NEWTON)), stage(warm(_RESTART))]
    if not on_model:
        stages.append(stage(sqp_twice, keep=False))
    restore_stage = stage(restored, keep=False)

    def chain(need, out, prob_args):
        for run_stage in stages:
            out = run_stage(need & ~settled(out), out, prob_args)
        return restore_stage(need & (out[3] > feas_tol), out, prob_args)

    def fallback(on, out, prob_args):
        # One branch for the whole chain: where no chunk of the batch needs it (most
        # batches, and the sequential linearisation's guidance steps in the sampler, off
        # by its traced switch), its stages cost one predicate instead of one each (on a
        # GPU every predicate is a device round trip).
        need = on & ~settled(out)
        return jax.lax.cond(problem.any_lane(need), chain, lambda n, o, a: o, need, out, prob_args)

    def run(z0, *args):
        p = problem.Problem(*args[:-1])
        pred = rebuild(p.predictor_leaves)
        reg, on, limit, measured = args[-1]
        out = primary(p, pred, z0, reg, on if opts.polish else jnp.zeros_like(on), limit, measured)
        if opts.polish and opts.diff != "unrolled":
            out = fallback(on > 0, tuple(out), tuple(args[:-1]))
        return out[:2], out[2:]

    # The forward solve's own data after the problem's: SQP's regulariser, the traced
    # switch of the fallbacks (1: run them where needed), the traced budget if any
    # (floats, so that the implicit derivative's cotangents stay plain zeros) and, when
    # resuming, the start's iterations and measures (a chunk whose input is not finite
    # counts as settled: its outcome is replaced below, as the method's would be).
    on = jnp.ones((), dtype) if polish_on is None else jnp.asarray(polish_on, dtype)
    limit = None if budget is None else jax.lax.stop_gradient(jnp.asarray(budget, dtype))
    measured = None
    if opts.resume:
        measured = jax.lax.stop_gradient(
            (
                init.iterations.astype(dtype),
                jnp.where(finite, init.max_violation, 0.0).astype(dtype),
                jnp.where(finite, init.kkt_residual, 0.0).astype(dtype),
            )
        )
    args = tuple(prob) + ((reg, jax.lax.stop_gradient(on), limit, measured),)
    z0 = (delta0, lam0)
    if opts.diff == "implicit":
        # Positional array pytrees only: jaxopt would trace keyword defaults.
        opt_fun = lambda z, *a: problem.optimality(rebuild, opts.mode, reg_rel, z, a)  # noqa: E731
        (delta, lam), aux = _implicit.custom_root(opt_fun)(
            lambda z, *a: run(jax.lax.stop_gradient(z), *a)
        )(z0, *args)
    else:
        (delta, lam), aux = run(z0, *args)

    delta = jnp.where(safe0, zeros, delta)
    lam = jnp.where(safe0, 0.0, lam)
    iters = jnp.where(safe0, 0, aux[0])
    # At delta = 0 (safe0) every row holds and the box contains 0.
    viol = jnp.where(safe0, 0.0, aux[1])
    kkt = jnp.where(safe0, 0.0, aux[2])
    converged = safe0 | ((viol <= feas_tol) & (kkt <= tol))
    return _finish(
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
    corrected = actions_s + problem.pad(delta, actions_s.shape[1])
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


def _validate(actions, p0, obstacles, config, predictor, mode, diff, action_bound, init):
    if mode not in barriers._MODES:
        raise ValueError(f"mode must be one of {barriers._MODES}; got {mode!r}")
    if diff not in _DIFFS:
        raise ValueError(f"diff must be one of {_DIFFS}; got {diff!r}")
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
    from jaxsafe.dynamics import SingleIntegrator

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
    method: Any = DEFAULT_METHOD,
    max_iters: int | None = None,
    init: Correction | None = None,
    action_bound: Any = None,
    diff: str = "implicit",
    polish: bool | jax.Array = True,
    tol: float | None = None,
    feas_tol: float | None = None,
) -> Correction:
    """The minimum-norm correction of one action chunk (paper eq. 10).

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
      method: "auto" (default: the banded interior point for a
        `jaxsafe.dynamics.AffinePredictor`, such as `SingleIntegrator`; the sequential
        linearisation for a costly one, such as `MJXPredictor`; the augmented
        Lagrangian otherwise), "sqp", "auglag", "interior", "linearized", or an options
        object (`jaxsafe.solvers.SQP(...)`, `AugLag(...)`, `Interior(...)`,
        `Linearized(...)`). Static. See docs/solvers.md for how they compare.
      max_iters: the method's iteration budget, overriding its options' default: an int
        (static), or an int scalar array (traced, at most the options' `max_iters`), so
        that solves which differ only in their budget share one program (the sampler's
        guidance and last corrections with the interior point or the sequential
        linearisation).
      init: a previous `Correction` (delta and multipliers) to warm-start from, e.g. the
        previous Euler step's. Same H, K and mode.
      action_bound: () or (3,) > 0: |a[:, :3] + delta| <= action_bound, action units.
      diff: "implicit" (KKT implicit function theorem, reverse mode) or "unrolled".
      polish: run the fallbacks (`jaxsafe.solvers.problem`) on chunks the method leaves
        unconverged: for the interior point its Gauss-Newton steps and a restart, then
        SQP from the answer and from zero, then, if still infeasible, the chunk scaled
        towards zero motion. Only with diff="implicit". A Python bool is static (False
        compiles no fallbacks); a boolean scalar array is traced: the fallbacks are
        compiled and run only where it is true, so that solves which differ only in it
        share one program (the sampler's guidance and last corrections with the
        sequential linearisation). `jaxsafe.solvers.polish` runs them later, on a
        correction made without them.
      tol: KKT tolerance for `converged` (1e-7 float64, 1e-4 float32 by default).
      feas_tol: feasibility tolerance, metres (1e-7 float64, 1e-5 float32 by default).
    Returns:
      A `Correction`; see its docstring and `Status` (each code has a `message`).
    Raises:
      ValueError: for malformed concrete input (checked eagerly; traced values pass).
    """
    _validate(actions, p0, obstacles, config, predictor, mode, diff, action_bound, init)
    return _correct(
        actions, p0, obstacles, config, predictor, mode, method, max_iters, init,
        action_bound, diff, polish, tol, feas_tol, resume=False,
    )  # fmt: skip


def polish(
    correction: Correction,
    actions: jax.Array,
    p0: Any,
    obstacles: geometry.Spheres,
    config: barriers.SafetyConfig,
    predictor: Callable[[jax.Array, Any], jax.Array],
    *,
    mode: str = "trajectory",
    method: Any = DEFAULT_METHOD,
    action_bound: Any = None,
    tol: float | None = None,
    feas_tol: float | None = None,
) -> Correction:
    """`correct`'s fallbacks on a correction that `correct(..., polish=False)` returned.

    `polish(correct(a, ..., polish=False), a, ...)` is `correct(a, ..., polish=True)`:
    the method's run and its fallbacks, in two places of a program. The sampler corrects
    every Euler step without the fallbacks inside its scan and polishes the executed
    (last) correction after it, so the branch that skips them is decided once per call
    instead of once per step (on a GPU, each decision is a device round trip). Chunks
    that `correction` has converged are returned as they are. Differentiable by the
    implicit function theorem at the answer, as `correct`.

    Args:
      correction: `correct`'s answer for exactly this problem (the arguments below, with
        the same `mode`, `method`, `action_bound` and tolerances).
      actions, p0, obstacles, config, predictor, mode, method, action_bound, tol,
        feas_tol: as for `correct`.
    Returns:
      A `Correction`; `iterations` counts the method's and the fallbacks' together.
    Raises:
      ValueError: for malformed concrete input, or a method whose fallbacks run inside
        its own iterations (the sequential linearisation: give it `polish=True`).
    """
    if not isinstance(correction, Correction):
        raise ValueError(f"correction must be a Correction; got {type(correction).__name__}")
    _validate(actions, p0, obstacles, config, predictor, mode, "implicit", action_bound, correction)
    resolved = resolve_method(method, predictor)
    if resolved.model_fallbacks:
        raise ValueError(
            f"method {resolved.name!r} runs its fallbacks inside its own iterations; call "
            "correct(..., polish=True) instead of polish"
        )
    return _correct(
        actions, p0, obstacles, config, predictor, mode, method, None, correction,
        action_bound, "implicit", True, tol, feas_tol, resume=True,
    )  # fmt: skip


def _correct(
    actions, p0, obstacles, config, predictor, mode, method, max_iters, init, action_bound,
    diff, polish, tol, feas_tol, resume,
):  # fmt: skip
    """`correct` and `polish` after their checks."""
    options = resolve_method(method, predictor)
    budget = None
    if isinstance(max_iters, (jax.Array, np.ndarray)):
        budget = _traced_budget(max_iters)
    elif max_iters is not None:
        problem.check_positive_int("max_iters", max_iters)
        options = dataclasses.replace(options, max_iters=int(max_iters))
    options = options.resolved(action_bound is not None)
    polish, polish_on = _polish_switch(polish)
    opts = problem.Settings(
        mode=mode,
        method=options,
        max_iters=int(options.max_iters),
        diff=diff,
        has_bound=action_bound is not None,
        polish=bool(polish),
        tol=tol,
        feas_tol=feas_tol,
        resume=resume,
    )
    bound = None
    if action_bound is not None:
        bound = jnp.asarray(action_bound, actions.dtype)
    return _jit.call_with(
        compiler_options(predictor),
        _solve,
        opts,
        actions,
        p0,
        obstacles,
        config,
        predictor,
        init,
        bound,
        polish_on,
        budget,
    )


def _traced_budget(max_iters) -> jax.Array:
    """`correct`'s array `max_iters`, checked: a positive int scalar."""
    if jnp.shape(max_iters) != () or not jnp.issubdtype(max_iters.dtype, jnp.integer):
        raise ValueError(
            "max_iters must be a positive int or an int scalar array; got "
            f"{max_iters.dtype} {jnp.shape(max_iters)}"
        )
    if _checks.is_concrete(max_iters):
        problem.check_positive_int("max_iters", int(max_iters))
    return max_iters


def _polish_switch(polish) -> tuple[bool, jax.Array | None]:
    """(static polish, traced switch or None) for `correct`'s `polish`."""
    if isinstance(polish, (bool, np.bool_)):
        return bool(polish), None
    if not hasattr(polish, "dtype") or jnp.shape(polish) != () or polish.dtype != jnp.bool_:
        raise ValueError(
            "polish must be a bool or a boolean scalar array; got "
            f"{type(polish).__name__} {getattr(polish, 'dtype', '')} {jnp.shape(polish)}"
        )
    return True, polish
