"""Barrier values along a predicted trajectory and the discrete-time CBF constraints.

Notation (single sample; batch with `jax.vmap`):
  H              chunk length (actions), so a trajectory has H + 1 points, j = 0..H
  K              number of obstacles
  positions      (H+1, 3) predicted end-effector centres, metres (p_0 is the current one)
  B              (H+1, K) barrier values  B_jk = d(p_j, O_k) - d_safe  (paper eq. 8), metres
  residuals      (H, K)   B_j - (1 - gamma) B_{j-1}, j = 1..H (paper eq. 9); >= 0 is safe

The constraint  B_j >= (1 - gamma) B_{j-1}  is the discrete-time exponential CBF
condition; with B_0 >= 0 it implies B_j >= (1 - gamma)^j B_0 >= 0 for every j.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp

from jaxsafe import _checks, _pytree, geometry

__all__ = [
    "SafetyConfig",
    "barrier_values",
    "barrier_derivatives",
    "chain_weights",
    "cbf_residuals",
    "Mode",
    "ArmTrajectory",
    "arm_barrier_values",
    "arm_barrier_jacobian",
]

Mode = Literal["trajectory", "single_step"]
_MODES = ("trajectory", "single_step")
_DISTANCES = ("approximate", "exact")


@dataclasses.dataclass(frozen=True)
class SafetyConfig:
    """Parameters of the safety constraints (the paper's Table 3 by default).

    Attributes:
      semi_axes: (3,) semi-axes of the end-effector ellipsoid, metres, > 0.
      d_safe: () safety margin, metres, >= 0. Differentiable.
      gamma: () CBF decay rate in (0, 1]. Differentiable. gamma = 1 asks B_j >= 0 for
        every j; smaller values let the trajectory approach the boundary gradually.
      distance: "approximate" (paper eqs. 4-6, cheap) or "exact" (Newton closest point).
        Static: changing it recompiles.

    A frozen pytree: semi_axes, d_safe and gamma are array leaves, so new values never
    recompile and `jax.grad` works with respect to them. Concrete values are validated
    eagerly; traced values pass.
    """

    semi_axes: jax.Array = (0.06, 0.12, 0.11)
    d_safe: jax.Array = 0.01
    gamma: jax.Array = 0.9
    distance: str = "approximate"

    def __post_init__(self):
        for name in ("semi_axes", "d_safe", "gamma"):
            object.__setattr__(self, name, _checks.as_float_array(getattr(self, name)))
        if self.distance not in _DISTANCES:
            raise ValueError(
                f"SafetyConfig.distance must be one of {_DISTANCES}; got {self.distance!r}"
            )
        if _checks.is_concrete(self.semi_axes):
            _checks.check_shape("SafetyConfig.semi_axes", self.semi_axes, (3,))
            _checks.check_range(
                "SafetyConfig.semi_axes", self.semi_axes, low=0.0, low_inclusive=False
            )
        if _checks.is_concrete(self.d_safe):
            _checks.check_shape("SafetyConfig.d_safe", self.d_safe, ())
            _checks.check_range("SafetyConfig.d_safe", self.d_safe, low=0.0)
        if _checks.is_concrete(self.gamma):
            _checks.check_shape("SafetyConfig.gamma", self.gamma, ())
            _checks.check_range(
                "SafetyConfig.gamma", self.gamma, low=0.0, high=1.0, low_inclusive=False
            )


_pytree.register(SafetyConfig, ["semi_axes", "d_safe", "gamma"], ["distance"])


def _distance_fn(config: SafetyConfig) -> Callable[..., jax.Array]:
    if config.distance == "exact":
        return geometry.ellipsoid_sphere_distance
    return geometry.approx_ellipsoid_sphere_distance


def barrier_values(
    positions: jax.Array, obstacles: geometry.Spheres, config: SafetyConfig
) -> jax.Array:
    """Barrier values B_jk = d(p_j, O_k) - d_safe (paper eq. 8).

    Args:
      positions: (H+1, 3) end-effector centres, metres; or an `ArmTrajectory`, for which
        the result is the whole-arm barriers flattened to (H+1, (1+L+C) K): the end
        effector's K first, then each link's K, then each carried box's K (see
        `arm_barrier_values`).
      obstacles: K spheres.
      config: semi-axes, d_safe and the distance model.
    Returns:
      (H+1, K) barrier values, metres; >= 0 means at least d_safe clearance.
    """
    if isinstance(positions, ArmTrajectory):
        values = arm_barrier_values(positions, obstacles, config)
        return values.reshape(values.shape[0], -1)
    dist = _distance_fn(config)
    per_obstacle = jax.vmap(dist, in_axes=(None, None, 0, 0))  # over K
    per_point = jax.vmap(per_obstacle, in_axes=(0, None, None, None))  # over H+1
    return (
        per_point(positions, config.semi_axes, obstacles.centers, obstacles.radii) - config.d_safe
    )


def barrier_derivatives(
    positions: jax.Array, obstacles: geometry.Spheres, config: SafetyConfig
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Barrier values with their gradients and Hessians in the positions.

    Args:
      positions: (P, 3) end-effector centres, metres (any number P of points).
      obstacles: K spheres.
      config: semi-axes, d_safe and the distance model.
    Returns:
      values (P, K) metres, gradients (P, K, 3), Hessians (P, K, 3, 3) per metre. Closed
      form for the paper's approximate distance, nested forward-mode autodiff otherwise.
    """
    if config.distance != "exact":
        d, grad, hess = geometry.approx_ellipsoid_sphere_distance_derivatives(
            positions[:, None, :],
            config.semi_axes,
            obstacles.centers[None, :, :],
            obstacles.radii[None, :],
        )
        return d - config.d_safe, grad, hess

    def point(p):
        return barrier_values(p[None], obstacles, config)[0]

    return (
        jax.vmap(point)(positions),
        jax.vmap(jax.jacfwd(point))(positions),
        jax.vmap(jax.jacfwd(jax.jacfwd(point)))(positions),
    )


def arm_barrier_jacobian(
    traj: ArmTrajectory,
    tangents: ArmTrajectory,
    obstacles: geometry.Spheres,
    config: SafetyConfig,
) -> tuple[jax.Array, jax.Array]:
    """Whole-arm barrier values and their Jacobian in some n parameters (the chunk's).

    Every barrier is pointwise in the trajectory: B_j of the end effector depends on ee_j
    alone, a link's on its capsule at j (and its radius), a box's on its pose at j (and
    its half-sizes). So the barriers' derivatives in their own few inputs (forward mode,
    3 to 15 directions per barrier) chained with the trajectory's derivatives give the
    Jacobian for a fraction of forward mode through the distances in n directions (for
    the arm's 12 rows, about a quarter at n = 30).

    Args:
      traj: the trajectory (H+1 points, L capsules, C boxes or none).
      tangents: an `ArmTrajectory` of its derivatives: each leaf with a trailing axis n
        (d leaf / d parameters), e.g. `jax.jacfwd` of a predictor, flattened.
      obstacles: K spheres. config: the safety parameters.
    Returns:
      values (H+1, (1+L+C) K) metres, laid out as `barrier_values`, and their Jacobian
      (H+1, (1+L+C) K, n).
    """

    def ee_point(p):
        return barrier_values(p[None], obstacles, config)[0]

    def chain(grad, tangent):
        # sum over a barrier's input components c of dB/dc * dc/dparams, as broadcast
        # products (XLA's CPU dot for these tiny batched matrices is slower).
        return sum(grad[..., c, None] * tangent[..., c, :] for c in range(grad.shape[-1]))

    ee_val = barrier_values(traj.ee, obstacles, config)  # (H+1, K)
    ee_grad = jax.vmap(jax.jacfwd(ee_point))(traj.ee)  # (H+1, K, 3)
    rows_val = [ee_val[:, None]]
    rows_jac = [chain(ee_grad, tangents.ee[:, None])[:, None]]  # (H+1, 1, K, n)

    def with_grad(f, argnums):
        # (value, gradients) in one forward-mode pass: the value rides as jacfwd's aux.
        def twice(*args):
            value = f(*args)
            return value, value

        def both(*args):
            grads, value = jax.jacfwd(twice, argnums, has_aux=True)(*args)
            return value, grads

        return both

    capsule = with_grad(geometry.capsule_sphere_distance, (0, 1, 2))
    per_k = jax.vmap(capsule, in_axes=(None, None, None, 0, 0))
    per_l = jax.vmap(per_k, in_axes=(0, 0, 0, None, None))
    per_j = jax.vmap(per_l, in_axes=(0, 0, None, None, None))
    d, (ga, gb, gr) = per_j(traj.seg_a, traj.seg_b, traj.radii, obstacles.centers, obstacles.radii)
    rows_val.append(d - config.d_safe)  # (H+1, L, K)
    rows_jac.append(
        chain(ga, tangents.seg_a[:, :, None])
        + chain(gb, tangents.seg_b[:, :, None])
        + gr[..., None] * tangents.radii[None, :, None, :]
    )
    if traj.box_center is not None:
        box = with_grad(geometry.box_sphere_distance, (0, 1, 2))
        per_k = jax.vmap(box, in_axes=(None, None, None, 0, 0))
        per_c = jax.vmap(per_k, in_axes=(0, 0, 0, None, None))
        per_j = jax.vmap(per_c, in_axes=(0, 0, None, None, None))
        d, (gc, grot, gh) = per_j(
            traj.box_center, traj.box_rot, traj.box_half, obstacles.centers, obstacles.radii
        )
        rot_t = tangents.box_rot
        rows_val.append(d - config.d_safe)  # (H+1, C, K)
        rows_jac.append(
            chain(gc, tangents.box_center[:, :, None])
            + chain(
                grot.reshape(grot.shape[:-2] + (9,)), rot_t.reshape(rot_t.shape[:2] + (1, 9, -1))
            )
            + chain(gh, tangents.box_half[None, :, None])
        )
    values = jnp.concatenate(rows_val, axis=1)
    jac = jnp.concatenate(rows_jac, axis=1)
    return values.reshape(values.shape[0], -1), jac.reshape(jac.shape[0], -1, jac.shape[-1])


def chain_weights(gamma: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The discrete-time CBF chain (paper eq. 9) as a two-term linear recurrence.

    The constraint on transition j is  w_now B_j + w_prev B_{j-1} >= 0; eq. 9,
    B_j >= (1 - gamma) B_{j-1}, is w_now = 1, w_prev = -(1 - gamma). This is the chain's
    one definition: `residuals_from_barriers` and every solver (the dense methods through
    it, the banded interior point through these weights, in its rows, their Jacobian and
    the Newton matrix) build their constraints from it, so another linear class-K rate is
    one edit here.

    Args:
      gamma: () CBF decay rate in (0, 1].
    Returns:
      (w_prev, w_now), each with gamma's shape and dtype.
    """
    gamma = jnp.asarray(gamma)
    return gamma - 1.0, jnp.ones_like(gamma)


def residuals_from_barriers(barriers: jax.Array, gamma: jax.Array, mode: Mode) -> jax.Array:
    """The chain's residuals (eq. 9, `chain_weights`) from (H+1, K) barrier values:
    (H, K) w_now B_j + w_prev B_{j-1} for j = 1..H, or (1, K) single-step."""
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}; got {mode!r}")
    w_prev, w_now = chain_weights(gamma)
    res = w_now * barriers[1:] + w_prev * barriers[:-1]
    return res[:1] if mode == "single_step" else res


def cbf_residuals(
    actions: jax.Array,
    p0: Any,
    obstacles: geometry.Spheres,
    config: SafetyConfig,
    predictor: Callable[[jax.Array, Any], jax.Array],
    mode: Mode = "trajectory",
) -> jax.Array:
    """Residuals of the discrete-time CBF chain (paper eq. 9).

    Args:
      actions: (H, d) action chunk in the predictor's input units.
      p0: the predictor's state; (3,) end-effector position for `SingleIntegrator`.
      obstacles: K spheres.
      config: the safety parameters.
      predictor: `(actions, p0) -> (H+1, 3)` positions, metres, or an `ArmTrajectory`
        (then K below is (1+L+C) K: the end effector's, every link's and every box's).
      mode: "trajectory" for every transition j = 1..H, "single_step" for j = 1 only.
    Returns:
      (H, K) for "trajectory", (1, K) for "single_step": B_j - (1 - gamma) B_{j-1},
      metres; >= 0 means the constraint holds.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}; got {mode!r}")
    positions = predictor(actions, p0)
    return residuals_from_barriers(barrier_values(positions, obstacles, config), config.gamma, mode)


# ----------------------------------------------------------------------------- whole arm


@dataclasses.dataclass(frozen=True)
class ArmTrajectory:
    """Predicted positions of the end effector, of the arm's link capsules and of the
    boxes it carries.

    What an arm-aware predictor (`jaxsafe.dynamics.mjx.MJXPredictor(links=True)`) returns
    instead of an (H+1, 3) array; `barrier_values` and `cbf_residuals` accept it.

    Attributes:
      ee: (H+1, 3) end-effector (TCP) positions, metres.
      seg_a, seg_b: (H+1, L, 3) end points of L link capsules, metres (a sphere has a = b).
      radii: (L,) capsule radii, metres.
      box_center: (H+1, C, 3) centres of C carried boxes (a held object's collision box),
        metres, or None (no boxes).
      box_rot: (H+1, C, 3, 3) their rotations (columns: the box axes in the world frame).
      box_half: (C, 3) their half-sizes, metres (zeros: a point, for nothing held).
    """

    ee: jax.Array
    seg_a: jax.Array
    seg_b: jax.Array
    radii: jax.Array
    box_center: jax.Array | None = None
    box_rot: jax.Array | None = None
    box_half: jax.Array | None = None


jax.tree_util.register_dataclass(
    ArmTrajectory,
    data_fields=["ee", "seg_a", "seg_b", "radii", "box_center", "box_rot", "box_half"],
    meta_fields=[],
)


def arm_barrier_values(
    traj: ArmTrajectory, obstacles: geometry.Spheres, config: SafetyConfig
) -> jax.Array:
    """Whole-arm barrier values, metres: (H+1, 1 + L + C, K).

    Row 0 along the second axis is the end-effector ellipsoid (as `barrier_values`), rows
    1..L the link capsules: B = capsule-to-sphere signed distance - d_safe, then the C
    carried boxes: B = box-to-sphere signed distance - d_safe (exact for the box).
    """
    ee = barrier_values(traj.ee, obstacles, config)  # (H+1, K)
    per_obstacle = jax.vmap(
        geometry.capsule_sphere_distance, in_axes=(None, None, None, 0, 0)
    )  # over K
    per_link = jax.vmap(per_obstacle, in_axes=(0, 0, 0, None, None))  # over L
    per_point = jax.vmap(per_link, in_axes=(0, 0, None, None, None))  # over H+1
    links = (
        per_point(traj.seg_a, traj.seg_b, traj.radii, obstacles.centers, obstacles.radii)
        - config.d_safe
    )
    rows = [ee[:, None, :], links]
    if traj.box_center is not None:
        box_obstacle = jax.vmap(
            geometry.box_sphere_distance, in_axes=(None, None, None, 0, 0)
        )  # over K
        box_each = jax.vmap(box_obstacle, in_axes=(0, 0, 0, None, None))  # over C
        box_point = jax.vmap(box_each, in_axes=(0, 0, None, None, None))  # over H+1
        boxes = box_point(
            traj.box_center, traj.box_rot, traj.box_half, obstacles.centers, obstacles.radii
        )
        rows.append(boxes - config.d_safe)
    return jnp.concatenate(rows, axis=1)
