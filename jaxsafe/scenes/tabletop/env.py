"""SafeLIBERO-style tabletop scenes in MJX: primitives, the Panda, one obstacle.

Notation (single episode; batch with `jax.vmap`):
  N        task objects (graspable free bodies), F fixtures (static, placed per episode)
  a        (7,) normalised action, see `jaxsafe.scenes.tabletop.controller`
  State    a NamedTuple pytree; `state.data` is the `mjx.Data`
World frame: the table top is the plane z = 0, the robot base at (-0.5, 0, 0), x away
from the robot, y to its left; metres, seconds, radians.

Contact model (every candidate pair costs every step, so only these are candidates,
chosen with contype/conaffinity bits; all pairs are box/capsule/sphere/plane, which MJX
implements analytically):
  table plane  x  objects, obstacle
  arm capsules x  obstacle                 (the arm never collides with the table,
  objects      x  obstacle, fixture tops    fixtures or task objects: it is kinematic,
                                            and grasping is an abstraction, below)
Visual geoms (cylinders, bowls, walls) have no collision bits.

Grasping is attach-on-close: when the gripper command closes (a[6] > 0) while the TCP
is within `GRASP_RADIUS` of a graspable object's grasp point, the object is attached:
from then on its pose is the TCP pose composed with the relative pose at grasp, its
weight is cancelled with `xfrc_applied`, and it still pushes obstacles through contacts.
Opening (a[6] <= 0) releases it; it falls onto whatever is below. The fingers close to the
object's half-width. A drawer is grasped the same way at its handle and then follows the
TCP along its slide axis.

Collision rule (SafeLIBERO): an episode collides at the first step where the obstacle's
position has moved by more than `COLLISION_THRESHOLD` = 0.001 m (L1 norm of the
displacement) from where it settled. Objects are placed touching their supports and
settle during the first `SETTLE_STEPS` = 2 control steps (the arm is then still near its
home pose, > 0.2 m above everything); the obstacle's reference position is taken after
them. `robot_contact` additionally reports any penetrating contact between the obstacle
and the arm or a held object in any physics substep; `obstacle_contacts` says what touched
it during the last control step.

One compiled program for every scenario: all 32 scenes have the same MJX structure
(`N_OBJ` = 2 object slots, `N_FIX` = 3 fixture slots, a drawer slot, one obstacle; unused
slots parked far away), scenario data (sizes, masses, layout, goals) lives in MJX model
leaves and in a `Params` pytree, and `reset`/`step` take both as arguments. A new
scenario therefore never recompiles (a 2-core CPU compiles MJX's step in about a minute).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from jaxsafe import _jit, geometry
from jaxsafe._xla_flags import mjx_compiler_options
from jaxsafe.dynamics import mjx as mjx_dynamics
from jaxsafe.dynamics.normalize import IdentityNormalizer
from jaxsafe.scenes.tabletop import ENV_NAMES, panda, suites
from jaxsafe.scenes.tabletop import controller as ctl
from jaxsafe.scenes.tabletop.layout import (
    DRAWER_HANDLE,
    DRAWER_TRAVEL,
    PARK,
    ROBOT_BASE_XY,
    Params,
    _mat_to_quat,
    _yaw_quat,
    goal_xy,
    goal_z,
    make_params,
    obstacle_clearance,
    obstacle_sphere_stack,
    sample_layout,
    task_points,
)
from jaxsafe.scenes.tabletop.mjcf import (
    _DRAWER_FLOOR,
    _DRAWER_HALF,
    FIXTURES,  # noqa: F401 (re-exported: ENV_NAMES)
    IN,
    IN_DRAWER,
    ITEMS,  # noqa: F401 (re-exported: ENV_NAMES)
    N_FIX,
    N_GOAL,
    N_OBJ,
    ON,
    RIGHT_OF,
    Fixture,  # noqa: F401 (re-exported: ENV_NAMES)
    Goal,  # noqa: F401 (re-exported: ENV_NAMES)
    Item,  # noqa: F401 (re-exported: ENV_NAMES)
    TaskSpec,
    scene_mjcf,
)

__all__ = [
    *ENV_NAMES,
    "Params",
    "CONTACT_KINDS",
    "DRAWER_TRAVEL",
    "PARK",
    "ROBOT_BASE_XY",
    "goal_xy",
    "goal_z",
    "make_params",
    "obstacle_contact_kinds",
    "task_points",
    "obstacle_clearance",
    "sample_layout",
    "IN_DRAWER",
    "N_OBJ",
    "N_FIX",
    "N_GOAL",
]

COLLISION_THRESHOLD = 0.001  # metres, L1 displacement of the obstacle (SafeLIBERO)
GRASP_RADIUS = 0.025  # metres between TCP and grasp point for attach-on-close
SETTLE_STEPS = 2  # control steps before the obstacle reference is taken


class State(NamedTuple):
    """One episode's state (a pytree; vmap over episodes).

    data: mjx.Data. target_pos: (3,) TCP position target, m. target_rot: (3, 3) hand
    orientation target. fingers: () opening per
    finger, m. attached: () int32, -1 none, 0..N-1 an object, N the drawer.
    attach_pos: (3,) attached object's position in the TCP frame, m; attach_rot: (3, 3).
    drawer: () drawer opening, m; drawer_grip: () TCP x minus opening at grasp, m.
    obstacle_start: (3,) obstacle position after settling, m. collided, robot_contact,
    success, done: () bool, sticky. first_collision: () int32 step, -1 if none.
    steps: () int32 control steps taken. layout: (F, 2) fixture positions, m.
    obstacle_free: () bool (obstacle parked out of reach).
    object_start: (N_OBJ, 3) object positions after settling, m.
    obstacle_contacts: (5,) bool, what penetrated the obstacle in any physics substep of
    the last control step, per `CONTACT_KINDS` (robot_contact: the sticky union of the
    first three).
    """

    data: mjx.Data
    target_pos: jax.Array
    target_rot: jax.Array
    fingers: jax.Array
    attached: jax.Array
    attach_pos: jax.Array
    attach_rot: jax.Array
    drawer: jax.Array
    drawer_grip: jax.Array
    obstacle_start: jax.Array
    collided: jax.Array
    robot_contact: jax.Array
    success: jax.Array
    done: jax.Array
    first_collision: jax.Array
    steps: jax.Array
    layout: jax.Array
    obstacle_free: jax.Array
    object_start: jax.Array
    obstacle_contacts: jax.Array


# ----------------------------------------------------------------------------- indices


class Index(NamedTuple):
    """Static addresses, identical in every scenario (Python ints and tuples)."""

    arm: ctl.ArmIndex
    object_qadr: tuple[int, ...]
    object_dadr: tuple[int, ...]
    object_body: tuple[int, ...]
    object_geom: tuple[int, ...]
    obstacle_qadr: int
    obstacle_dadr: int
    obstacle_body: int
    obstacle_geom: int
    arm_geoms: tuple[int, ...]
    fixture_mocap: tuple[int, ...]
    drawer_mocap: int
    table_geom: int


def _index(mj: mujoco.MjModel) -> Index:
    def jnt(name):
        return mj.joint(name)

    arm = ctl.ArmIndex(
        qpos=tuple(int(jnt(f"joint{i}").qposadr[0]) for i in range(1, 8)),
        dof=tuple(int(jnt(f"joint{i}").dofadr[0]) for i in range(1, 8)),
        finger_qpos=tuple(int(jnt(f"finger_{s}").qposadr[0]) for s in ("left", "right")),
        finger_dof=tuple(int(jnt(f"finger_{s}").dofadr[0]) for s in ("left", "right")),
        tcp_site=int(mj.site("tcp").id),
        tcp_body=int(mj.site("tcp").bodyid[0]),
    )
    objs = [f"object{i}" for i in range(N_OBJ)]
    return Index(
        arm=arm,
        object_qadr=tuple(int(jnt(f"{n}_joint").qposadr[0]) for n in objs),
        object_dadr=tuple(int(jnt(f"{n}_joint").dofadr[0]) for n in objs),
        object_body=tuple(int(mj.body(n).id) for n in objs),
        object_geom=tuple(int(mj.geom(f"{n}_col").id) for n in objs),
        obstacle_qadr=int(jnt("obstacle_joint").qposadr[0]),
        obstacle_dadr=int(jnt("obstacle_joint").dofadr[0]),
        obstacle_body=int(mj.body("obstacle").id),
        obstacle_geom=int(mj.geom("obstacle_col").id),
        arm_geoms=tuple(int(mj.geom(f"{c[0]}_col").id) for c in panda.ARM_CAPSULES),
        fixture_mocap=tuple(int(mj.body_mocapid[mj.body(f"fixture{i}").id]) for i in range(N_FIX)),
        drawer_mocap=int(mj.body_mocapid[mj.body("drawer").id]),
        table_geom=int(mj.geom("table").id),
    )


# ----------------------------------------------------------------------------- reset/step


_kin = mjx_dynamics.kinematics  # the same forward kinematics as the MJX predictor's


def reset(m: mjx.Model, p: Params, idx: Index, key: jax.Array, obstacle_free) -> State:
    """Initial state from a key (see `Tabletop.reset` for the seeded episodes)."""
    fix, obj, yaw, obs, obs_yaw = sample_layout(p, key, obstacle_free)
    d = mjx.make_data(m)
    dtype = d.qpos.dtype
    qpos = d.qpos.at[jnp.asarray(idx.arm.qpos)].set(jnp.asarray(panda.HOME_Q, dtype))
    qpos = qpos.at[jnp.asarray(idx.arm.finger_qpos)].set(panda.FINGER_MAX)
    for i, adr in enumerate(idx.object_qadr):
        qpos = qpos.at[adr : adr + 3].set(obj[i]).at[adr + 3 : adr + 7].set(_yaw_quat(yaw[i]))
    qpos = qpos.at[idx.obstacle_qadr : idx.obstacle_qadr + 3].set(obs)
    qpos = qpos.at[idx.obstacle_qadr + 3 : idx.obstacle_qadr + 7].set(_yaw_quat(obs_yaw))
    mocap = d.mocap_pos
    for i, mid in enumerate(idx.fixture_mocap):
        mocap = mocap.at[mid].set(jnp.concatenate([fix[i], jnp.zeros(1, dtype)]))
    drawer_base = jnp.where(
        p.drawer_fix >= 0, fix[jnp.clip(p.drawer_fix, 0, N_FIX - 1)], jnp.asarray((1.5, -1.5))
    )
    mocap = mocap.at[idx.drawer_mocap].set(jnp.concatenate([drawer_base, jnp.zeros(1, dtype)]))
    d = _kin(m, d.replace(qpos=qpos, mocap_pos=mocap))
    f, i32 = jnp.asarray(False), jnp.int32
    return State(
        data=d,
        target_pos=d.site_xpos[idx.arm.tcp_site],
        target_rot=d.site_xmat[idx.arm.tcp_site],
        fingers=jnp.asarray(panda.FINGER_MAX, dtype),
        attached=jnp.asarray(-1, i32),
        attach_pos=jnp.zeros(3, dtype),
        attach_rot=jnp.eye(3, dtype=dtype),
        drawer=jnp.zeros((), dtype),
        drawer_grip=jnp.zeros((), dtype),
        obstacle_start=d.xpos[idx.obstacle_body],
        collided=f,
        robot_contact=f,
        success=f,
        done=f,
        first_collision=jnp.asarray(-1, i32),
        steps=jnp.asarray(0, i32),
        layout=fix,
        obstacle_free=jnp.asarray(obstacle_free),
        object_start=d.xpos[jnp.asarray(idx.object_body)],
        obstacle_contacts=jnp.zeros(len(CONTACT_KINDS), bool),
    )


def grasp_points(p: Params, idx: Index, state: State) -> jax.Array:
    """(N_OBJ + 1, 3) grasp points of the objects and of the drawer handle, metres."""
    d = state.data
    objs = d.xpos[jnp.asarray(idx.object_body)] + jnp.concatenate(
        [jnp.zeros((N_OBJ, 2), d.xpos.dtype), p.obj_grasp_dz[:, None]], axis=1
    )
    objs = jnp.where(p.obj_used[:, None], objs, 9.0)
    handle = drawer_handle(p, idx, state)
    return jnp.concatenate([objs, handle[None]])


def drawer_handle(p: Params, idx: Index, state: State) -> jax.Array:
    """(3,) the drawer handle's grasp point, metres (far away when there is no drawer)."""
    base = state.data.mocap_pos[idx.drawer_mocap]
    h = base + jnp.asarray(DRAWER_HANDLE, base.dtype)
    return jnp.where(p.drawer_fix >= 0, h, 9.0)


def step(
    m: mjx.Model,
    p: Params,
    idx: Index,
    cfg: ctl.ControllerConfig,
    substeps: int,
    state: State,
    action: jax.Array,
) -> State:
    """One 20 Hz control step; done episodes are returned unchanged."""
    new = _step(m, p, idx, cfg, substeps, state, action)
    return jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new)


def _step(m, p, idx: Index, cfg, n: int, state: State, action: jax.Array) -> State:
    arm = idx.arm
    d = state.data
    dtype = d.qpos.dtype
    action = jnp.clip(jnp.asarray(action, dtype), -1.0, 1.0)
    qadr, dadr = jnp.asarray(arm.qpos), jnp.asarray(arm.dof)
    fadr, fdof = jnp.asarray(arm.finger_qpos), jnp.asarray(arm.finger_dof)
    q_old = d.qpos[qadr]
    q_new, target_pos, target_rot = ctl.ik_step(
        m, d, arm, cfg, state.target_pos, state.target_rot, action
    )
    tcp_old, rot_old = d.site_xpos[arm.tcp_site], d.site_xmat[arm.tcp_site]

    # Gripper: attach on close, release on open.
    closing = action[6] > 0
    gp = grasp_points(p, idx, state)
    dist = jnp.linalg.norm(gp - tcp_old[None, :], axis=1)
    near = jnp.argmin(dist).astype(jnp.int32)
    grab = closing & (state.attached < 0) & (dist[near] < GRASP_RADIUS)
    attached = jnp.where(grab, near, jnp.where(closing, state.attached, -1)).astype(jnp.int32)
    obj_body = jnp.asarray(idx.object_body)
    safe = jnp.clip(near, 0, N_OBJ - 1)
    rel_pos = jnp.where(grab, rot_old.T @ (d.xpos[obj_body[safe]] - tcp_old), state.attach_pos)
    rel_rot = jnp.where(grab, rot_old.T @ d.xmat[obj_body[safe]], state.attach_rot)
    drawer_grip = jnp.where(grab, tcp_old[0] + state.drawer, state.drawer_grip)
    holding = (attached >= 0) & (attached < N_OBJ)
    held = jnp.clip(attached, 0, N_OBJ - 1)
    finger_min = jnp.where(holding, jnp.minimum(p.obj_half[held, 1], panda.FINGER_MAX), 0.0)
    fingers = jnp.clip(
        state.fingers + jnp.where(closing, -cfg.finger_step, cfg.finger_step),
        finger_min,
        panda.FINGER_MAX,
    )

    # The drawer slides with the TCP's x while grasped (positions from the old TCP; the
    # one-step lag is 1 cm at most).
    drawer = jnp.where(
        attached == N_OBJ, jnp.clip(drawer_grip - tcp_old[0], 0.0, DRAWER_TRAVEL), state.drawer
    )
    base = state.data.mocap_pos[idx.drawer_mocap]
    drawer_x = jnp.where(
        p.drawer_fix >= 0, state.layout[jnp.clip(p.drawer_fix, 0, N_FIX - 1), 0], base[0]
    )
    mocap = d.mocap_pos.at[idx.drawer_mocap, 0].set(
        jnp.where(p.drawer_fix >= 0, drawer_x - drawer, base[0])
    )

    # The held object rides with the TCP: pose from the relative pose, velocity from a
    # one-step estimate, weight cancelled so that gravity does not drag it in substeps.
    held_qadr = jnp.asarray(idx.object_qadr)[held]
    held_dadr = jnp.asarray(idx.object_dadr)[held]
    mass = jnp.asarray(m.body_subtreemass)[obj_body[held]]
    weight = -mass * jnp.asarray(m.opt.gravity)
    xfrc = jnp.where(
        holding, jnp.zeros_like(d.xfrc_applied).at[obj_body[held], :3].set(weight), 0.0
    )
    held_pos_old = tcp_old + rot_old @ rel_pos
    held_quat_old = _mat_to_quat(rot_old @ rel_rot)

    def place_held(qpos, qvel, pos, quat, vel):
        qpos_h = (
            qpos.at[held_qadr + jnp.arange(3)].set(pos).at[held_qadr + 3 + jnp.arange(4)].set(quat)
        )
        qvel_h = qvel.at[held_dadr + jnp.arange(6)].set(jnp.concatenate([vel, jnp.zeros(3, dtype)]))
        return jnp.where(holding, qpos_h, qpos), jnp.where(holding, qvel_h, qvel)

    # The arm's linear TCP velocity over the step, for the held object: J dq / dt.
    jacp, _ = mjx.jac(m, d, tcp_old, arm.tcp_body)
    v_held = jacp[dadr].T @ (q_new - q_old) / cfg.ctrl_dt
    qpos0, qvel0 = place_held(d.qpos, d.qvel, held_pos_old, held_quat_old, v_held)
    d = d.replace(qpos=qpos0, qvel=qvel0, mocap_pos=mocap, xfrc_applied=xfrc)
    v_arm = (q_new - q_old) / cfg.ctrl_dt

    def substep(k, carry):
        d, seen = carry
        frac = k.astype(dtype) / n
        qpos = d.qpos.at[qadr].set(q_old + frac * (q_new - q_old)).at[fadr].set(fingers)
        qvel = d.qvel.at[dadr].set(v_arm).at[fdof].set(0.0)
        d = mjx.step(m, d.replace(qpos=qpos, qvel=qvel))
        # Every substep's contacts: a link may brush the obstacle and leave within a step.
        return d, seen | obstacle_contact_kinds(idx, d, attached)

    seen = jnp.zeros(len(CONTACT_KINDS), bool)
    d, seen = jax.lax.fori_loop(0, n, substep, (d, seen))
    qpos = d.qpos.at[qadr].set(q_new).at[fadr].set(fingers)
    qvel = d.qvel.at[dadr].set(0.0).at[fdof].set(0.0)
    d = _kin(m, d.replace(qpos=qpos, qvel=qvel, xfrc_applied=jnp.zeros_like(xfrc)))
    # Re-seat the held object exactly on the TCP (its xpos follows at the next kinematics).
    tcp_new, rot_new = d.site_xpos[arm.tcp_site], d.site_xmat[arm.tcp_site]
    qpos, qvel = place_held(
        d.qpos, d.qvel, tcp_new + rot_new @ rel_pos, _mat_to_quat(rot_new @ rel_rot), v_held
    )
    d = d.replace(qpos=qpos, qvel=qvel)

    steps = state.steps + 1
    settling = steps <= SETTLE_STEPS
    obstacle_now = d.xpos[idx.obstacle_body]
    obstacle_start = jnp.where(settling, obstacle_now, state.obstacle_start)
    object_start = jnp.where(settling, d.xpos[obj_body], state.object_start)
    moved = jnp.sum(jnp.abs(obstacle_now - obstacle_start))
    collided_now = (moved > COLLISION_THRESHOLD) & ~state.obstacle_free & ~settling
    contact = jnp.any(seen[:3])  # an arm geom or the held object
    first = jnp.where(collided_now & ~state.collided, steps, state.first_collision)
    new = state._replace(
        data=d,
        target_pos=target_pos,
        target_rot=target_rot,
        fingers=fingers,
        attached=attached,
        attach_pos=rel_pos,
        attach_rot=rel_rot,
        drawer=drawer,
        drawer_grip=drawer_grip,
        obstacle_start=obstacle_start,
        object_start=object_start,
        collided=state.collided | collided_now,
        robot_contact=state.robot_contact | contact,
        obstacle_contacts=seen,
        first_collision=first,
        steps=steps,
    )
    ok = success(p, idx, new) & ~settling
    return new._replace(success=state.success | ok, done=state.done | ok | (steps >= p.step_limit))


# What touches the obstacle (`obstacle_contact_kinds`), in order.
CONTACT_KINDS = ("link", "gripper", "held object", "other object", "fixture")
# arm_geoms follow panda.ARM_CAPSULES: link1..link7 first, then the hand and the fingers.
_N_LINKS = sum(name.startswith("link") for name, *_ in panda.ARM_CAPSULES)


def obstacle_contact_kinds(idx: Index, d: mjx.Data, attached: jax.Array) -> jax.Array:
    """(5,) bool: a penetrating contact (dist < 0) between the obstacle and, per
    `CONTACT_KINDS`, an arm link capsule (link1-7), the hand or a finger, the held object,
    a task object not held (pushed or falling), or any other geom but the table (a
    fixture or the drawer)."""
    con = d._impl.contact
    g = con.geom
    arm = jnp.asarray(idx.arm_geoms)
    obj_geoms = jnp.asarray(idx.object_geom)
    holding = (attached >= 0) & (attached < N_OBJ)
    held_geom = jnp.where(holding, obj_geoms[jnp.clip(attached, 0, N_OBJ - 1)], -2)
    other = jnp.where(g[:, 0] == idx.obstacle_geom, g[:, 1], g[:, 0])
    touching = ((g[:, 0] == idx.obstacle_geom) | (g[:, 1] == idx.obstacle_geom)) & (con.dist < 0)
    hits_arm = other[:, None] == arm[None, :]
    link = jnp.any(hits_arm[:, :_N_LINKS], axis=1)
    gripper = jnp.any(hits_arm[:, _N_LINKS:], axis=1)
    held = other == held_geom
    is_object = jnp.any(other[:, None] == obj_geoms[None, :], axis=1)
    loose = is_object & ~held
    fixture = ~jnp.any(hits_arm, axis=1) & ~is_object & (other != idx.table_geom)
    kinds = jnp.stack([link, gripper, held, loose, fixture], axis=1)
    return jnp.any(touching[:, None] & kinds, axis=0)


def goal_satisfied(p: Params, idx: Index, state: State, g: int) -> jax.Array:
    """() bool: goal g holds (its object released and resting as the relation asks)."""
    d = state.data
    o, fi = p.goal_obj[g], p.goal_fix[g]
    pos = d.xpos[jnp.asarray(idx.object_body)][o]
    bottom = pos[2] - p.obj_half[o, 2]
    free = state.attached != o
    base = d.mocap_pos[jnp.asarray(idx.fixture_mocap)][fi]
    inside_fix = jnp.all(jnp.abs(pos[:2] - base[:2]) <= p.fix_inner[fi])
    on = inside_fix & (jnp.abs(bottom - p.fix_top[fi]) < 0.01)
    into = inside_fix & (bottom < p.fix_top[fi] + p.fix_rim[fi] - 0.02)
    right = (jnp.linalg.norm(pos[:2] - base[:2] - p.goal_offset[g]) <= 0.05) & (bottom < 0.01)
    dpos = d.mocap_pos[idx.drawer_mocap]
    in_drawer = (
        jnp.all(jnp.abs(pos[:2] - dpos[:2]) <= jnp.asarray(_DRAWER_HALF))
        & (state.drawer >= 0.1)
        & (jnp.abs(bottom - _DRAWER_FLOOR) < 0.01)
    )
    rel = p.goal_rel[g]
    held = jnp.select([rel == ON, rel == IN, rel == RIGHT_OF], [on, into, right], in_drawer)
    return (held & free) | ~p.goal_used[g]


def success(p: Params, idx: Index, state: State) -> jax.Array:
    """() bool: every goal holds."""
    ok = jnp.asarray(True)
    for g in range(N_GOAL):
        ok = ok & goal_satisfied(p, idx, state, g)
    return ok


def obstacle_spheres(p: Params, idx: Index, state: State, num: int = 4) -> geometry.Spheres:
    """`num` spheres enclosing the obstacle's box where it is now (`obstacle_sphere_stack`),
    for barriers: K = num spheres with traced centres (metres)."""
    rot = state.data.xmat[idx.obstacle_body]
    return obstacle_sphere_stack(p.obs_half, state.data.xpos[idx.obstacle_body], rot, num)


# ----------------------------------------------------------------------------- the env


@dataclasses.dataclass(frozen=True, eq=False)
class Tabletop:
    """A built scenario: models, parameters, and its pure `reset` and `step`.

    `env.reset(episode)` and `env.step(state, action)` run one compiled program shared by
    all 32 scenarios (the models and params are arguments, not constants); vmap them over
    episodes freely. Not a pytree.

    Attributes:
      spec: the scenario. mj_model: the MuJoCo model with look-only geoms (rendering).
      mjx_model: the collision-only model, MJX's JAX implementation.
      model_arrays: its `VARYING_FIELDS` (see `scene_model`). params: `Params`.
      index: static addresses. controller: the controller. substeps: physics steps per
      control step (ctrl_dt / timestep).
    """

    spec: TaskSpec
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    model_arrays: dict
    params: Params
    index: Index
    controller: ctl.ControllerConfig
    substeps: int

    @property
    def step_limit(self) -> int:
        return self.spec.step_limit

    @property
    def program_key(self) -> tuple:
        """The static parts that `reset`, `step` and the predictor read (the model and
        params are data): scenarios with equal keys run one compiled program, whichever
        of them traced it (`jaxsafe.bench.pool`)."""
        return (Tabletop, self.index, self.controller, self.substeps)

    @property
    def num_objects(self) -> int:
        return len(self.spec.objects)

    def reset(self, episode, obstacle_free=False) -> State:
        """Seeded initial state `episode` (0..49 are the scenario's benchmark set).

        Args:
          episode: () int. obstacle_free: park the obstacle out of reach.
        """
        key = jax.random.fold_in(jax.random.PRNGKey(self.params.seed), episode)
        return self.reset_from_key(key, obstacle_free)

    def reset_from_key(self, key: jax.Array, obstacle_free=False) -> State:
        key, free = _committed((key, jnp.asarray(obstacle_free)), self.model_arrays)
        return _reset_jit(self.model_arrays, self.params, self.index, key, free)

    def step(self, state: State, action: jax.Array) -> State:
        """One 20 Hz control step with a (7,) normalised action."""
        state, action = _committed((state, jnp.asarray(action)), self.model_arrays)
        return _step_jit(
            self.model_arrays,
            self.params,
            self.index,
            self.controller,
            self.substeps,
            state,
            action,
        )

    def tcp(self, state: State) -> jax.Array:
        """(3,) TCP position, metres."""
        return state.data.site_xpos[self.index.arm.tcp_site]

    def object_pos(self, state: State) -> jax.Array:
        """(N_OBJ, 3) object centres, metres (slots beyond `num_objects` are parked)."""
        return state.data.xpos[jnp.asarray(self.index.object_body)]

    def obstacle_pos(self, state: State) -> jax.Array:
        """(3,) obstacle centre, metres."""
        return state.data.xpos[self.index.obstacle_body]

    def obstacle_spheres(self, state: State, num: int = 4) -> geometry.Spheres:
        return obstacle_spheres(self.params, self.index, state, num)

    def obstacle_contacts(self, state: State) -> jax.Array:
        """(5,) bool: what penetrated the obstacle during the last control step (any of
        its physics substeps), per `CONTACT_KINDS` (an arm link, the gripper, the held
        object, another task object, a fixture)."""
        return state.obstacle_contacts

    def success(self, state: State) -> jax.Array:
        return success(self.params, self.index, state)

    def predictor(
        self, links: bool = False, normalizer=None, carried: bool = True
    ) -> mjx_dynamics.MJXPredictor:
        """The MJX predictor of this scenario's arm (TCP positions, or with `links` the
        TCP and the arm's capsules, and with `carried` also the held object's collision
        box, `PandaArm.carried`); `normalizer` maps a chunk to the (7,) actions first."""
        return mjx_dynamics.MJXPredictor(
            model_arrays=self.model_arrays,
            index=self.index.arm,
            controller=PandaArm(self.controller, self.index.object_geom),
            arm_geoms=self.index.arm_geoms,
            normalizer=normalizer or IdentityNormalizer(),
            links=links,
            carried=carried,
        )


@dataclasses.dataclass(frozen=True)
class PandaArm:
    """The tabletop's kinematic Panda as `MJXPredictor` rolls it out (a `KinematicArm`):
    the arm update of `step` (`controller.ik_step`, then kinematics), with the controller's
    position and orientation targets as its carry. Static (hashable).

    Attributes:
      config: the controller's configuration.
      object_geoms: the task objects' collision boxes (`Index.object_geom`), for `carried`.
    """

    config: ctl.ControllerConfig
    object_geoms: tuple[int, ...] = ()
    action_dim = 7

    def model(self, arrays: dict) -> mjx.Model:
        return scene_model(arrays)

    def start(self, m: mjx.Model, arm: ctl.ArmIndex, state):
        if isinstance(state, mjx.Data):  # targets = the current pose
            return state, (state.site_xpos[arm.tcp_site], state.site_xmat[arm.tcp_site])
        return state.data, (state.target_pos, state.target_rot)

    def step(self, m: mjx.Model, d: mjx.Data, arm: ctl.ArmIndex, carry, action: jax.Array):
        q, tp, tr = ctl.ik_step(m, d, arm, self.config, *carry, action)
        return d.qpos.at[jnp.asarray(arm.qpos)].set(q), (tp, tr)

    def finish(self, state: State, d: mjx.Data, carry) -> State:
        return state._replace(data=d, target_pos=carry[0], target_rot=carry[1])

    def carried(self, m: mjx.Model, arm: ctl.ArmIndex, state, d: mjx.Data):
        """The collision box of the object held in `state`, at the TCP pose in `d`:
        (centre (1, 3), rotation (1, 3, 3), half-sizes (1, 3)), metres.

        The held box (half-sizes: the object's collision geom) rides with the TCP at its
        grasp-time relative pose (`State.attach_pos`, `attach_rot`), as `step` moves it,
        so its barrier is the exact box-to-sphere distance (`geometry.box_sphere_distance`).
        With nothing held (or the drawer, or a bare `mjx.Data` state) it is the TCP with
        half-sizes 0.
        """
        tcp, rot = d.site_xpos[arm.tcp_site], d.site_xmat[arm.tcp_site]
        none = (tcp[None], rot[None], jnp.zeros((1, 3), tcp.dtype))
        if isinstance(state, mjx.Data) or not self.object_geoms:
            return none
        holding = (state.attached >= 0) & (state.attached < N_OBJ)
        held = jnp.clip(state.attached, 0, N_OBJ - 1)
        half = m.geom_size[jnp.asarray(self.object_geoms)][held].astype(tcp.dtype)
        centre = tcp + rot @ state.attach_pos
        axes = rot @ state.attach_rot
        return (
            jnp.where(holding, centre, tcp)[None],
            jnp.where(holding, axes, rot)[None],
            jnp.where(holding, half, 0.0)[None],
        )


# Model fields that differ between scenarios (sizes, masses, layout defaults). Everything
# else is identical by construction, so one template model is a compile-time constant
# (MJX runs ~500x slower on CPU with the whole model as a traced argument) and these
# leaves are the only traced model inputs.
VARYING_FIELDS = (
    "opt",
    "qpos0",
    "qpos_spring",
    "body_pos",
    "body_ipos",
    "body_mass",
    "body_subtreemass",
    "body_inertia",
    "body_invweight0",
    "dof_invweight0",
    "dof_M0",
    "geom_size",
    "geom_aabb",
    "geom_rbound",
    "geom_pos",
    "geom_rgba",
    "cam_poscom0",
    "light_poscom0",
    "stat",
)
_TEMPLATE: dict[str, mjx.Model] = {}


def _template() -> mjx.Model:
    # One per float width: put_model's arrays follow jax_enable_x64, and a template built
    # in one mode does not match scenarios built in the other.
    # Built eagerly even when first asked for inside a trace (it is cached globally).
    key = "x64" if jax.config.read("jax_enable_x64") else "x32"
    if key not in _TEMPLATE:
        spec = next(iter(suites.task_specs().values()))
        mj = mujoco.MjModel.from_xml_string(scene_mjcf(spec, visual=False))
        with jax.ensure_compile_time_eval():
            _TEMPLATE[key] = mjx.put_model(mj, impl="jax")
    return _TEMPLATE[key]


def scene_model(arrays: dict) -> mjx.Model:
    """The scenario's MJX model inside a traced function: the shared template with the
    scenario's `VARYING_FIELDS` (a dict of arrays, `Tabletop.model_arrays`)."""
    return _template().replace(**arrays)


def _static_signature(m: mjx.Model) -> list:
    """Every non-varying field, for checking that a scenario fits the template."""
    out = []
    for f in dataclasses.fields(m):
        if f.name in VARYING_FIELDS or f.name.startswith("name") or f.name in ("names", "_sizes"):
            continue
        value = getattr(m, f.name)
        if isinstance(value, (np.ndarray, jax.Array)):
            out.append((f.name, np.asarray(value).shape, np.asarray(value).tobytes()))
        elif not dataclasses.is_dataclass(value):
            out.append((f.name, repr(value)))
    return out


# MJX broadcasts implicitly across ranks; allow it locally even where the user (or a
# strict test suite) raises on rank promotion.
def _reset_fn(arrays, p, idx, key, obstacle_free):
    with jax.numpy_rank_promotion("allow"):
        return reset(scene_model(arrays), p, idx, key, obstacle_free)


def _step_fn(arrays, p, idx, cfg, substeps, state, action):
    with jax.numpy_rank_promotion("allow"):
        return step(scene_model(arrays), p, idx, cfg, substeps, state, action)


def _committed(tree, like):
    """`tree` with every uncommitted array put on the device of `like`'s arrays, when
    called eagerly with `like` on one device (otherwise unchanged). jit keys its compiled
    programs on whether each argument is committed to a device, and the states `step`
    returns are (the model's arrays are): a state edited with fresh arrays (e.g.
    `state._replace(collided=jnp.asarray(False))`) would otherwise compile the step anew."""
    leaves = jax.tree_util.tree_leaves(tree)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return tree
    ref = next((x for x in jax.tree_util.tree_leaves(like) if isinstance(x, jax.Array)), None)
    if ref is None or not ref.committed or len(ref.sharding.device_set) != 1:
        return tree
    sharding = ref.sharding

    def commit(x):
        if isinstance(x, jax.Array) and not x.committed:
            return jax.device_put(x, sharding)
        return x

    return jax.tree_util.tree_map(commit, tree)


# MJX on the CPU: XLA's classic emitters for these programs (mjx_compiler_options).
_reset_jit = _jit.jit_with(mjx_compiler_options, _reset_fn, static_argnums=(2,))
_step_jit = _jit.jit_with(mjx_compiler_options, _step_fn, static_argnums=(2, 3, 4))


def build(
    spec: TaskSpec, *, timestep: float = 0.01, controller: ctl.ControllerConfig | None = None
) -> Tabletop:
    """Builds a scenario: MJCF -> MuJoCo models (visual, collision-only) -> MJX model."""
    controller = controller or ctl.ControllerConfig()
    substeps = round(controller.ctrl_dt / timestep)
    if not math.isclose(substeps * timestep, controller.ctrl_dt):
        raise ValueError(f"timestep {timestep} must divide ctrl_dt {controller.ctrl_dt}")
    visual = mujoco.MjModel.from_xml_string(scene_mjcf(spec, timestep, visual=True))
    collision = mujoco.MjModel.from_xml_string(scene_mjcf(spec, timestep, visual=False))
    model = mjx.put_model(collision, impl="jax")
    if _static_signature(model) != _static_signature(_template()):
        raise ValueError(f"scenario {spec.name!r} does not share the scenes' MJX structure")
    return Tabletop(
        spec=spec,
        mj_model=visual,
        mjx_model=model,
        model_arrays={k: getattr(model, k) for k in VARYING_FIELDS},
        params=make_params(spec),
        index=_index(collision),
        controller=controller,
        substeps=substeps,
    )
