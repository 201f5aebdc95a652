"""The safety-guided flow-matching sampler (the paper's Algorithm 1) as one `lax.scan`.

Notation (single sample; batch with `jax.vmap`):
  N           number of Euler steps (num_steps); dtau = -1/N; tau_i = 1 - i/N, i = 0..N-1
  H, d        chunk horizon and action dimension; A (H, d) the chunk
  K           number of obstacles

One scan step i:
  A <- A + dtau * v(A, tau_i, obs)                 Euler step (eq. 1)
  if i is scheduled:  A <- correct(A, ...).actions  min-norm CBF correction (eq. 10)
  record min_jk B_jk(A), ||delta||, solver status

The four methods are one code path; the method only picks which constraint set is solved
and at which steps (static choices, so a new method recompiles, new values never do):

  method                constraints     corrected at steps
  "none"                -               never (plain Euler)
  "single_step"         first transition  N-1 (post-hoc, on the finished chunk; AEGIS-like)
  "posthoc_trajectory"  whole chain     N-1 (post-hoc)
  "trajectory"          whole chain     correct_from..N-1 (the paper: every step)

The schedule test is on the scan counter, which is never batched, so under `vmap` the
unscheduled steps really skip the solver (`lax.cond` stays a branch).
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _checks, _jit, barriers, geometry, solvers
from jaxsafe.dynamics import SingleIntegrator
from jaxsafe.dynamics.protocol import compiler_options

__all__ = ["Sample", "sample", "METHODS"]

Method = Literal["none", "single_step", "posthoc_trajectory", "trajectory"]
METHODS = ("none", "single_step", "posthoc_trajectory", "trajectory")
# Solver iterations of the guidance corrections (every scheduled step but the last), by
# algorithm: the next Euler step absorbs an inexact correction, and the last one, at full
# budget with its fallbacks, is what makes the chunk safe. The interior point's is its full
# budget (None): its first iterates from a cold start overshoot the converged correction
# by far, so a short budget guides the next step badly. docs/sampler.md has the
# measurements.
GUIDE_ITERS_BY_METHOD = {"sqp": 3, "auglag": 3, "interior": None, "linearized": None}
# The methods whose short guidance budget is a traced bound in the last step's program.
_TRACED_BUDGET = ("interior", "linearized")
# (H, d) without noise to take them from: pi0.5-LIBERO's horizon and LIBERO's action dims.
_DEFAULT_SHAPE = (10, 7)


class Sample(NamedTuple):
    """What `sample` returns for one chunk.

    Attributes:
      actions: (H, d) the final chunk, in the velocity field's action units.
      min_barrier: (N,) min over points and obstacles of B_jk (metres) of the chunk after
        Euler step i (and its correction, if any); +inf with no obstacles.
      correction_norm: (N,) ||delta|| applied after step i (0 where none), action units.
      solver_status: (N,) `jaxsafe.solvers` status code of the correction after step i
        (SUCCESS where no correction was scheduled).
      converged: (N,) bool, the solver's KKT test (True where no correction was scheduled).
      max_violation: () metres by which the final chunk violates its method's constraints
        (0 for a safe chunk; for "none", of the trajectory chain, for reference).
      status: () int32 `jaxsafe.Status` of the whole draw: NONFINITE_INPUT if the noise or
        the velocity field produced NaN/inf at any step (then `actions` is the braking
        fallback: translation dims 0, other non-finite entries 0, finite ones kept), else
        the status of the last correction (SUCCESS for "none").
      trace: (N+1, H, d) the chunk before step 0 (the noise) and after every step, or None
        unless `return_trace=True`.
    """

    actions: jax.Array
    min_barrier: jax.Array
    correction_norm: jax.Array
    solver_status: jax.Array
    converged: jax.Array
    max_violation: jax.Array
    status: jax.Array
    trace: jax.Array | None = None


def _schedule(method: str, num_steps: int, correct_from: int) -> tuple[str | None, int]:
    if method == "none":
        return None, num_steps
    if method == "trajectory":
        return "trajectory", correct_from
    if method == "posthoc_trajectory":
        return "trajectory", num_steps - 1
    return "single_step", num_steps - 1


# The `jaxsafe.correct` options that `jaxsafe.solvers.polish` takes too.
_POLISH_OPTIONS = ("method", "action_bound", "tol", "feas_tol")


def _no_correction(chunk, p0, obstacles, config, predictor, mode) -> solvers.Correction:
    """A `Correction` of `chunk`'s shapes holding nothing (zero delta, SUCCESS): the scan's
    placeholder before its first correction."""
    dtype = chunk.dtype
    barriers_per_point = jax.eval_shape(
        lambda c: barriers.barrier_values(predictor(c, p0), obstacles, config), chunk
    ).shape[1]
    rows = chunk.shape[0] if mode == "trajectory" else 1
    zero = jnp.zeros((), dtype)
    return solvers.Correction(
        actions=chunk,
        delta=jnp.zeros((chunk.shape[0], 3), dtype),
        max_violation=zero,
        iterations=jnp.zeros((), jnp.int32),
        converged=jnp.asarray(True),
        status=jnp.asarray(solvers.Status.SUCCESS, jnp.int32),
        multipliers=jnp.zeros((rows, barriers_per_point), dtype),
        kkt_residual=zero,
    )


# `jaxsafe.correct` options that `sample` decides itself (the constraint set per method).
_OWN_SOLVER_OPTIONS = ("mode",)


def _solver_option_names() -> tuple[str, ...]:
    params = inspect.signature(solvers.correct).parameters.values()
    return tuple(
        p.name
        for p in params
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.name not in _OWN_SOLVER_OPTIONS
    )


def _validate_key(key) -> None:
    shape, dtype = getattr(key, "shape", None), getattr(key, "dtype", None)
    if dtype is not None and jnp.issubdtype(dtype, jax.dtypes.prng_key):
        if shape != ():
            raise ValueError(f"key must be a single PRNG key (shape ()); got shape {shape}")
        return
    if dtype == jnp.uint32 and shape is not None and len(shape) == 1:
        return  # a raw key, e.g. jax.random.PRNGKey(0): uint32 (2,)
    raise ValueError(
        "key must be a PRNG key (jax.random.key(seed)) when noise is not given; got "
        f"{type(key).__name__}" + (f" of shape {shape}, dtype {dtype}" if shape is not None else "")
    )


def _validate(
    velocity_fn,
    key,
    noise,
    obs,
    p0,
    obstacles,
    config,
    predictor,
    num_steps,
    horizon,
    action_dim,
    method,
    correct_from,
    solver_options,
    guide_iters,
):
    if (
        guide_iters is not None
        and guide_iters != "auto"
        and (
            not isinstance(guide_iters, (int, np.integer))
            or isinstance(guide_iters, bool)
            or guide_iters < 1
        )
    ):
        raise ValueError(f"guide_iters must be a positive int, None or 'auto'; got {guide_iters!r}")
    if not callable(velocity_fn):
        raise ValueError(f"velocity_fn must be callable; got {type(velocity_fn).__name__}")
    _checks.check_type("obstacles", obstacles, geometry.Spheres, "jaxsafe.Spheres")
    _checks.check_type("config", config, barriers.SafetyConfig, "jaxsafe.SafetyConfig")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    for name, value, low in (
        ("num_steps", num_steps, 1),
        ("horizon", horizon, 1),
        ("action_dim", action_dim, 3),
    ):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an int >= {low}; got {value!r}")
    if not isinstance(correct_from, (int, np.integer)) or not 0 <= correct_from < num_steps:
        raise ValueError(
            f"correct_from must be an int in [0, num_steps - 1] = [0, {num_steps - 1}]; "
            f"got {correct_from!r}"
        )
    if solver_options is not None:
        if not isinstance(solver_options, dict):
            raise ValueError(
                f"solver_options must be a dict of jaxsafe.correct options or None; got "
                f"{type(solver_options).__name__}"
            )
        allowed = _solver_option_names()
        unknown = sorted(k for k in solver_options if k not in allowed)
        if unknown:
            raise ValueError(
                f"solver_options has unknown keys {unknown}; expected a subset of {allowed} "
                f"(sample sets {_OWN_SOLVER_OPTIONS} from its method)"
            )
        try:
            solvers.resolve_method(solver_options.get("method", "auto"), predictor)
        except ValueError as err:
            raise ValueError(f"solver_options['method']: {err}") from None
    if noise is None:
        _validate_key(key)
    else:
        if np.shape(noise) != (horizon, action_dim):
            raise ValueError(
                f"noise must have shape ({horizon}, {action_dim}) (horizon, action_dim); "
                f"got shape {np.shape(noise)}"
            )
        if _checks.is_concrete(noise):
            _checks.check_finite("noise", noise)
    if isinstance(predictor, SingleIntegrator):
        if np.shape(p0) != (3,):
            raise ValueError(
                f"p0 must have shape (3,) (metres) for SingleIntegrator; got shape {np.shape(p0)}"
            )
    # Concrete state must be finite (a traced one is flagged per sample instead).
    _checks.check_finite_tree("p0", p0)
    _checks.check_predictor_output(predictor, horizon, action_dim, jnp.result_type(float), p0)
    # The field's output must match the chunk: checked abstractly, no FLOPs spent.
    chunk = jax.ShapeDtypeStruct((horizon, action_dim), jnp.result_type(float))
    try:
        out = jax.eval_shape(velocity_fn, chunk, jax.ShapeDtypeStruct((), chunk.dtype), obs)
    except Exception as err:  # the user's function failed on the declared shapes
        raise ValueError(
            f"velocity_fn failed on a chunk of shape (horizon, action_dim) = "
            f"({horizon}, {action_dim}): {err}"
        ) from err
    if getattr(out, "shape", None) != (horizon, action_dim):
        raise ValueError(
            f"velocity_fn must return shape (horizon, action_dim) = ({horizon}, {action_dim}); "
            f"got {getattr(out, 'shape', type(out).__name__)}: does the field's horizon or "
            "action dimension differ from the sampler's?"
        )


def sample(
    velocity_fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
    key: jax.Array | None,
    obs: Any,
    p0: Any,
    obstacles: geometry.Spheres,
    config: barriers.SafetyConfig,
    predictor: Callable[[jax.Array, Any], jax.Array],
    *,
    method: Method = "trajectory",
    num_steps: int = 10,
    horizon: int | None = None,
    action_dim: int | None = None,
    noise: jax.Array | None = None,
    correct_from: int = 0,
    return_trace: bool = False,
    solver_options: dict | None = None,
    guide_iters: int | None | str = "auto",
) -> Sample:
    """Draws one action chunk by safety-guided Euler integration of `velocity_fn`.

    Args:
      velocity_fn: `(actions (H, d), tau (), obs) -> (H, d)`, flow time 1 (noise) -> 0
        (actions), as openpi's pi0 (`jaxsafe.policies.from_forward_time` adapts the other
        convention).
      key: PRNG key for the initial noise N(0, I) of shape (H, d); unused if `noise` given.
      obs: the field's conditioning, any pytree; traced, so new values never recompile.
      p0: the predictor's state: the end-effector position (3,) for `SingleIntegrator`.
      obstacles: K spheres (K = 0 allowed).
      config: the safety constraints (semi-axes, d_safe, gamma).
      predictor: `(actions (H, d), p0) -> (H+1, 3)` positions in metres.
      method: "none", "single_step", "posthoc_trajectory" or "trajectory" (module doc).
      num_steps: N Euler steps.
      horizon, action_dim: H and d (>= 3; dims 0-2 translate). None: `noise`'s shape when
        noise is given (a 50 x 32 pi0 chunk needs no more), else 10 and 7.
      noise: (H, d) initial chunk replacing the draw from `key`.
      correct_from: first Euler step (0-based) corrected by "trajectory".
      return_trace: also return every intermediate chunk (for plots).
      solver_options: keyword options of `jaxsafe.correct` (method, max_iters,
        action_bound, polish, ...); the method defaults to "auto", chosen by the
        predictor's structure as `jaxsafe.correct` chooses it.
      guide_iters: solver iterations (`max_iters`) of the corrections before the last
        Euler step, whose corrections only guide the next denoising step (which absorbs
        them); the last step's correction, which makes the chunk safe, keeps the full
        budget. "auto" (default): `GUIDE_ITERS_BY_METHOD` of the solver method (3 for
        the dense methods, the full budget for the interior point); None uses the full
        budget at every step.
        With the dense methods (SQP, AugLag) a short guidance budget is differentiated
        through its iterations (`diff="unrolled"`); `solver_options["diff"]` applies to
        the last correction. Guidance corrections run without the fallbacks (`polish`),
        which serve the last, executed one and run after the scan
        (`jaxsafe.solvers.polish`; the sequential linearisation's, inside its rounds,
        switched on at the last step by a traced flag); at the full budget guidance and
        last corrections are one solver program. With the
        interior point and the sequential linearisation a short budget is a traced bound
        in that one program too (one compilation, the batched kernel's layout; the
        guidance derivative is the implicit one, exact where the correction converged,
        `Sample.converged`). Static.
    Returns:
      A `Sample`.
    Raises:
      ValueError: for malformed input, checked eagerly before tracing: the argument, the
        value and what was expected. Concrete `noise` and `p0` must be finite; traced ones
        (under jit or vmap) with NaN/inf are flagged NONFINITE_INPUT per sample instead.
    """
    shape = np.shape(noise) if noise is not None else ()
    if horizon is None:
        horizon = shape[0] if len(shape) == 2 else _DEFAULT_SHAPE[0]
    if action_dim is None:
        action_dim = shape[1] if len(shape) == 2 else _DEFAULT_SHAPE[1]
    _validate(
        velocity_fn,
        key,
        noise,
        obs,
        p0,
        obstacles,
        config,
        predictor,
        num_steps,
        horizon,
        action_dim,
        method,
        correct_from,
        solver_options,
        guide_iters,
    )
    return _jit.call_with(
        compiler_options(predictor),
        _draw,
        velocity_fn,
        key,
        obs,
        p0,
        obstacles,
        config,
        predictor,
        method,
        num_steps,
        horizon,
        action_dim,
        noise,
        correct_from,
        return_trace,
        solver_options,
        guide_iters,
    )


def _draw(
    velocity_fn,
    key,
    obs,
    p0,
    obstacles,
    config,
    predictor,
    method,
    num_steps,
    horizon,
    action_dim,
    noise,
    correct_from,
    return_trace,
    solver_options,
    guide_iters,
) -> Sample:
    """`sample` after its checks: the Euler loop with its corrections (one program)."""
    options = dict(solver_options or {})
    options["method"] = solvers.resolve_method(options.get("method", "auto"), predictor)
    if guide_iters == "auto":
        guide_iters = GUIDE_ITERS_BY_METHOD[options["method"].name]
    mode, first = _schedule(method, num_steps, correct_from)
    dtype = jnp.result_type(float)
    x0 = jax.random.normal(key, (horizon, action_dim), dtype) if noise is None else noise
    x0 = jnp.asarray(x0, dtype)
    taus = jnp.asarray(1.0 - np.arange(num_steps) / num_steps, dtype)
    dtau = jnp.asarray(-1.0 / num_steps, dtype)

    def min_barrier(chunk):
        b = barriers.barrier_values(predictor(chunk, p0), obstacles, config)
        return jnp.min(b, initial=jnp.inf)

    def solve(chunk, **budget):
        # Cold starts: warm-starting from the previous Euler step's multipliers can point
        # at the wrong active set once the field has moved the chunk (docs/solvers.md).
        return solvers.correct(
            chunk, p0, obstacles, config, predictor, mode=mode, **{**options, **budget}
        )

    last = num_steps - 1
    # Guidance steps exist where the schedule starts before the last step; the branch test
    # is on the unbatched scan counter, a real branch. They run without the fallbacks,
    # which serve the executed (last) correction, and on `guide_iters` if given.
    # Implicit differentiation is exact only at a converged solution, which a short
    # guidance solve need not reach: its derivative is taken through its few iterations
    # instead (cheap at this budget); `diff` applies to the last step.
    # With the full budget at every step, guidance and last corrections differ only in
    # the fallbacks, which run after the scan (or take a traced switch): one solver
    # program in the scan, not two (the solver is most of the sampler's compile time).
    # The interior point's batched kernel and the sequential linearisation's rounds (which
    # hold the costly predictor) take their short guidance budget as a traced bound in
    # that one program instead: an unrolled derivative would run the interior point one
    # chunk at a time under vmap, and every round of the linearisation. Their guidance
    # derivative is then the implicit one, exact where the correction converged
    # (`Sample.converged`).
    guide = {"polish": False}
    traced_budget = guide_iters is not None and options["method"].name in _TRACED_BUDGET
    if guide_iters is not None and not traced_budget:
        guide.update(max_iters=int(guide_iters), diff="unrolled")
    if traced_budget:  # the full budget is the method's own, the static bound
        full = int(options.pop("max_iters", None) or options["method"].max_iters)
        options["method"] = dataclasses.replace(options["method"], max_iters=full)
    one_program = (guide_iters is None or traced_budget) and options.get("polish", True) is True
    # The last correction's fallbacks run after the scan (`solvers.polish`): inside it their
    # branch would be decided at every Euler step, a device round trip each on a GPU. A
    # method whose fallbacks run inside its own iterations (the sequential linearisation)
    # keeps them in the scan, switched on at the last step.
    defer = (
        mode is not None
        and options.get("polish", True) is True
        and options.get("diff", "implicit") == "implicit"
        and not options["method"].model_fallbacks
    )
    if defer:
        options["polish"] = False

    def correction(i, chunk):
        if first == last:
            return solve(chunk)
        if not one_program:
            return jax.lax.cond(i == last, solve, lambda c: solve(c, **guide), chunk)
        switches = {} if defer else {"polish": i == last}
        if traced_budget:  # the method's loop clips it to `full`
            switches["max_iters"] = jnp.where(i == last, full, int(guide_iters)).astype(jnp.int32)
        return solve(chunk, **switches)

    def step(carry, inputs):
        chunk, finite, latest = carry
        i, tau = inputs
        stepped = chunk + dtau * velocity_fn(chunk, tau, obs)
        # A non-finite step is not taken: the chunk freezes at its last finite value (so
        # the solver never sees NaN) and the draw is flagged; finite draws are untouched.
        ok_step = jnp.all(jnp.isfinite(stepped))
        finite = finite & ok_step
        chunk = jnp.where(ok_step, stepped, chunk)
        if mode is None:
            norm = jnp.zeros((), dtype)
            status = jnp.asarray(solvers.Status.SUCCESS, jnp.int32)
            ok = jnp.asarray(True)
        else:

            def corrected(chunk, latest):
                c = correction(i, chunk)
                summary = c.actions, jnp.linalg.norm(c.delta), c.status.astype(jnp.int32)
                return (*summary, c.converged, (chunk, c) if defer else latest)

            def untouched(chunk, latest):
                zero_norm = jnp.zeros((), dtype)
                return chunk, zero_norm, jnp.int32(solvers.Status.SUCCESS), True, latest

            if first == 0:  # every step corrects: no branch (on a GPU, a device round trip)
                chunk, norm, status, ok, latest = corrected(chunk, latest)
            else:
                chunk, norm, status, ok, latest = jax.lax.cond(
                    i >= first, corrected, untouched, chunk, latest
                )
        outputs = (min_barrier(chunk), norm, status, jnp.asarray(ok))
        if return_trace:
            outputs = outputs + (chunk,)
        return (chunk, finite, latest), outputs

    finite0 = jnp.all(jnp.isfinite(x0))
    start = jnp.where(jnp.isfinite(x0), x0, 0.0)
    # With deferred fallbacks the carry holds the latest correction and the chunk it
    # corrected (placeholders until the first), for `solvers.polish` after the scan.
    latest = (start, _no_correction(start, p0, obstacles, config, predictor, mode)) if defer else ()
    steps = (jnp.arange(num_steps), taus)
    (chunk, finite, latest), outs = jax.lax.scan(step, (start, finite0, latest), steps)
    if defer:
        before, c = latest
        shared = {name: options[name] for name in _POLISH_OPTIONS if name in options}
        c = solvers.polish(c, before, p0, obstacles, config, predictor, mode=mode, **shared)
        chunk = c.actions
        outs = (
            outs[0].at[-1].set(min_barrier(chunk)),
            outs[1].at[-1].set(jnp.linalg.norm(c.delta)),
            outs[2].at[-1].set(c.status.astype(jnp.int32)),
            outs[3].at[-1].set(c.converged),
        ) + ((outs[4].at[-1].set(chunk),) if return_trace else ())
    brake = chunk.at[:, :3].set(0.0)
    chunk = jnp.where(finite, chunk, brake)
    status = jnp.where(finite, outs[2][-1], solvers.Status.NONFINITE_INPUT).astype(jnp.int32)
    final_mode = mode or "trajectory"
    res = barriers.residuals_from_barriers(
        barriers.barrier_values(predictor(chunk, p0), obstacles, config), config.gamma, final_mode
    )
    violation = jnp.maximum(0.0, -jnp.min(res, initial=jnp.inf))
    trace = jnp.concatenate([x0[None], outs[4]], axis=0) if return_trace else None
    return Sample(chunk, outs[0], outs[1], outs[2], outs[3], violation, status, trace)
