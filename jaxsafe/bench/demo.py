"""The point robot's demo (the paper's Figure 1): its flow field, episodes and figure.

Receding horizon (`jaxsafe.bench.episodes.run`): each replan samples one chunk for the
current position and executes its first `scene.execute` actions. "single_step" filters
each executed action at the state where it is executed, as AEGIS does, by the
first-transition CBF constraint. Scene: `jaxsafe.scenes.point_robot.PointRobotScene`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import sampler, solvers
from jaxsafe.bench import episodes as episodes_lib
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.scenes.point_robot import PointRobotScene

__all__ = [
    "DEMO_SOLVER_OPTIONS",
    "GUIDE_ITERS",
    "point_robot_policy",
    "draw_chunk",
    "Episodes",
    "episode",
    "run_episodes",
    "summarize",
    "plot_paths",
]


# The robot cannot exceed unit speed, so corrections are bounded to |a| <= 1: without the
# bound the min-norm correction may "jump" an obstacle in one oversized step that the
# discrete-time barrier never sees (measured: 7-49 % collisions unbounded). 30 outer
# iterations: with the default 12 the augmented Lagrangian left 21 % of "trajectory"
# episodes colliding (infeasible, flagged corrections), with 30 none.
DEMO_SOLVER_OPTIONS = {"action_bound": 1.0, "method": "auglag", "max_iters": 30}
# Solver iterations of the guidance corrections (every scheduled Euler step but the last).
# On `jaxsafe demo`'s 100 "trajectory" episodes 3 gave 1 % collisions and 0 % deadlocks
# against 3 % / 1 % with the full 30 at every step, in a quarter of the time: the next
# Euler step absorbs an inexact correction, and the last one, at full budget, makes the
# chunk safe.
GUIDE_ITERS = 3


def point_robot_policy(scene: PointRobotScene):
    """The analytic velocity field; obs = (position (3,), goal (3,)) -> (H, 3) velocity."""
    angles = np.radians([-scene.mode_angle_deg, 0.0, scene.mode_angle_deg])
    log_w = jnp.log(jnp.asarray(scene.mode_weights))
    step = scene.dt * scene.speed  # metres per unit per step

    def velocity(x, tau, obs):
        position, goal = obs
        to_goal = (goal - position)[:2]
        dist = jnp.linalg.norm(to_goal)
        heading = to_goal / jnp.maximum(dist, 1e-6)
        # Cruise, then slow so that the chunk ends at the goal rather than past it.
        speed = jnp.minimum(scene.nominal_speed, dist / (scene.horizon * step))
        cos, sin = jnp.cos(jnp.asarray(angles, x.dtype)), jnp.sin(jnp.asarray(angles, x.dtype))
        vx = speed * (cos * heading[0] - sin * heading[1])
        vy = speed * (sin * heading[0] + cos * heading[1])
        means = jnp.stack([vx, vy, jnp.zeros_like(vx)], -1)  # (M, 3)
        means = jnp.broadcast_to(means[:, None, :], (3, scene.horizon, 3))
        mixture = GaussianMixture(means, jnp.full((3,), scene.mode_std, x.dtype), log_w)
        return gaussian_mixture_velocity(x, tau, mixture)

    return velocity


class Episodes(NamedTuple):
    """Per-episode outcomes (leading axis: episodes) and executed paths."""

    paths: jax.Array  # (E, T+1, 2) executed positions, metres
    collided: jax.Array  # (E,) bool: the robot disk touched the box
    reached: jax.Array  # (E,) bool: within goal_tolerance before the step limit
    steps: jax.Array  # (E,) control steps until the goal (step_limit if never)
    path_length: jax.Array  # (E,) metres travelled until the goal or the step limit
    min_clearance: jax.Array  # (E,) metres, min signed distance robot disk to box


def draw_chunk(
    scene,
    policy,
    key,
    pos,
    goal,
    obstacles,
    config,
    method,
    solver_options,
    guide_iters,
    return_trace=False,
    num_steps=10,
) -> sampler.Sample:
    """One chunk of the point robot's replan at `pos` (3,) towards `goal` (3,), metres:
    `jaxsafe.sample` with the scene's horizon, 3-D actions and planar predictor."""
    return sampler.sample(
        policy,
        key,
        (pos, goal),
        pos,
        obstacles,
        config,
        scene.predictor,
        method=method,
        num_steps=num_steps,
        horizon=scene.horizon,
        action_dim=3,
        return_trace=return_trace,
        solver_options=solver_options,
        guide_iters=guide_iters,
    )


def episode(key, scene, config, method, solver_options, guide_iters):
    """One receding-horizon episode of the scene: (path (T+1, 2), collided, reached, steps,
    path length, min clearance), as `Episodes` holds them per episode."""
    policy = point_robot_policy(scene)
    obstacles = scene.obstacles
    predictor = scene.predictor
    goal = jnp.asarray([*scene.goal, 0.0])
    n_replans = math.ceil(scene.step_limit / scene.execute)

    def plan(pos, key):
        s = draw_chunk(
            scene, policy, key, pos, goal, obstacles, config, method, solver_options, guide_iters
        )
        return s.actions, ()

    def act(pos, a):
        if method == "single_step":  # AEGIS: filter the action where it is executed
            a = solvers.correct(
                a[None],
                pos,
                obstacles,
                config,
                predictor,
                mode="single_step",
                **(solver_options or {}),
            ).actions[0]
        a = jnp.clip(a, -1.0, 1.0)
        new = predictor(a[None], pos)[1]
        return new, new

    start = jnp.asarray([*scene.start, 0.0])
    keys = jax.random.split(key, n_replans)
    _, visited, _ = episodes_lib.run(start, keys, plan, episodes_lib.per_action(act), scene.execute)
    path = jnp.concatenate([start[None], visited.reshape(-1, 3)], 0)[: scene.step_limit + 1, :2]
    at_goal = jnp.linalg.norm(path - goal[None, :2], axis=-1) < scene.goal_tolerance
    reached = jnp.any(at_goal)
    first = jnp.where(reached, jnp.argmax(at_goal), scene.step_limit)
    seg = jnp.linalg.norm(jnp.diff(path, axis=0), axis=-1)
    length = jnp.sum(jnp.where(jnp.arange(seg.shape[0]) < first, seg, 0.0))
    clearance = jax.vmap(scene.box_distance)(path)
    return path, jnp.min(clearance) < 0, reached, first, length, jnp.min(clearance)


def run_episodes(
    key: jax.Array,
    scene: PointRobotScene,
    method: str,
    *,
    num_episodes: int = 100,
    gamma: float = 0.9,
    d_safe: float = 0.01,
    solver_options: dict | None = None,
    guide_iters: int | None = GUIDE_ITERS,
) -> Episodes:
    """Runs `num_episodes` receding-horizon episodes with one sampling method, vmapped
    (`solver_options`, `guide_iters`: as `jaxsafe.sample`'s)."""
    config = scene.config(gamma, d_safe)
    run = jax.jit(
        jax.vmap(
            lambda k, c: episode(k, scene, c, method, solver_options, guide_iters),
            in_axes=(0, None),
        )
    )
    return Episodes(*run(jax.random.split(key, num_episodes), config))


def summarize(episodes: Episodes) -> dict:
    """Collision rate, deadlock rate (goal not reached), mean steps and path length."""
    reached = np.asarray(episodes.reached)
    return {
        "collision_rate": float(np.mean(episodes.collided)),
        "deadlock_rate": float(1.0 - np.mean(reached)),
        "success_rate": float(np.mean(reached & ~np.asarray(episodes.collided))),
        "mean_steps": float(np.mean(episodes.steps)),
        "mean_path_length_m": float(np.mean(np.asarray(episodes.path_length)[reached]))
        if reached.any()
        else float("nan"),
        "min_clearance_m": float(np.min(episodes.min_clearance)),
    }


_LABELS = {
    "none": "Unguided",
    "single_step": "Single-step CBF (AEGIS-like)",
    "posthoc_trajectory": "Trajectory CBF, post-hoc",
    "trajectory": "Full-trajectory, in generation (paper)",
}


def plot_paths(results: dict, scene: PointRobotScene, path) -> None:
    """The paper's Figure 1: one panel of executed paths per method, coloured by outcome.

    Args:
      results: method name -> `Episodes`, in panel order.
      scene: the scene they ran in. path: where to write the PNG.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    fig, axes = plt.subplots(1, len(results), figsize=(4.6 * len(results), 4.2), sharey=True)
    axes = np.atleast_1d(axes)
    colours = {"success": "#1f77b4", "collision": "#d62728", "deadlock": "#ff7f0e"}
    for ax, (method, ep) in zip(axes, results.items(), strict=True):
        paths = np.asarray(ep.paths)
        collided, reached = np.asarray(ep.collided), np.asarray(ep.reached)
        for p, c, r in zip(paths, collided, reached, strict=True):
            kind = "collision" if c else ("success" if r else "deadlock")
            ax.plot(p[:, 0], p[:, 1], color=colours[kind], lw=0.8, alpha=0.35)
        cx, cy = scene.box_center
        hx, hy = scene.box_half_extents
        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color="0.25", zorder=3))
        for centre, radius in zip(
            np.asarray(scene.obstacles.centers), np.asarray(scene.obstacles.radii), strict=True
        ):
            ax.add_patch(Circle(centre[:2], radius, fill=False, ls="--", lw=0.6, color="0.4"))
        ax.plot(*scene.start, "ko", ms=5)
        ax.plot(*scene.goal, "k*", ms=12)
        s = summarize(ep)
        ax.set_title(
            f"{_LABELS.get(method, method)}\ncollisions {100 * s['collision_rate']:.0f} %, "
            f"deadlocks {100 * s['deadlock_rate']:.0f} %",
            fontsize=10,
        )
        ax.set_aspect("equal")
        ax.set_xlim(-0.1, 1.15)
        ax.set_ylim(-0.45, 0.45)
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    handles = [plt.Line2D([], [], color=c, lw=2, label=k) for k, c in colours.items()]
    fig.suptitle(f"Path distributions, {len(paths)} episodes per method", y=1.0)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.legend(
        handles=handles, loc="lower center", ncol=3, frameon=False, bbox_to_anchor=(0.5, -0.02)
    )
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
