"""The point-robot scene of the paper's Figure 1: geometry, robot and episode settings.

A disk robot in the plane (z = 0) starts at `start` and must reach `goal`, past a
rectangular obstacle lying across the straight line between them. Its policy (the demo's
analytic flow field, `jaxsafe.bench.demo.point_robot_policy`) heads straight at the goal
or `mode_angle_deg` to either side: like a VLA trained on obstacle-free demonstrations, it
never sees the obstacle. The scene holds the field's settings; the field, the episodes and
the figure are experiments (`jaxsafe.bench.demo`).

Units: positions in metres; actions normalised, |a| <= 1, one unit = `speed` m/s, at a
control period `dt` s (so `dt * speed` metres per unit per step); chunks of H actions of
dimension 3 (vx, vy, and an unused vz the robot cannot execute).

The obstacle is a box for collision checking, and the union of a row of equal spheres
for the barriers. Why spheres: the barrier, the paper's ellipsoid distance and the
solver are then exactly the ones guarding the tabletop arm, and the union of spheres
(`cover_rectangle`) contains the rectangle, so a chunk that is safe for the spheres is
safe for the box. The price is a scalloped, slightly inflated outline (by at most
sphere radius - half width at the long sides).

Names that moved to `jaxsafe.bench.demo` keep working here (PEP 562, loaded on first
use): `DEMO_SOLVER_OPTIONS`, `point_robot_policy`, `Episodes`, `run_episodes`,
`summarize`, `plot_paths`.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _pytree, barriers, geometry
from jaxsafe.dynamics import SingleIntegrator

__all__ = ["PointRobotScene", "PlanarIntegrator", "cover_rectangle"]

_MOVED = (
    "DEMO_SOLVER_OPTIONS",
    "point_robot_policy",
    "Episodes",
    "run_episodes",
    "summarize",
    "plot_paths",
)


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        return getattr(importlib.import_module("jaxsafe.bench.demo"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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

    def step_gains(self, actions: jax.Array) -> jax.Array:
        """(3,) metres per unit per step: dt * speed in the plane, 0 in z
        (`jaxsafe.dynamics.AffinePredictor`)."""
        step = jnp.asarray(self.dt * self.speed, actions.dtype)
        return step * jnp.asarray([1.0, 1.0, 0.0], actions.dtype)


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
