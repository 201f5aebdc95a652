"""The point-robot scene of the paper's Figure 1, vectorised over episodes.

A disk robot in the plane (z = 0) starts at `start` and must reach `goal`, past a
rectangular obstacle lying across the straight line between them. Its policy is an
analytic flow field (`jaxsafe.policies.gaussian_mixture_velocity`) whose modes are
straight-line chunks towards the goal, heading straight or `mode_angle_deg` to either
side: like a VLA trained on obstacle-free demonstrations, it never sees the obstacle.

Units: positions in metres; actions normalised, |a| <= 1, one unit = `speed` m/s, at a
control period `dt` s (so `dt * speed` metres per unit per step); chunks of H actions of
dimension 3 (vx, vy, and an unused vz the robot cannot execute).

The obstacle is a box for collision checking, and the union of a row of equal spheres
for the barriers. Why spheres: the barrier, the paper's ellipsoid distance and the
solver are then exactly the ones guarding the tabletop arm, and the union of spheres
(`cover_rectangle`) contains the rectangle, so a chunk that is safe for the spheres is
safe for the box. The price is a scalloped, slightly inflated outline (by at most
sphere radius - half width at the long sides).

Receding horizon: each replan samples one chunk for the current position and executes
its first `execute` actions. "single_step" filters each executed action at the state
where it is executed, as AEGIS does, by the first-transition CBF constraint.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _pytree, barriers, geometry, sampler, solvers
from jaxsafe.dynamics import SingleIntegrator
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity

__all__ = [
    "PointRobotScene",
    "PlanarIntegrator",
    "Episodes",
    "cover_rectangle",
    "run_episodes",
    "summarize",
    "point_robot_policy",
]


# The robot cannot exceed unit speed, so corrections are bounded to |a| <= 1: without the
# bound the min-norm correction may "jump" an obstacle in one oversized step that the
# discrete-time barrier never sees (measured: 7-49 % collisions unbounded). 30 outer
# iterations: with the default 12 the augmented Lagrangian left 21 % of "trajectory"
# episodes colliding (infeasible, flagged corrections), with 30 none.
DEMO_SOLVER_OPTIONS = {"action_bound": 1.0, "method": "auglag", "max_iters": 30}


def cover_rectangle(center, half_extents, radius: float) -> geometry.Spheres:
    """The fewest equal spheres in a row along the rectangle's long axis covering it.

    Args:
      center: (2,) rectangle centre, metres. half_extents: (2,) half sizes (x, y), metres.
      radius: sphere radius, > the short half extent.
    Returns:
      Spheres in the z = 0 plane whose union contains the rectangle: with w the short and
      l the long half extent, every point of the rectangle is within `radius` of a centre
      when the centres are at most 2 sqrt(radius^2 - w^2) apart and the end ones within
      sqrt(radius^2 - w^2) of the short sides.
    """
    cx, cy = (float(v) for v in center)
    hx, hy = (float(v) for v in half_extents)
    along_y = hy >= hx
    w, length = (hx, hy) if along_y else (hy, hx)
    if radius <= w:
        raise ValueError(f"radius must exceed the short half extent {w}; got {radius}")
    reach = math.sqrt(radius**2 - w**2)
    end = max(length - reach, 0.0)
    n = 1 if end == 0.0 else math.ceil(2 * end / (2 * reach)) + 1
    offsets = np.linspace(-end, end, n)
    if along_y:
        centers = np.stack([np.full(n, cx), cy + offsets, np.zeros(n)], -1)
    else:
        centers = np.stack([cx + offsets, np.full(n, cy), np.zeros(n)], -1)
    return geometry.Spheres(centers, np.full(n, radius))


@dataclasses.dataclass(frozen=True)
class PlanarIntegrator:
    """Single integrator in the plane: (H, d) normalised actions -> (H+1, 3), z fixed.

    Positions p_i = p0 + dt * speed * sum_{k<=i} [a_k[0], a_k[1], 0]. The vz action has no
    effect, so corrections never use it (its Jacobian is zero).
    """

    dt: float = 0.1
    speed: float = 0.5

    def __call__(self, actions: jax.Array, p0: jax.Array) -> jax.Array:
        planar = actions[:, :3] * jnp.asarray([1.0, 1.0, 0.0], actions.dtype)[None, :]
        return SingleIntegrator(dt=self.dt, scale=self.speed)(planar, p0)


_pytree.register(PlanarIntegrator, ["dt", "speed"])


@dataclasses.dataclass(frozen=True)
class PointRobotScene:
    """Geometry, robot, policy and episode settings of the Figure 1 scene (metres, s)."""

    start: tuple[float, float] = (0.0, 0.0)
    goal: tuple[float, float] = (1.0, 0.0)
    box_center: tuple[float, float] = (0.5, 0.0)
    box_half_extents: tuple[float, float] = (0.05, 0.15)
    cover_radius: float = 0.06
    robot_radius: float = 0.04
    dt: float = 0.1
    speed: float = 0.5
    horizon: int = 10
    execute: int = 5
    step_limit: int = 80
    goal_tolerance: float = 0.05
    nominal_speed: float = 0.8  # normalised units: the policy's cruising speed
    mode_angle_deg: float = 25.0
    mode_weights: tuple[float, float, float] = (0.25, 0.5, 0.25)
    mode_std: float = 0.1

    @property
    def obstacles(self) -> geometry.Spheres:
        return cover_rectangle(self.box_center, self.box_half_extents, self.cover_radius)

    @property
    def predictor(self) -> PlanarIntegrator:
        return PlanarIntegrator(dt=self.dt, speed=self.speed)

    def config(self, gamma: float = 0.9, d_safe: float = 0.01) -> barriers.SafetyConfig:
        """The robot as a sphere of `robot_radius` (an ellipsoid with equal semi-axes)."""
        return barriers.SafetyConfig(semi_axes=(self.robot_radius,) * 3, d_safe=d_safe, gamma=gamma)

    def box_distance(self, xy: jax.Array) -> jax.Array:
        """Signed distance (metres) from the robot disk at xy (2,) to the box."""
        c = jnp.asarray(self.box_center, xy.dtype)
        h = jnp.asarray(self.box_half_extents, xy.dtype)
        q = jnp.abs(xy - c) - h
        outside = jnp.linalg.norm(jnp.maximum(q, 0.0))
        inside = jnp.minimum(jnp.max(q), 0.0)
        return outside + inside - self.robot_radius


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


def _episode(key, scene, config, method, solver_options, guide_iters):
    policy = point_robot_policy(scene)
    obstacles = scene.obstacles
    predictor = scene.predictor
    goal = jnp.asarray([*scene.goal, 0.0])
    n_replans = math.ceil(scene.step_limit / scene.execute)

    def replan(pos, key):
        chunk = sampler.sample(
            policy,
            key,
            (pos, goal),
            pos,
            obstacles,
            config,
            predictor,
            method=method,
            horizon=scene.horizon,
            action_dim=3,
            solver_options=solver_options,
            guide_iters=guide_iters,
        ).actions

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

        _, visited = jax.lax.scan(act, pos, chunk[: scene.execute])
        return visited[-1], visited

    start = jnp.asarray([*scene.start, 0.0])
    _, visited = jax.lax.scan(replan, start, jax.random.split(key, n_replans))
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
    guide_iters: int | None = sampler.GUIDE_ITERS,
) -> Episodes:
    """Runs `num_episodes` receding-horizon episodes with one sampling method, vmapped
    (`solver_options`, `guide_iters`: as `jaxsafe.sample`'s)."""
    config = scene.config(gamma, d_safe)
    run = jax.jit(
        jax.vmap(
            lambda k, c: _episode(k, scene, c, method, solver_options, guide_iters),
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
