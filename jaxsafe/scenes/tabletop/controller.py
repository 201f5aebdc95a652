"""The end-effector controller: LIBERO-like 7-D normalised actions to arm joint targets.

Notation (single episode; batch with `jax.vmap`):
  a        (7,)   action in [-1, 1]: a[:3] TCP translation, a[3:6] rotation (axis-angle,
                  world frame), a[6] gripper (> 0 closes, <= 0 opens; LIBERO's sign)
  q        (7,)   arm joint angles, radians
  R        (3, 3) target orientation of the hand, world frame
  J        (6, 7) [position; rotation] Jacobian of the TCP site, from `mjx.jac`

Per control step (20 Hz, `ctrl_dt` = 0.05 s):
  * the TCP position target p* (kept in the state) moves by `translation_step` (0.01 m) per
    unit of a[:3], stays within `max_lead` (0.02 m) of the TCP and inside the workspace
    box; 0.01 m per unit per step is what the paper's code assumes
    (`jaxsafe.SingleIntegrator()`'s default dt * scale). Because p* integrates the actions,
    IK errors do not accumulate: the TCP tracks p* to about 1e-4 m;
  * the orientation target R is kept in the state and turned by `rotation_step`
    (0.05 rad) per unit of a[3:6], so zero rotation actions hold the orientation with no
    drift;
  * `ik_iterations` damped least-squares steps dq = J^T (J J^T + lambda^2 I)^{-1} e move the
    joints, with e = [p* - p; 0.5 sum_i R[:, i] x R*[:, i]] (a smooth orientation error,
    the rotation vector to first order) and q clipped to Franka's limits.
The arm is kinematic: its joints follow the IK solution exactly whatever it touches (an
industrial position-controlled arm; obstacles are pushed, the arm is never pushed back).
That makes the end-effector trajectory a function of the joint state and the actions
alone, which is what `jaxsafe.dynamics.mjx` predicts.

Free-motion accuracy: with lambda = 0.02 and the arm's singular values >= 0.3 away from
singularities, one DLS step shrinks the commanded motion by at most
lambda^2 / (sigma^2 + lambda^2) < 0.5 %, i.e. < 5e-5 m per 0.01 m step, plus the
linearisation error of a 1 cm step (curvature ~1/0.3 m: ~1e-4 * 0.5 / 0.3 ~ 2e-4 m worst
case, far less in practice). `ik_iterations` = 1 keeps the compiled program small (one
kinematics pass per control step, shared with the physics); raise it for tighter tracking.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxsafe.scenes.tabletop import panda

__all__ = ["ControllerConfig", "ArmIndex", "ik_step", "rotation_matrix", "orientation_error"]


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static settings of the end-effector controller (hashable: changing one recompiles).

    Attributes:
      ctrl_dt: control period, seconds (20 Hz).
      translation_step: TCP metres per unit of a[:3] per step.
      rotation_step: radians per unit of a[3:6] per step.
      damping: DLS lambda, dimensionless (metres / radians mixed, as is usual).
      ik_iterations: DLS iterations per control step.
      finger_step: finger travel per step while opening or closing, metres per finger.
      max_lead: how far the position target may lead the TCP, metres.
      workspace_low, workspace_high: (3,) box the TCP target is clipped to, metres.
    """

    ctrl_dt: float = 0.05
    translation_step: float = 0.01
    rotation_step: float = 0.05
    damping: float = 0.02
    ik_iterations: int = 1
    finger_step: float = 0.01
    max_lead: float = 0.02
    workspace_low: tuple[float, float, float] = (-0.40, -0.40, 0.005)
    workspace_high: tuple[float, float, float] = (0.30, 0.40, 0.60)


class ArmIndex(NamedTuple):
    """Static indices of the arm in a scene model (Python ints and tuples)."""

    qpos: tuple[int, ...]  # (7,) qpos addresses of joint1..joint7
    dof: tuple[int, ...]  # (7,) dof addresses
    finger_qpos: tuple[int, int]
    finger_dof: tuple[int, int]
    tcp_site: int
    tcp_body: int


def _skew(w: jax.Array) -> jax.Array:
    zero = jnp.zeros_like(w[0])
    return jnp.array([[zero, -w[2], w[1]], [w[2], zero, -w[0]], [-w[1], w[0], zero]])


def rotation_matrix(w: jax.Array) -> jax.Array:
    """Rodrigues: (3,) rotation vector, radians -> (3, 3). Smooth at w = 0."""
    sq = jnp.sum(w * w)
    small = sq < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, sq))
    a = jnp.where(small, 1.0 - sq / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - sq / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, sq))
    k = _skew(w)
    return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def orientation_error(current: jax.Array, target: jax.Array) -> jax.Array:
    """(3,) 0.5 sum_i current[:, i] x target[:, i]: the rotation vector to first order."""
    return 0.5 * jnp.sum(jnp.cross(current.T, target.T), axis=0)


def _kinematics(m: mjx.Model, d: mjx.Data, qpos: jax.Array) -> mjx.Data:
    d = d.replace(qpos=qpos)
    return mjx.com_pos(m, mjx.kinematics(m, d))


def ik_step(
    m: mjx.Model,
    d: mjx.Data,
    arm: ArmIndex,
    config: ControllerConfig,
    target_pos: jax.Array,
    target_rot: jax.Array,
    action: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One control step of the arm: new arm joints for the action.

    Args:
      m: the scene's MJX model.
      d: its data with kinematics and `com_pos` up to date (site poses, cdof, subtree_com).
      arm: the arm's indices. config: controller settings.
      target_pos: (3,) the current TCP position target, metres.
      target_rot: (3, 3) the current orientation target.
      action: (7,) normalised action (its gripper entry is ignored here).
    Returns:
      (q_new (7,), target_pos_new (3,), target_rot_new (3, 3)).
    """
    dtype = d.qpos.dtype
    lo = jnp.asarray([lim[0] for lim in panda.JOINT_LIMITS], dtype)
    hi = jnp.asarray([lim[1] for lim in panda.JOINT_LIMITS], dtype)
    qadr = jnp.asarray(arm.qpos)
    dadr = jnp.asarray(arm.dof)
    action = jnp.clip(action, -1.0, 1.0)

    p0 = d.site_xpos[arm.tcp_site]
    # The target integrates the actions (so IK errors do not accumulate) but stays within
    # `max_lead` of the TCP (so it cannot run away when the arm is blocked).
    target = target_pos + config.translation_step * action[:3]
    target = jnp.clip(target, p0 - config.max_lead, p0 + config.max_lead)
    target = jnp.clip(
        target,
        jnp.asarray(config.workspace_low, dtype),
        jnp.asarray(config.workspace_high, dtype),
    )
    target_rot = rotation_matrix(config.rotation_step * action[3:6]) @ target_rot

    q = d.qpos[qadr]
    dk = d
    for it in range(config.ik_iterations):
        if it > 0:
            dk = _kinematics(m, d, d.qpos.at[qadr].set(q))
        p, rot = dk.site_xpos[arm.tcp_site], dk.site_xmat[arm.tcp_site]
        jacp, jacr = mjx.jac(m, dk, p, arm.tcp_body)
        jac = jnp.concatenate([jacp[dadr].T, jacr[dadr].T], axis=0)  # (6, 7)
        err = jnp.concatenate([target - p, orientation_error(rot, target_rot)])
        gram = jac @ jac.T + config.damping**2 * jnp.eye(6, dtype=jac.dtype)
        dq = jac.T @ jnp.linalg.solve(gram, err)
        q = jnp.clip(q + dq, lo, hi)
    return q, target, target_rot
