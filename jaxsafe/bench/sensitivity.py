"""How outcomes change with gamma, d_safe and the obstacle radius: gradients, sweeps, tuning.

Everything here is a pure function of a `Params` pytree, so `jax.grad`/`jax.jacrev` give
the sensitivities and `jax.vmap` batches them over a grid of configurations.

Notation (single sample or episode; batch with `jax.vmap`):
  theta = Params(gamma (), d_safe () m, radius () m)  the differentiated parameters
  H, N          chunk horizon and Euler steps of the sampler; K obstacles
  R, E          replans of an episode and actions executed per replan; T = R E steps
  softmin_t(x)  -t log mean exp(-x / t), metres (t = `temperature`): within t log(n) of
                min(x) over n values and smooth, so the closest approach has a gradient
                everywhere instead of only at the argmin

Outcome measures (the keys of the dicts the `*_measures` functions return):
  correction_sq        sum over replans and Euler steps of ||delta||^2, action units^2
                       (computed from the sampler's trace, never through ||delta||, whose
                       derivative is undefined at delta = 0)
  predicted_clearance  softmin_t of the sampled chunks' predicted distances to the barrier
                       spheres (ellipsoid distance, d_safe not subtracted), metres
  executed_clearance   softmin_t of the executed path's distance to the true obstacle
                       (point robot: the box; tabletop: its covering spheres at their
                       nominal radius), metres
  soft_collision       t softplus(-executed_clearance / t): a smooth penetration depth, m
  final_distance       distance to the goal after the T executed steps, metres
  progress             initial minus final distance to the goal, metres
  deadlock             softmax_t over replans of 1 - progress_r / cruise_r, dimensionless:
                       0 when every replan advances at the policy's cruising speed,
                       1 when one stalls (point robot and sampler measures)
  path_length          executed path length, metres

Differentiation: the solver's derivative is `diff="implicit"` (KKT implicit function
theorem, reverse mode only) or `diff="unrolled"` (through its iterations); both are
exact for their own map, and they agree when the solve has converged. Every measure is
piecewise smooth in theta: it has kinks where the active set of some correction changes
(a constraint starts or stops binding, an action bound engages) and where the executed
clip |a| <= 1 engages. Finite-difference checks must stay inside one piece
(tests/test_sensitivity.py says how its configurations were chosen).

Physical parameters (`radius`): for the point robot, the radius of the barrier spheres
that cover the box (the model the sampler guards, 0.06 m by default; the box itself does
not change); for the tabletop, the radius of the obstacle's covering spheres in the
barrier (the true obstacle keeps its nominal radius in `executed_clearance`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import barriers, geometry, sampler
from jaxsafe.bench import demo
from jaxsafe.bench import episodes as episodes_lib
from jaxsafe.dynamics import SingleIntegrator
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.scenes import point_robot as pr
from jaxsafe.solvers import Status

__all__ = [
    "Params",
    "softmin",
    "sampler_measures",
    "episode_measures",
    "sensitivities",
    "mean_sensitivities",
    "Sensitivities",
    "MeanSensitivities",
    "draw_converged",
    "correction_sq",
    "TabletopSetup",
    "tabletop_setup",
    "tabletop_measures",
    "sweep",
    "plot_sweep",
    "tune",
    "SMOOTH_MEASURES",
    "FIGURE1",
    "make_params",
    "tuning_objective",
    "evaluate",
    "sweep_table",
]

# Metres: the soft-min over ~100 path points is then within 5 mm * log(100) = 2.3 cm
# below the true minimum, and a 1 cm change of the closest approach still moves it by
# about 1 cm (the weights concentrate on points within a few t of the minimum).
DEFAULT_TEMPERATURE = 0.005
# The measures drawn over the sweep (and their outcome-rate counterparts).
SMOOTH_MEASURES = ("soft_collision", "deadlock", "path_length")
# The paper's Figure 1 scene (frozen, so a shared default is safe).
FIGURE1 = pr.PointRobotScene()


class Params(NamedTuple):
    """The differentiated parameters (a pytree of scalars).

    Attributes:
      gamma: () CBF decay rate in (0, 1].
      d_safe: () safety margin, metres, >= 0.
      radius: () barrier sphere radius, metres (see the module docstring).
    """

    gamma: jax.Array
    d_safe: jax.Array
    radius: jax.Array


def make_params(gamma: float = 0.9, d_safe: float = 0.01, radius: float = 0.06) -> Params:
    """`Params` from floats (in the default float dtype)."""
    dtype = jnp.result_type(float)
    return Params(*(jnp.asarray(v, dtype) for v in (gamma, d_safe, radius)))


def softmin(x: jax.Array, temperature: float = DEFAULT_TEMPERATURE) -> jax.Array:
    """-t log(mean(exp(-x / t))) over all entries of x (metres in, metres out).

    With the mean (not the sum) inside the log, the value lies in [min(x), min(x) +
    t log(n)] and equals min(x) when all entries are equal.
    """
    x = jnp.ravel(x)
    return -temperature * (jax.nn.logsumexp(-x / temperature) - math.log(x.shape[0]))


def _softmax(x: jax.Array, temperature: float) -> jax.Array:
    return -softmin(-x, temperature)


def correction_sq(trace: jax.Array, velocity_fn: Callable, obs: Any) -> jax.Array:
    """sum_i ||delta_i||^2 from the sampler's (N+1, H, d) trace: delta_i is what the
    correction added after Euler step i (exactly 0 where none was scheduled or needed)."""
    num_steps = trace.shape[0] - 1
    taus = 1.0 - jnp.arange(num_steps, dtype=trace.dtype) / num_steps
    stepped = trace[:-1] - jax.vmap(velocity_fn, in_axes=(0, 0, None))(trace[:-1], taus, obs) / (
        num_steps
    )
    return jnp.sum((trace[1:] - stepped) ** 2)


# ----------------------------------------------------------------------------- point robot


def _pr_setup(scene: pr.PointRobotScene, params: Params):
    base = scene.obstacles
    obstacles = geometry.Spheres(
        base.centers, jnp.broadcast_to(params.radius, base.radii.shape).astype(params.radius.dtype)
    )
    config = _point_config(scene, params.gamma, params.d_safe)
    return obstacles, config


def _distances(positions, obstacles, config) -> jax.Array:
    """(H+1, K) ellipsoid-to-sphere distances (barrier values plus d_safe), metres."""
    return barriers.barrier_values(positions, obstacles, config) + config.d_safe


def draw_converged(s: sampler.Sample) -> jax.Array:
    """() bool: every correction the sampler scheduled for this draw converged (its KKT
    test passed and its status is SUCCESS; steps without a correction count as converged).
    Derivatives through a draw are those of its converged map only where this holds."""
    return jnp.all(s.converged & (s.solver_status == int(Status.SUCCESS)))


def sampler_measures(
    params: Params,
    key: jax.Array,
    scene: pr.PointRobotScene = FIGURE1,
    p0: Sequence[float] = (0.3, 0.0),
    *,
    method: str = "trajectory",
    num_steps: int = 10,
    diff: str = "implicit",
    temperature: float = DEFAULT_TEMPERATURE,
    solver_options: dict | None = None,
    guide_iters: int | None = demo.GUIDE_ITERS,
    return_converged: bool = False,
) -> dict[str, jax.Array] | tuple[dict[str, jax.Array], jax.Array]:
    """Smooth measures of ONE chunk drawn by the guided sampler at position p0.

    Args:
      params: gamma, d_safe (m), radius (m) of the barrier spheres.
      key: PRNG key of the chunk's initial noise (held fixed: a common random number).
      scene: the point-robot scene (policy, obstacles, predictor).
      p0: (2,) robot position, metres (default: in front of the box, heading at it).
      method, num_steps: the sampler's. diff: the solver's gradient mode.
      temperature: t of the soft-min, metres. solver_options: `jaxsafe.correct` options
        (default `jaxsafe.bench.demo.DEMO_SOLVER_OPTIONS`); `diff` overrides theirs.
      guide_iters: the sampler's budget of the corrections before the last (None: the
        full budget at every step; then the implicit gradient is exact at every step).
      return_converged: also return `draw_converged` of the draw.
    Returns:
      {"correction_sq", "predicted_clearance", "progress", "deadlock"}: scalars, where
      progress (m) is the predicted chunk's advance towards the goal over H steps and
      deadlock is 1 - progress / (H * cruise step); with `return_converged`, the pair
      (measures, () bool).
    """
    options = {**(demo.DEMO_SOLVER_OPTIONS if solver_options is None else solver_options)}
    options["diff"] = diff
    obstacles, config = _pr_setup(scene, params)
    policy = demo.point_robot_policy(scene)
    dtype = params.gamma.dtype
    pos = jnp.asarray([*p0, 0.0], dtype)
    goal = jnp.asarray([*scene.goal, 0.0], dtype)
    s = demo.draw_chunk(
        scene,
        policy,
        key,
        pos,
        goal,
        obstacles,
        config,
        method,
        options,
        guide_iters,
        True,
        num_steps,
    )
    path = scene.predictor(s.actions, pos)
    progress = jnp.linalg.norm(goal - pos) - jnp.linalg.norm(goal - path[-1])
    cruise = scene.horizon * scene.dt * scene.speed * scene.nominal_speed
    measures = {
        "correction_sq": correction_sq(s.trace, policy, (pos, goal)),
        "predicted_clearance": softmin(_distances(path, obstacles, config), temperature),
        "progress": progress,
        "deadlock": 1.0 - progress / cruise,
    }
    return (measures, draw_converged(s)) if return_converged else measures


def episode_measures(
    params: Params,
    key: jax.Array,
    scene: pr.PointRobotScene = FIGURE1,
    *,
    num_replans: int = 4,
    method: str = "trajectory",
    diff: str = "implicit",
    temperature: float = DEFAULT_TEMPERATURE,
    solver_options: dict | None = None,
    guide_iters: int | None = demo.GUIDE_ITERS,
    return_converged: bool = False,
) -> dict[str, jax.Array] | tuple[dict[str, jax.Array], jax.Array]:
    """Smooth measures of one short receding-horizon episode of the point-robot scene.

    The episode is the demo's (`jaxsafe.bench.demo.run_episodes`): each replan samples a chunk at
    the current position and executes its first `scene.execute` actions, clipped to
    |a| <= 1, but it runs only `num_replans` replans (T = num_replans * execute steps), so
    that the final distance to the goal still says how far the detour set the robot back.

    Args:
      params: gamma, d_safe (m), radius (m) of the barrier spheres.
      key: PRNG key; split into one noise key per replan (common random numbers).
      scene: the point-robot scene. num_replans: R (static).
      method: "none", "posthoc_trajectory" or "trajectory" (no execute-time filter).
      diff: the solver's gradient mode. temperature: soft-min t, metres.
      solver_options: `jaxsafe.correct` options (default DEMO_SOLVER_OPTIONS).
      guide_iters: as `sampler_measures`'.
      return_converged: also return whether every replan's draw converged.
    Returns:
      The module docstring's measures, scalars; with `return_converged`, the pair
      (measures, () bool: `draw_converged` of every replan).
    """
    if method == "single_step":
        raise ValueError("episode_measures has no execute-time filter; use another method")
    options = {**(demo.DEMO_SOLVER_OPTIONS if solver_options is None else solver_options)}
    options["diff"] = diff
    obstacles, config = _pr_setup(scene, params)
    policy = demo.point_robot_policy(scene)
    predictor = scene.predictor
    dtype = params.gamma.dtype
    goal = jnp.asarray([*scene.goal, 0.0], dtype)
    start = jnp.asarray([*scene.start, 0.0], dtype)

    def plan(pos, key):
        s = demo.draw_chunk(
            scene, policy, key, pos, goal, obstacles, config, method, options, guide_iters, True
        )
        distances = _distances(predictor(s.actions, pos), obstacles, config)
        corr = correction_sq(s.trace, policy, (pos, goal))
        return s.actions, (corr, distances, draw_converged(s))

    def act(p, a):
        new = predictor(jnp.clip(a, -1.0, 1.0)[None], p)[1]
        return new, new

    keys = jax.random.split(key, num_replans)
    _, visited, (corr, distances, converged) = episodes_lib.run(
        start, keys, plan, episodes_lib.per_action(act), scene.execute
    )
    path = jnp.concatenate([start[None], visited.reshape(-1, 3)], axis=0)[:, :2]
    measures = _path_measures(scene, path, corr, distances, temperature)
    return (measures, jnp.all(converged)) if return_converged else measures


def _path_measures(scene, path, corr, distances, temperature) -> dict[str, jax.Array]:
    goal = jnp.asarray(scene.goal, path.dtype)
    to_goal = jnp.linalg.norm(path - goal[None], axis=-1)  # (T+1,)
    executed = softmin(jax.vmap(scene.box_distance)(path), temperature)
    # Progress per replan: goal distance at each replan's start minus at its end.
    at_replans = to_goal[:: scene.execute]
    cruise = scene.execute * scene.dt * scene.speed * scene.nominal_speed
    stall = 1.0 - (at_replans[:-1] - at_replans[1:]) / cruise
    seg = path[1:] - path[:-1]
    # The robot always moves (the field never stops short of the goal in a short
    # episode), so segment norms are > 0 and differentiable; the guard is for the limit.
    length = jnp.sum(jnp.sqrt(jnp.sum(seg * seg, axis=-1) + 1e-18))
    return {
        "correction_sq": jnp.sum(corr),
        "predicted_clearance": softmin(distances, temperature),
        "executed_clearance": executed,
        "soft_collision": temperature * jax.nn.softplus(-executed / temperature),
        "final_distance": to_goal[-1],
        "progress": to_goal[0] - to_goal[-1],
        "deadlock": _softmax(stall, 0.05),
        "path_length": length,
    }


class Sensitivities(NamedTuple):
    """What `sensitivities` returns for one draw (or episode).

    Attributes:
      values: {measure: ()} the measures.
      grads: {measure: Params} d measure / d theta (per metre for d_safe and radius).
      converged: () bool, every correction the draw scheduled converged (`draw_converged`):
        where False the gradients are those of unconverged solves (not of the map the
        solver defines), so do not use them.
    """

    values: dict
    grads: dict
    converged: jax.Array


class MeanSensitivities(NamedTuple):
    """What `mean_sensitivities` returns: means over the converged draws only.

    Attributes:
      values, grads: means over the draws whose `converged` is True (NaN if none is).
      converged: (E,) bool per draw. excluded: () int, the draws left out of the means.
    """

    values: dict
    grads: dict
    converged: jax.Array
    excluded: jax.Array


def sensitivities(measure_fn: Callable[..., Any], params: Params, *args, **kwargs) -> Sensitivities:
    """The measures of one draw, d measure / d theta for each, and whether the draw converged.

    `measure_fn(params, *args, return_converged=True, **kwargs)` must return (measures,
    converged), as `sampler_measures`, `episode_measures` and `tabletop_measures` do.
    Reverse mode (`jax.jacrev`), so it works with both solver gradient modes; units are the
    measure's per parameter unit (per metre for d_safe and radius).
    """

    def f(p):
        values, converged = measure_fn(p, *args, return_converged=True, **kwargs)
        return values, (values, converged)

    grads, (values, converged) = jax.jacrev(f, has_aux=True)(params)
    return Sensitivities(values, grads, converged)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean over the leading axis where mask (E,) holds; NaN where it holds nowhere."""
    m = mask.reshape(mask.shape + (1,) * (x.ndim - 1))
    n = jnp.sum(mask)
    total = jnp.sum(jnp.where(m, x, 0.0), axis=0)
    return jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.nan)


def mean_sensitivities(
    measure_fn: Callable[..., Any], params: Params, keys: jax.Array, *draw_args, **kwargs
) -> MeanSensitivities:
    """`sensitivities` for each draw (E,), averaged over the converged draws.

    The draws whose corrections did not all converge are left out of both means (their
    values and derivatives are not those of the solver's map) and counted in `excluded`;
    `converged` says which they were.

    Args:
      measure_fn: as `sensitivities`'. params: theta, shared by every draw.
      keys: (E,) the draws' keys. draw_args: further per-draw arguments of `measure_fn`
        with leading axis E (e.g. one scene per draw). kwargs: shared, static.
    """
    per = jax.vmap(lambda k, *a: sensitivities(measure_fn, params, k, *a, **kwargs))(
        keys, *draw_args
    )
    ok = per.converged
    values = jax.tree.map(lambda x: _masked_mean(x, ok), per.values)
    grads = jax.tree.map(lambda x: _masked_mean(x, ok), per.grads)
    return MeanSensitivities(values, grads, ok, jnp.sum(~ok))


# ----------------------------------------------------------------------------- tabletop (MJX)


class TabletopSetup(NamedTuple):
    """One MJX tabletop scenario, the arm already close to the obstacle (a pytree).

    Attributes:
      predictor: `jaxsafe.dynamics.mjx.MJXPredictor` (TCP positions).
      state: `jaxsafe.scenes.tabletop.State` where the episode starts.
      centers: (K, 3) the obstacle's covering spheres, metres.
      radius: () their nominal radius, metres.
      goal: (3,) where the policy heads: beyond the obstacle, so that it must be avoided.
      semi_axes: (3,) the end-effector ellipsoid, metres (the paper's).
    """

    predictor: Any
    state: Any
    centers: jax.Array
    radius: jax.Array
    goal: jax.Array
    semi_axes: jax.Array


def _to_dtype(tree, dtype):
    return jax.tree.map(
        lambda x: (
            x.astype(dtype)
            if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating)
            else x
        ),
        tree,
    )


def tabletop_setup(
    env: Any,
    episode: int = 0,
    *,
    standoff: float = 0.02,
    beyond: float = 0.25,
    dtype: Any = None,
) -> TabletopSetup:
    """Drives the arm of `env` (a `jaxsafe.scenes.make(...)` tabletop) towards its obstacle.

    From the seeded initial state `episode`, the TCP moves in a straight line at unit
    speed towards the top covering sphere until its ellipsoid barrier (d_safe = 0) is
    about `standoff` metres; the goal lies `beyond` metres past the sphere's centre on the
    same line, so the policy heads straight through the obstacle.

    Args:
      env: a tabletop scene. episode: its initial state. standoff, beyond: metres.
      dtype: float dtype of the returned model, state and geometry (e.g. jnp.float64 for
        gradient checks; default: the env's).
    Returns:
      A `TabletopSetup`.
    """
    from jaxsafe.dynamics.mjx import MJXPredictor

    predictor = MJXPredictor.from_env(env)
    state = env.reset(episode)
    spheres = env.obstacle_spheres(state)
    centers, radius = np.asarray(spheres.centers), float(spheres.radii[0])
    semi_axes = np.asarray(barriers.SafetyConfig().semi_axes)
    tcp = np.asarray(env.tcp(state), np.float64)
    target = centers[-1].astype(np.float64)
    direction = (target - tcp) / np.linalg.norm(target - tcp)

    # The plan: unit-speed steps of 0.01 m along the line while the ellipsoid barrier
    # (d_safe = 0) of the next point stays above the standoff; the controller tracks its
    # target within ~1e-4 m, so the plan is the path.
    line = tcp[None] + 0.01 * np.arange(1, 200)[:, None] * direction[None]
    b = np.min(
        np.asarray(
            barriers.barrier_values(
                jnp.asarray(line, jnp.float32), spheres, barriers.SafetyConfig(d_safe=0.0)
            )
        ),
        axis=1,
    )
    n = int(np.argmax(b <= standoff))  # steps taken: the next one would cross the standoff
    actions = np.zeros((n, 7))
    actions[:, :3] = direction
    actions[:, 6] = -1.0
    state, _ = jax.jit(lambda p, s, a: p.advance(a, s))(
        predictor, state, jnp.asarray(actions, jnp.float32)
    )
    goal = target + beyond * direction
    if dtype is not None:
        predictor = dataclasses.replace(
            predictor, model_arrays=_to_dtype(predictor.model_arrays, dtype)
        )
        state = _to_dtype(state, dtype)
    dt = dtype or jnp.float32
    return TabletopSetup(
        predictor=predictor,
        state=state,
        centers=jnp.asarray(centers, dt),
        radius=jnp.asarray(radius, dt),
        goal=jnp.asarray(goal, dt),
        semi_axes=jnp.asarray(semi_axes, dt),
    )


def _tabletop_policy(setup: TabletopSetup, horizon: int, speed: float, std: float):
    """One-mode Gaussian-mixture field: constant unit-`speed` translation to the goal."""

    def velocity(x, tau, obs):
        tcp = obs
        to_goal = setup.goal - tcp
        heading = to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-6)
        mean = jnp.concatenate(
            [speed * heading, jnp.zeros(3, x.dtype), -jnp.ones(1, x.dtype)]
        )  # translate, hold the orientation, gripper open
        means = jnp.broadcast_to(mean[None, None, :], (1, horizon, 7))
        mix = GaussianMixture(means, jnp.full((1,), std, x.dtype), jnp.zeros((1,), x.dtype))
        return gaussian_mixture_velocity(x, tau, mix)

    return velocity


def tabletop_measures(
    params: Params,
    key: jax.Array,
    setup: TabletopSetup,
    *,
    num_replans: int = 2,
    execute: int = 2,
    horizon: int = 4,
    num_steps: int = 3,
    speed: float = 0.8,
    std: float = 0.05,
    diff: str = "implicit",
    guard: str = "mjx",
    temperature: float = DEFAULT_TEMPERATURE,
    solver_options: dict | None = None,
    guide_iters: int | None = demo.GUIDE_ITERS,
    return_converged: bool = False,
) -> dict[str, jax.Array] | tuple[dict[str, jax.Array], jax.Array]:
    """Smooth measures of a short receding-horizon episode on the MJX tabletop.

    Each replan samples a (horizon, 7) chunk with the guided sampler ("trajectory"), the
    MJX predictor guarding the TCP ellipsoid against the obstacle's spheres of radius
    `params.radius`, and executes its first `execute` actions on the kinematic arm.

    Args:
      params: gamma, d_safe (m), radius (m) of the barrier spheres.
      key: PRNG key (one noise draw per replan, held fixed).
      setup: from `tabletop_setup`. num_replans, execute, horizon, num_steps: static.
      speed: the policy's translation speed, normalised units (0.01 m per unit per step).
      std: the policy's action spread. diff: the solver's gradient mode.
      guard: the sampler's predictor: "mjx" (the MJX rollout, exact) or
        "single_integrator" (`jaxsafe.SingleIntegrator()`, within 1e-3 m of it in free
        motion and ~10x faster to compile: the MJX rollout then enters only through the
        executed path and the states the replans start from).
      temperature: soft-min t, metres. solver_options: `jaxsafe.correct` options (default:
        the augmented Lagrangian, 12 outer iterations, |a| <= 1). guide_iters: as
        `sampler_measures`'. return_converged: as `episode_measures`'.
    Returns:
      {"correction_sq", "predicted_clearance", "executed_clearance", "soft_collision",
       "final_distance", "progress"}: scalars (see the module docstring); with
      `return_converged`, the pair (measures, () bool).
    """
    options = {"method": "auglag", "action_bound": 1.0, **(solver_options or {}), "diff": diff}
    dtype = setup.centers.dtype
    config = barriers.SafetyConfig(
        semi_axes=setup.semi_axes, d_safe=params.d_safe, gamma=params.gamma
    )
    k = setup.centers.shape[0]
    obstacles = geometry.Spheres(setup.centers, jnp.broadcast_to(params.radius, (k,)))
    true = geometry.Spheres(setup.centers, jnp.broadcast_to(setup.radius, (k,)))
    truth = barriers.SafetyConfig(semi_axes=setup.semi_axes, d_safe=0.0)
    policy = _tabletop_policy(setup, horizon, speed, std)
    predictor = setup.predictor
    tcp0 = setup.state.data.site_xpos[predictor.index.tcp_site].astype(dtype)
    if guard not in ("mjx", "single_integrator"):
        raise ValueError(f"guard must be 'mjx' or 'single_integrator'; got {guard!r}")

    def plan(state, key):
        tcp = state.data.site_xpos[predictor.index.tcp_site].astype(dtype)
        if guard == "mjx":
            guard_fn, guard_state = predictor, state
        else:
            guard_fn, guard_state = SingleIntegrator(), tcp
        s = sampler.sample(
            policy,
            key,
            tcp,
            guard_state,
            obstacles,
            config,
            guard_fn,
            method="trajectory",
            num_steps=num_steps,
            horizon=horizon,
            action_dim=7,
            return_trace=True,
            solver_options=options,
            guide_iters=guide_iters,
        )
        distances = _distances(guard_fn(s.actions, guard_state).astype(dtype), obstacles, config)
        corr = correction_sq(s.trace, policy, tcp)
        return s.actions, (corr, distances, draw_converged(s))

    def act(state, actions):
        state, tcps = predictor.advance(jnp.clip(actions, -1.0, 1.0), state)
        return state, tcps.astype(dtype)

    keys = jax.random.split(key, num_replans)
    _, tcps, (corr, distances, converged) = episodes_lib.run(setup.state, keys, plan, act, execute)
    path = jnp.concatenate([tcp0[None], tcps.reshape(-1, 3)], axis=0)
    executed = softmin(barriers.barrier_values(path, true, truth), temperature)
    to_goal = jnp.linalg.norm(path - setup.goal[None], axis=-1)
    measures = {
        "correction_sq": jnp.sum(corr),
        "predicted_clearance": softmin(distances, temperature),
        "executed_clearance": executed,
        "soft_collision": temperature * jax.nn.softplus(-executed / temperature),
        "final_distance": to_goal[-1],
        "progress": to_goal[0] - to_goal[-1],
    }
    return (measures, jnp.all(converged)) if return_converged else measures


# ----------------------------------------------------------------------------- sweep


def _point_config(scene: pr.PointRobotScene, gamma, d_safe) -> barriers.SafetyConfig:
    return barriers.SafetyConfig(semi_axes=(scene.robot_radius,) * 3, d_safe=d_safe, gamma=gamma)


def _outcomes(gamma, d_safe, keys, scene, solver_options):
    """Full episodes (the demo's, `demo.run_episodes`) for one config: (E,) each."""
    config = _point_config(scene, gamma, d_safe)
    run = jax.vmap(
        lambda k: demo.episode(k, scene, config, "trajectory", solver_options, demo.GUIDE_ITERS)
    )
    _, collided, reached, steps, length, _ = run(keys)
    return collided, reached, steps, length


def _mean_gradients(gamma, d_safe, keys, scene, num_replans, diff, solver_options, guide_iters):
    """Means over the converged episodes of the SMOOTH_MEASURES, their (gamma, d_safe)
    gradients (NaN where no episode converged), and how many episodes were left out."""
    radius = jnp.asarray(scene.cover_radius, jnp.result_type(float))

    def measures(gd, k):
        params = Params(gd[0], gd[1], radius)
        values, converged = episode_measures(
            params,
            k,
            scene,
            num_replans=num_replans,
            diff=diff,
            solver_options=solver_options,
            guide_iters=guide_iters,
            return_converged=True,
        )
        stacked = jnp.stack([values[name] for name in SMOOTH_MEASURES])
        return stacked, (stacked, converged)

    gd = jnp.stack([gamma, d_safe])
    grads, (values, ok) = jax.vmap(lambda k: jax.jacrev(measures, has_aux=True)(gd, k))(keys)
    return _masked_mean(values, ok), _masked_mean(grads, ok), jnp.sum(~ok)


def sweep(
    key: jax.Array,
    gammas: Sequence[float],
    d_safes: Sequence[float],
    scene: pr.PointRobotScene = FIGURE1,
    *,
    num_episodes: int = 100,
    grad_episodes: int = 8,
    grad_replans: int = 4,
    cells_per_chunk: int = 4,
    diff: str = "implicit",
    solver_options: dict | None = None,
    grad_guide_iters: int | None = None,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Outcome rates and smooth-measure gradients over a (gamma, d_safe) grid.

    One vmapped program over the grid's cells (and, inside, over episodes); the grid runs
    in chunks of `cells_per_chunk` cells (the last padded), one compiled program for all,
    with a tqdm bar over chunks. Every cell uses the same episode keys (common random
    numbers), so differences between cells are not sampling noise of the starts.

    Args:
      key: PRNG key. gammas: (G,) in (0, 1]. d_safes: (D,) metres >= 0.
      scene: the point-robot scene. num_episodes: full episodes per cell (rates).
      grad_episodes, grad_replans: episodes per cell, and their length in replans, of the
        smooth measures whose gradients are returned (`episode_measures`).
      diff: the solver's gradient mode. solver_options: default DEMO_SOLVER_OPTIONS.
      grad_guide_iters: the sampler's guidance budget in the gradient episodes (None: the
        full budget at every Euler step, so that corrections can converge: with the
        demo's budget of 3 the guidance corrections stop unconverged, and such episodes
        are left out of the gradient means). The rate episodes keep the demo's.
      progress: draw the progress bar.
    Returns:
      numpy arrays, grid axes (D, G) (rows d_safe, columns gamma): "gammas", "d_safes",
      "collision_rate", "deadlock_rate", "success_rate", "path_length" (mean over episodes
      that reached the goal, metres; NaN if none), "mean_steps"; for each SMOOTH_MEASURES
      name its mean "smooth_<name>" (D, G) over the short episodes and "grad_<name>"
      (D, G, 2): d/dgamma, d/dd_safe (per metre), both over the short episodes whose
      corrections all converged (NaN in a cell where none did); "grad_excluded" (D, G):
      how many short episodes per cell were left out of those means.
    """
    options = demo.DEMO_SOLVER_OPTIONS if solver_options is None else solver_options
    gammas, d_safes = np.asarray(gammas, float), np.asarray(d_safes, float)
    gg, dd = np.meshgrid(gammas, d_safes)  # (D, G)
    cells = np.stack([gg.ravel(), dd.ravel()], -1)
    n = cells.shape[0]
    chunks = math.ceil(n / cells_per_chunk)
    padded = np.concatenate([cells, np.repeat(cells[-1:], chunks * cells_per_chunk - n, 0)])
    dtype = jnp.result_type(float)
    k_run, k_grad = jax.random.split(key)
    run_keys = jax.random.split(k_run, num_episodes)
    grad_keys = jax.random.split(k_grad, grad_episodes)

    @jax.jit
    def run_chunk(cg, cd):
        outcomes = jax.vmap(lambda g, d: _outcomes(g, d, run_keys, scene, options))(cg, cd)
        values, grads, excluded = jax.vmap(
            lambda g, d: _mean_gradients(
                g, d, grad_keys, scene, grad_replans, diff, options, grad_guide_iters
            )
        )(cg, cd)
        return outcomes, values, grads, excluded

    from tqdm.auto import tqdm

    parts = []
    for c in tqdm(range(chunks), desc="grid chunks", unit="chunk", disable=not progress):
        block = jnp.asarray(padded[c * cells_per_chunk : (c + 1) * cells_per_chunk], dtype)
        parts.append(jax.device_get(run_chunk(block[:, 0], block[:, 1])))
    (collided, reached, steps, length), values, grads, excluded = jax.tree.map(
        lambda *xs: np.concatenate(xs)[:n], *parts
    )
    reached = reached.astype(bool)
    shape = gg.shape
    with np.errstate(invalid="ignore"):
        mean_length = np.where(
            reached.any(1), np.sum(length * reached, 1) / np.maximum(reached.sum(1), 1), np.nan
        )
    out = {
        "gammas": gammas,
        "d_safes": d_safes,
        "collision_rate": collided.mean(1).reshape(shape),
        "deadlock_rate": 1.0 - reached.mean(1).reshape(shape),
        "success_rate": (reached & ~collided.astype(bool)).mean(1).reshape(shape),
        "path_length": mean_length.reshape(shape),
        "mean_steps": steps.mean(1).reshape(shape),
    }
    for i, name in enumerate(SMOOTH_MEASURES):
        out[f"smooth_{name}"] = values[:, i].reshape(shape)
        out[f"grad_{name}"] = grads[:, i, :].reshape(*shape, 2)
    out["grad_excluded"] = excluded.reshape(shape)
    return out


_PANELS = (
    ("collision_rate", "soft_collision", "collision rate", "%"),
    ("deadlock_rate", "deadlock", "deadlock rate", "%"),
    ("path_length", "path_length", "path length (m)", ""),
)


def plot_sweep(result: dict, path, marks: dict | None = None) -> None:
    """Heat maps of the sweep's outcome rates with the smooth measures' gradients as arrows.

    Each panel: one outcome over (gamma, d_safe), and arrows of the gradient of its smooth
    counterpart (soft collision, deadlock measure, short-episode path length): the
    direction of steepest ascent in axis units normalised by the grid's extent, drawn at
    unit length (magnitudes are in `sweep`'s output and the table); a dot where the
    measure does not move.

    Args:
      result: `sweep`'s output (numpy arrays). path: the PNG to write.
      marks: label -> (gamma, d_safe) points to mark (e.g. the paper's and the tuned).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g, d = np.asarray(result["gammas"]), np.asarray(result["d_safes"])
    span_g = max(float(np.ptp(g)), 1e-9)
    span_d = max(float(np.ptp(d)), 1e-9)
    gg, dd = np.meshgrid(g, d)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    for ax, (rate, smooth, title, unit) in zip(axes, _PANELS, strict=True):
        z = np.asarray(result[rate]) * (100.0 if unit == "%" else 1.0)
        mesh = ax.pcolormesh(gg, dd * 1000, z, shading="nearest", cmap="viridis")
        fig.colorbar(mesh, ax=ax, label=f"{title}" + (" (%)" if unit == "%" else ""))
        grad = np.asarray(result[f"grad_{smooth}"])
        # Components per unit of the axes' extent; the gradients span orders of magnitude
        # across the grid, so arrows show the direction (unit length, 0.4 of a cell) and
        # cells where the measure does not move (|grad| < 1e-9) get a dot.
        u, v = grad[..., 0] * span_g, grad[..., 1] * span_d
        mag = np.hypot(u, v)
        flat = ~(mag > 1e-9)
        safe = np.where(flat, 1.0, mag)
        cell = 0.4 / max(len(g) - 1, len(d) - 1, 1)
        ax.quiver(
            gg[~flat],
            dd[~flat] * 1000,
            (u / safe * cell * span_g)[~flat],
            (v / safe * cell * span_d * 1000)[~flat],
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color="white",
            width=0.007,
        )
        ax.plot(gg[flat], dd[flat] * 1000, ".", color="white", ms=3)
        for label, (mg, md) in (marks or {}).items():
            ax.plot(mg, md * 1000, "o", mfc="none", mec="red", ms=10, mew=2)
            ax.annotate(
                label,
                (mg, md * 1000),
                xytext=(6, 6),
                textcoords="offset points",
                color="red",
                fontsize=9,
            )
        ax.set_xlabel("gamma")
        ax.set_ylabel("d_safe (mm)")
        ax.set_title(f"{title}; arrows: ascent of {smooth.replace('_', ' ')}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


# ----------------------------------------------------------------------------- tuning


def _unconstrained(gamma: float, d_safe: float) -> jax.Array:
    """(2,) u with gamma = sigmoid(u0), d_safe = softplus(u1) (inverse of `_constrained`)."""
    u0 = math.log(gamma / (1.0 - gamma))
    u1 = math.log(math.expm1(d_safe))
    return jnp.asarray([u0, u1], jnp.result_type(float))


def _constrained(u: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jax.nn.sigmoid(u[0]), jax.nn.softplus(u[1])


def tuning_objective(
    gamma: jax.Array,
    d_safe: jax.Array,
    keys: jax.Array,
    scene: pr.PointRobotScene = FIGURE1,
    *,
    weight: float = 100.0,
    num_replans: int = 4,
    diff: str = "implicit",
    solver_options: dict | None = None,
    guide_iters: int | None = None,
    return_converged: bool = False,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """Mean over episodes of progress - weight * soft_collision (metres; to maximise).

    `weight` = 100 prices 1 cm of penetration like 1 m of lost progress, i.e. a collision
    like failing the short episode; the barrier sphere radius stays the scene's.

    Args:
      gamma, d_safe: () the parameters. keys: (E,) episode keys (held fixed: common random
        numbers make the objective a smooth function of the parameters).
      scene, num_replans, diff, solver_options: as `episode_measures`.
      guide_iters: as `episode_measures`' (default None, the full budget: see `sweep`).
      return_converged: also return () bool, every episode's corrections all converged.
    """
    params = Params(gamma, d_safe, jnp.asarray(scene.cover_radius, gamma.dtype))
    per, converged = jax.vmap(
        lambda k: episode_measures(
            params,
            k,
            scene,
            num_replans=num_replans,
            diff=diff,
            solver_options=solver_options,
            guide_iters=guide_iters,
            return_converged=True,
        )
    )(keys)
    value = jnp.mean(per["progress"] - weight * per["soft_collision"])
    return (value, jnp.all(converged)) if return_converged else value


def tune(
    key: jax.Array,
    scene: pr.PointRobotScene = FIGURE1,
    *,
    init: tuple[float, float] = (0.9, 0.01),
    steps: int = 12,
    learning_rate: float = 0.15,
    num_episodes: int = 8,
    weight: float = 100.0,
    num_replans: int = 4,
    diff: str = "implicit",
    solver_options: dict | None = None,
    guide_iters: int | None = None,
    progress: bool = True,
) -> dict:
    """Gradient ascent on `tuning_objective` with optax's adam, gamma = sigmoid(u0) and
    d_safe = softplus(u1) (so every iterate is a valid config).

    Args:
      key: PRNG key of the (fixed) training episodes. init: (gamma, d_safe) start.
      steps, learning_rate: adam's (learning rate in u units per step).
      num_episodes: episodes per objective evaluation. The rest: `tuning_objective`'s.
    Returns:
      {"gamma", "d_safe": tuned floats, "history": [{"step", "gamma", "d_safe",
       "objective", "dropped_gradients"}], "best_step"}: dropped_gradients counts the
       episodes left out of the step's gradient (not converged, or not finite); the tuned
       values are the iterate with the best objective seen (the objective is a noisy,
       piecewise-smooth function of the parameters).
    """
    import optax

    keys = jax.random.split(key, num_episodes)

    @jax.jit
    def value_and_grad(u):
        def f(u, k):
            g, d = _constrained(u)
            return tuning_objective(
                g,
                d,
                k[None],
                scene,
                weight=weight,
                num_replans=num_replans,
                diff=diff,
                solver_options=solver_options,
                guide_iters=guide_iters,
                return_converged=True,
            )

        # Per episode, so that an episode whose corrections did not all converge (its
        # derivative is not that of the solver's map), or whose gradient is not finite (a
        # degenerate KKT system in the implicit derivative), is left out of the mean
        # instead of steering the parameters; the count is kept.
        (values, converged), grads = jax.vmap(
            jax.value_and_grad(f, has_aux=True), in_axes=(None, 0)
        )(u, keys)
        ok = jnp.all(jnp.isfinite(grads), axis=1) & jnp.isfinite(values) & converged
        n = jnp.maximum(jnp.sum(ok), 1)
        grad = jnp.sum(jnp.where(ok[:, None], grads, 0.0), axis=0) / n
        return jnp.mean(values), grad, jnp.sum(~ok)

    opt = optax.adam(learning_rate)
    u = _unconstrained(*init)
    state = opt.init(u)
    history = []
    from tqdm.auto import trange

    for i in trange(steps + 1, desc="tuning", unit="step", disable=not progress):
        value, grad, dropped = value_and_grad(u)
        g, d = _constrained(u)
        history.append(
            {
                "step": i,
                "gamma": float(g),
                "d_safe": float(d),
                "objective": float(value),
                "dropped_gradients": int(dropped),
            }
        )
        if i == steps:
            break
        updates, state = opt.update(-grad, state)  # ascent
        u = optax.apply_updates(u, updates)
    best = max(range(len(history)), key=lambda j: history[j]["objective"])
    return {
        "gamma": history[best]["gamma"],
        "d_safe": history[best]["d_safe"],
        "best_step": best,
        "history": history,
    }


def evaluate(
    key: jax.Array,
    configs: Sequence[tuple[float, float]],
    scene: pr.PointRobotScene = FIGURE1,
    *,
    num_episodes: int = 100,
    solver_options: dict | None = None,
) -> list[dict]:
    """Collision/deadlock/success rates and path length of full episodes per (gamma, d_safe),
    as one vmapped program over the configs (same episode keys for each)."""
    options = demo.DEMO_SOLVER_OPTIONS if solver_options is None else solver_options
    keys = jax.random.split(key, num_episodes)
    cfg = jnp.asarray(configs, jnp.result_type(float))
    run = jax.jit(jax.vmap(lambda g, d: _outcomes(g, d, keys, scene, options)))
    collided, reached, steps, length = jax.device_get(run(cfg[:, 0], cfg[:, 1]))
    rows = []
    for i, (g, d) in enumerate(configs):
        ep = demo.Episodes(
            paths=np.zeros((num_episodes, 1, 2)),
            collided=collided[i],
            reached=reached[i],
            steps=steps[i],
            path_length=length[i],
            min_clearance=np.zeros(num_episodes),
        )
        s = demo.summarize(ep)
        s.pop("min_clearance_m")
        rows.append({"gamma": float(g), "d_safe": float(d), **s})
    return rows


def sweep_table(result: dict) -> str:
    """A markdown table of `sweep`'s output: one row per cell."""
    lines = [
        "| gamma | d_safe (m) | collisions | deadlocks | success | path length (m) | "
        "d soft-collision / d (gamma, d_safe) | d deadlock / d (gamma, d_safe) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for i, d in enumerate(result["d_safes"]):
        for j, g in enumerate(result["gammas"]):
            sc = result["grad_soft_collision"][i, j]
            dl = result["grad_deadlock"][i, j]
            lines.append(
                f"| {g:.2f} | {d:.3f} | {100 * result['collision_rate'][i, j]:.0f} % | "
                f"{100 * result['deadlock_rate'][i, j]:.0f} % | "
                f"{100 * result['success_rate'][i, j]:.0f} % | "
                f"{result['path_length'][i, j]:.3f} | ({sc[0]:+.2e}, {sc[1]:+.2e}) | "
                f"({dl[0]:+.2f}, {dl[1]:+.1f}) |"
            )
    return "\n".join(lines)
