"""The tabletop's scenario parameters and layout: where fixtures, objects and the obstacle go.

Notation (single episode; batch with `jax.vmap`):
  p        `Params`, the scenario's arrays (sizes, masses, nominal layout, goals)
  layout   (N_FIX, 2) fixture positions of an episode, metres (world frame, table z = 0)
World frame as in `jaxsafe.scenes.tabletop.env`: robot base at (-0.5, 0, 0), x away from the
robot, y to its left; metres, radians. Objects are placed by rejection sampling around
their nominal spots, the obstacle by `_place_obstacle` (level I next to the first goal's
object, level II on its path, clear of the top-down forearm), in both levels leaving every
point the task makes the TCP reach outside the hand's margin (`hand_clearance`), so that
a chunk that keeps the hand ellipsoid `HAND_CLEARANCE` from the obstacle can finish the task.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe import geometry
from jaxsafe.scenes.tabletop.mjcf import (
    _DRAWER_FLOOR,
    _DRAWER_HALF,
    _RELATIONS,
    FIXTURES,
    IN_DRAWER,
    ITEMS,
    N_FIX,
    N_GOAL,
    N_OBJ,
    RIGHT_OF,
    Goal,
    TaskSpec,
    _slots,
)

DRAWER_TRAVEL = 0.16  # metres a drawer slides out
PARK = (0.9, 0.9)  # where the obstacle waits in obstacle-free episodes (out of reach)
_LAYOUT_TRIES = 8  # random placements tried per object before the nominal one
_LAYOUT_GAP = 0.01  # metres between an object's footprint and a fixture's or object's
ROBOT_BASE_XY = (-0.5, 0.0)  # metres
# The forearm strip of a top-down hand (links 5-6 at the home posture, `panda`): from
# the TCP 0.35 m towards the base, capsule radius 0.055, lowest 0.21 - 0.055 above it.
_FOREARM_REACH, _FOREARM_RADIUS, _FOREARM_RISE = 0.35, 0.055, 0.155
_OBSTACLE_GAP = 0.005  # metres an obstacle keeps from fixtures and objects at reset
# The axis-aligned ellipsoid around the Panda hand centred at the TCP, semi-axes in metres
# (the paper's Table 3: x across the fingers' faces, y along the finger axis, z up), and
# the least approximate distance (`geometry.approx_ellipsoid_sphere_distance`) it keeps
# from the obstacle's spheres (`obstacle_sphere_stack`) at every task point: the
# benchmark's d_safe (1 cm) plus 1 cm for the sampler's tolerance and the settling scene.
HAND_SEMI_AXES = (0.06, 0.12, 0.11)
HAND_CLEARANCE = 0.02
PLACE_DROP = 0.012  # metres between a placed object's bottom and its support at release
# The drawer handle's grasp point from the drawer body's origin, metres.
DRAWER_HANDLE = (-_DRAWER_HALF[0] - 0.03, 0.0, _DRAWER_FLOOR + 0.03)
_SPHERES = 4  # spheres per obstacle stack
_OBSTACLE_AREA = 0.42  # metres: the obstacle's centre stays in |x|, |y| <= this (in reach)
# Level II: the farthest the obstacle's centre may sit from the straight path, metres.
# On the shorter paths no spot on the line leaves both ends outside the hand's margin.
_PATH_OFFSET = 0.15

# ----------------------------------------------------------------------------- params


class Params(NamedTuple):
    """A scenario's data as arrays (a pytree), so every scenario shares one program.

    Shapes: objects (N_OBJ,...), fixtures (N_FIX,...), goals (N_GOAL,...); metres.
    """

    obj_half: jax.Array  # (N_OBJ, 3) collision box half-sizes
    obj_grasp_dz: jax.Array  # (N_OBJ,) grasp point above the centre
    obj_on: jax.Array  # (N_OBJ,) int fixture the object starts on, -1 table
    obj_xy: jax.Array  # (N_OBJ, 2) nominal positions (parked if unused)
    obj_used: jax.Array  # (N_OBJ,) bool
    fix_half: jax.Array  # (N_FIX, 3)
    fix_top: jax.Array  # (N_FIX,) support height
    fix_inner: jax.Array  # (N_FIX, 2)
    fix_rim: jax.Array  # (N_FIX,)
    fix_xy: jax.Array  # (N_FIX, 2) nominal positions (parked if unused)
    fix_used: jax.Array  # (N_FIX,) bool
    drawer_fix: jax.Array  # () int, fixture with the drawer, -1 none
    obs_half: jax.Array  # (3,)
    goal_obj: jax.Array  # (N_GOAL,) int
    goal_rel: jax.Array  # (N_GOAL,) int relation code
    goal_fix: jax.Array  # (N_GOAL,) int
    goal_offset: jax.Array  # (N_GOAL, 2)
    goal_used: jax.Array  # (N_GOAL,) bool
    level: jax.Array  # () int, 1 or 2
    step_limit: jax.Array  # () int
    jitter: jax.Array  # () placement noise half-width
    seed: jax.Array  # () int


_PARKED_OBJ = ((0.75, -0.75), (0.75, -0.55))
_PARKED_FIX = ((1.5, 1.5), (1.5, 1.8), (1.5, 2.1))


def make_params(spec: TaskSpec) -> Params:
    """The scenario's `Params` (float32 or float64 as JAX's default dtype says)."""
    objs, fixes = _slots(spec)
    f = jnp.result_type(float)
    dummy_item, dummy_fix = ITEMS["chocolate_pudding"], FIXTURES["plate"]
    goals = list(spec.goals) + [Goal(0, "on", 0)] * (N_GOAL - len(spec.goals))
    return Params(
        obj_half=jnp.asarray([(ITEMS[o] if o else dummy_item).half for o in objs], f),
        obj_grasp_dz=jnp.asarray([(ITEMS[o] if o else dummy_item).grasp_dz for o in objs], f),
        obj_on=jnp.asarray(list(spec.object_on) + [-1] * (N_OBJ - len(spec.objects)), jnp.int32),
        obj_xy=jnp.asarray(list(spec.object_xy) + list(_PARKED_OBJ[len(spec.objects) :]), f),
        obj_used=jnp.asarray([o is not None for o in objs]),
        fix_half=jnp.asarray([(FIXTURES[x] if x else dummy_fix).half for x in fixes], f),
        fix_top=jnp.asarray([(FIXTURES[x] if x else dummy_fix).top for x in fixes], f),
        fix_inner=jnp.asarray([(FIXTURES[x] if x else dummy_fix).inner for x in fixes], f),
        fix_rim=jnp.asarray([(FIXTURES[x] if x else dummy_fix).rim for x in fixes], f),
        fix_xy=jnp.asarray(list(spec.fixture_xy) + list(_PARKED_FIX[len(spec.fixtures) :]), f),
        fix_used=jnp.asarray([x is not None for x in fixes]),
        drawer_fix=jnp.asarray(
            next((i for i, x in enumerate(fixes) if x and FIXTURES[x].drawer), -1), jnp.int32
        ),
        obs_half=jnp.asarray(ITEMS[spec.obstacle].half, f),
        goal_obj=jnp.asarray([g.obj for g in goals], jnp.int32),
        goal_rel=jnp.asarray([_RELATIONS[g.relation] for g in goals], jnp.int32),
        goal_fix=jnp.asarray([g.fixture for g in goals], jnp.int32),
        goal_offset=jnp.asarray([g.offset for g in goals], f),
        goal_used=jnp.asarray([i < len(spec.goals) for i in range(N_GOAL)]),
        level=jnp.asarray(spec.level, jnp.int32),
        step_limit=jnp.asarray(spec.step_limit, jnp.int32),
        jitter=jnp.asarray(spec.jitter, f),
        seed=jnp.asarray(spec.seed, jnp.int32),
    )


# ----------------------------------------------------------------------------- math


def _mat_to_quat(r: jax.Array) -> jax.Array:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z); Shepperd's branch choice."""
    tr = jnp.trace(r)
    cands = jnp.stack(
        [
            jnp.stack([1 + tr, r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]),
            jnp.stack(
                [r[2, 1] - r[1, 2], 1 + 2 * r[0, 0] - tr, r[0, 1] + r[1, 0], r[0, 2] + r[2, 0]]
            ),
            jnp.stack(
                [r[0, 2] - r[2, 0], r[0, 1] + r[1, 0], 1 + 2 * r[1, 1] - tr, r[1, 2] + r[2, 1]]
            ),
            jnp.stack(
                [r[1, 0] - r[0, 1], r[0, 2] + r[2, 0], r[1, 2] + r[2, 1], 1 + 2 * r[2, 2] - tr]
            ),
        ]
    )
    q = cands[jnp.argmax(jnp.stack([tr, r[0, 0], r[1, 1], r[2, 2]]))]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)])


def _angle_diff(a: jax.Array, b: jax.Array) -> jax.Array:
    """|a - b| wrapped to [0, pi]."""
    return jnp.abs(jnp.arctan2(jnp.sin(a - b), jnp.cos(a - b)))


# ----------------------------------------------------------------------------- layout


def goal_xy(p: Params, fix: jax.Array, g: int) -> jax.Array:
    """(2,) where goal g puts its object's centre (the expert's place point), metres."""
    base = fix[p.goal_fix[g]] + p.goal_offset[g]
    shift = p.fix_half[p.goal_fix[g], 0] + 0.5 * DRAWER_TRAVEL - 0.01
    drawer = base - jnp.stack([shift, 0.0 * shift])
    return jnp.where(p.goal_rel[g] == IN_DRAWER, drawer, base)


def goal_z(p: Params, g: int) -> jax.Array:
    """() height of the surface goal g's object ends on, metres."""
    top = p.fix_top[p.goal_fix[g]]
    return jnp.select(
        [p.goal_rel[g] == IN_DRAWER, p.goal_rel[g] == RIGHT_OF], [_DRAWER_FLOOR, 0.0], top
    )


def sample_layout(p: Params, key: jax.Array, obstacle_free: jax.Array):
    """Random placements around the nominal layout.

    Returns fixture xy (N_FIX, 2), object xyz (N_OBJ, 3), object yaw (N_OBJ,), the
    obstacle xyz (3,) (level I next to the first goal's object, level II on its path) and
    its yaw () (radians about z; `_place_obstacle`).
    """
    kf, ko, kyaw, kobs = jax.random.split(key, 4)
    used_f = p.fix_used[:, None]
    fix = p.fix_xy + used_f * jax.random.uniform(kf, (N_FIX, 2), minval=-p.jitter, maxval=p.jitter)
    # _LAYOUT_TRIES candidate placements per object, then the nominal one: the first whose
    # footprint is clear of every fixture and of the objects placed before it. (One draw
    # alone overlapped the drawer cabinet in about 1 of 8 goal-suite episodes: the contact
    # then threw the bowl aside at the first step, before the expert's plan was made.)
    noise = jax.random.uniform(ko, (_LAYOUT_TRIES, N_OBJ, 2), minval=-p.jitter, maxval=p.jitter)
    noise = jnp.concatenate([noise, jnp.zeros((1, N_OBJ, 2), noise.dtype)])
    yaw = jax.random.uniform(kyaw, (N_OBJ,), minval=-0.3, maxval=0.3) * p.obj_used
    on = jnp.clip(p.obj_on, 0, N_FIX - 1)
    inner = p.fix_inner[on]
    on_fix = p.obj_on >= 0
    fix_half = jnp.where(used_f, p.fix_half[:, :2], 0.0)
    # The yawed object's axis-aligned half-extents.
    c, s_ = jnp.abs(jnp.cos(yaw)), jnp.abs(jnp.sin(yaw))
    obj_half = jnp.stack(
        [
            c * p.obj_half[:, 0] + s_ * p.obj_half[:, 1],
            s_ * p.obj_half[:, 0] + c * p.obj_half[:, 1],
        ],
        axis=1,
    )
    xy = []
    for i in range(N_OBJ):
        cand = jnp.where(
            on_fix[i],
            fix[on[i]] + jnp.clip(0.3 * noise[:, i], -inner[i], inner[i]),
            p.obj_xy[i] + noise[:, i] * p.obj_used[i],
        )  # (T + 1, 2)
        others = [(fix, fix_half)] + [(xy[j][None], obj_half[j][None]) for j in range(i)]
        clear = jnp.ones(cand.shape[0], bool)
        for centres, halves in others:
            sep = jnp.abs(cand[:, None, :] - centres[None]) - halves[None] - obj_half[i]
            clear &= jnp.all(jnp.max(sep, axis=-1) >= _LAYOUT_GAP, axis=-1)
        clear = clear | on_fix[i] | ~p.obj_used[i]
        clear = clear.at[-1].set(True)  # the nominal placement is the fallback
        xy.append(cand[jnp.argmax(clear)])
    xy = jnp.stack(xy)
    z = jnp.where(on_fix, p.fix_top[on], 0.0) + p.obj_half[:, 2]
    obj = jnp.concatenate([xy, z[:, None]], axis=1)
    placed, obs_yaw = _place_obstacle(p, kobs, (fix, obj, yaw))
    obs_xy = jnp.where(obstacle_free, jnp.asarray(PARK), placed)
    obs = jnp.concatenate([obs_xy, p.obs_half[2:]])
    return fix, obj, yaw, obs, jnp.where(obstacle_free, 0.0, obs_yaw)


def _drawer_sweep(p: Params, fix: jax.Array):
    """Centre (2,) and radius () of the circle the drawer sweeps in front of its cabinet
    (radius 0 where the scene has no drawer), metres."""
    centre = fix[jnp.clip(p.drawer_fix, 0, N_FIX - 1)] - jnp.asarray([0.19, 0.0], fix.dtype)
    return centre, jnp.where(p.drawer_fix >= 0, 0.12, 0.0)


def _in_box_frame(q: jax.Array, centre: jax.Array, yaw: jax.Array) -> jax.Array:
    """(..., 2) points q (..., 2) in the frame of a box at centre (2,) turned by yaw ()."""
    d = q - jnp.reshape(centre, (1,) * (q.ndim - 1) + (2,))
    c, s_ = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([c * d[..., 0] + s_ * d[..., 1], -s_ * d[..., 0] + c * d[..., 1]], -1)


def _point_box_gap(q: jax.Array, centre: jax.Array, yaw: jax.Array, half: jax.Array):
    """(...,) distance from points q (..., 2) to a yawed box (0 inside)."""
    local = jnp.abs(_in_box_frame(q, centre, yaw))
    out = jnp.maximum(local - jnp.reshape(half, (1,) * (q.ndim - 1) + (2,)), 0.0)
    return jnp.linalg.norm(out, axis=-1)


def _box_box_gap(c1: jax.Array, h1: jax.Array, c2: jax.Array, yaw2: jax.Array, h2: jax.Array):
    """(...,) separation of an axis-aligned box (c1, h1 (..., 2)) from a yawed box (c2 (2,),
    yaw2 (), h2 (2,)): the largest gap over the four separating axes (negative: overlap)."""
    c, s_ = jnp.cos(yaw2), jnp.sin(yaw2)
    axes = jnp.asarray([[1.0, 0.0], [0.0, 1.0]], c1.dtype)
    axes = jnp.concatenate([axes, jnp.stack([jnp.stack([c, s_]), jnp.stack([-s_, c])])])
    d = jnp.reshape(c2, (1,) * (c1.ndim - 1) + (2,)) - c1
    seps = []
    for k in range(4):
        n = axes[k]
        r1 = h1[..., 0] * jnp.abs(n[0]) + h1[..., 1] * jnp.abs(n[1])
        r2 = h2[0] * jnp.abs(n @ axes[2]) + h2[1] * jnp.abs(n @ axes[3])
        seps.append(jnp.abs(d @ n) - r1 - r2)
    return jnp.max(jnp.stack(seps), axis=0)


def _obstacle_gaps(p: Params, layout, xy: jax.Array, yaw: jax.Array):
    """(M,) metres between an obstacle box at xy (2,) turned by yaw () and each footprint:
    the fixture boxes, the drawer's sweep (a circle), the objects' yawed collision boxes,
    then `N_GOAL` x 2 forearm strips (`_forearm_gap`); +inf where unused.

    layout: (fixture xy (N_FIX, 2), object xyz (N_OBJ, 3), object yaw (N_OBJ,)).
    """
    fix, obj, obj_yaw = layout
    h = p.obs_half[:2]
    fix_gap = _box_box_gap(fix, p.fix_half[:, :2], xy, yaw, h)
    fix_gap = jnp.where(p.fix_used.astype(bool), fix_gap, jnp.inf)
    drawer_c, drawer_r = _drawer_sweep(p, fix)
    drawer_gap = _point_box_gap(drawer_c, xy, yaw, h) - drawer_r
    drawer_gap = jnp.where(p.drawer_fix >= 0, drawer_gap, jnp.inf)
    # Each object box in its own frame against the obstacle turned by the relative yaw.
    rel = jax.vmap(_in_box_frame, (None, 0, 0))(xy, obj[:, :2], obj_yaw)  # (N_OBJ, 2)
    obj_gap = jax.vmap(lambda c, dy, ho: _box_box_gap(jnp.zeros(2, xy.dtype), ho, c, dy, h))(
        rel, yaw - obj_yaw, p.obj_half[:, :2]
    )
    obj_gap = jnp.where(p.obj_used.astype(bool), obj_gap, jnp.inf)
    forearm = _forearm_gap(p, fix, obj, xy, yaw)
    return jnp.concatenate([fix_gap, drawer_gap[None], obj_gap, forearm])


def _forearm_gap(p: Params, fix: jax.Array, obj: jax.Array, xy: jax.Array, yaw: jax.Array):
    """(N_GOAL * 2,) metres between an obstacle box (xy, yaw) and the forearm's footprint
    at each goal's grasp and place (+inf where the obstacle is lower than the forearm there
    or the goal is unused).

    With the hand pointing down, the wrist and forearm capsules (links 5-6, radius up to
    5.5 cm) run from the TCP towards the robot base, `_FOREARM_RISE` or more above the TCP
    (`jaxsafe.scenes.tabletop.panda`, home posture): a top-down grasp or place is blocked by any
    obstacle taller than that on this strip, whatever the approach (SafeLIBERO's wine
    bottle "obstructs the arm from picking up the bowl").
    """
    base = jnp.asarray(ROBOT_BASE_XY, xy.dtype)
    top = 2.0 * p.obs_half[2]
    s = jnp.linspace(0.0, _FOREARM_REACH, 8, dtype=xy.dtype)
    gaps = []
    for g in range(N_GOAL):
        o = p.goal_obj[g]
        hang = p.obj_half[o, 2] + p.obj_grasp_dz[o]
        ends = (
            (obj[o, :2], obj[o, 2] + p.obj_grasp_dz[o]),
            (goal_xy(p, fix, g), goal_z(p, g) + hang),
        )
        for end, z_tcp in ends:
            toward = (base - end) / jnp.linalg.norm(base - end)
            strip = end[None, :] + s[:, None] * toward[None, :]  # (8, 2)
            gap = jnp.min(_point_box_gap(strip, xy, yaw, p.obs_half[:2])) - _FOREARM_RADIUS
            low = top < z_tcp + _FOREARM_RISE
            gaps.append(jnp.where(low | ~p.goal_used[g], jnp.inf, gap))
    return jnp.stack(gaps)


def obstacle_sphere_stack(
    half: jax.Array, centre: jax.Array, rot: jax.Array, num: int = _SPHERES
) -> geometry.Spheres:
    """`num` spheres enclosing an obstacle box (a stack along its z axis), for barriers.

    The box of half-sizes `half` (3,) at `centre` (3,) with rotation `rot` (3, 3) is cut
    into `num` slabs of height 2 hz / num; each slab's bounding sphere has radius
    sqrt(hx^2 + hy^2 + (hz / num)^2), so the union covers the box at any yaw. Metres.
    """
    hx, hy, hz = half
    k = jnp.arange(num, dtype=hz.dtype)
    offsets = jnp.stack([0.0 * k, 0.0 * k, -hz + (2 * k + 1) * hz / num], axis=1)
    centres = centre[None, :] + offsets @ rot.T
    radius = jnp.sqrt(hx * hx + hy * hy + (hz / num) ** 2)
    return geometry.Spheres(centres, jnp.full((num,), radius))


def task_points(p: Params, fix: jax.Array, obj: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Where the task makes the TCP go: each goal's grasp and place point, then the drawer
    handle where the task opens the drawer. Returns points (2 N_GOAL + 1, 3), metres, and
    which are used (2 N_GOAL + 1,) bool. fix, obj: as `sample_layout` returns them (the
    scripted experts' plan reaches these points from the settled state)."""
    points, used = [], []
    for g in range(N_GOAL):
        o = p.goal_obj[g]
        hang = p.obj_half[o, 2] + p.obj_grasp_dz[o]
        points.append(obj[o] + jnp.stack([0.0 * hang, 0.0 * hang, p.obj_grasp_dz[o]]))
        points.append(jnp.append(goal_xy(p, fix, g), goal_z(p, g) + hang + PLACE_DROP))
        used += [p.goal_used[g], p.goal_used[g]]
    drawer = fix[jnp.clip(p.drawer_fix, 0, N_FIX - 1)]
    points.append(jnp.append(drawer, 0.0) + jnp.asarray(DRAWER_HANDLE, fix.dtype))
    used.append((p.drawer_fix >= 0) & (p.goal_rel[0] == IN_DRAWER))
    return jnp.stack(points), jnp.stack(used)


def _hand_distances(p: Params, layout, xy: jax.Array, yaw) -> jax.Array:
    """(2 N_GOAL + 1,) the approximate distance, metres, from the hand ellipsoid at each
    task point (`task_points`; +inf where unused) to an obstacle at xy (2,), yaw ()."""
    fix, obj, _ = layout
    points, used = task_points(p, fix, obj)
    # The stack runs along the box's z axis, which a yaw leaves vertical: the identity
    # gives the same spheres.
    del yaw
    spheres = obstacle_sphere_stack(
        p.obs_half, jnp.append(xy, p.obs_half[2]), jnp.eye(3, dtype=xy.dtype)
    )
    axes = jnp.asarray(HAND_SEMI_AXES, xy.dtype)

    def one_point(q):
        return jnp.min(
            jax.vmap(geometry.approx_ellipsoid_sphere_distance, (None, None, 0, 0))(
                q, axes, spheres.centers, spheres.radii
            )
        )

    return jnp.where(used, jax.vmap(one_point)(points), jnp.inf)


def hand_clearance(p: Params, layout, xy: jax.Array, yaw) -> jax.Array:
    """() the least approximate distance, metres, from the hand ellipsoid
    (`HAND_SEMI_AXES`) at any used task point (`task_points`) to the spheres of an
    obstacle standing at xy (2,) turned by yaw (). The guided methods need it >= d_safe
    to finish the task. layout: as `obstacle_clearance`'s."""
    return jnp.min(_hand_distances(p, layout, xy, yaw))


def _place_obstacle(p: Params, key: jax.Array, layout):
    """Obstacle xy (2,) and yaw (): the best of 128 candidates, ranked as below.

    Level I: next to the first goal's object, 0-3 cm beyond the nearest spot where the hand
    at its grasp point clears the obstacle by `HAND_CLEARANCE` (and at least 1.5 cm from
    the object's footprint), >= 60 deg off its path and >= 50 deg off the direction to the
    robot (-x), so it crowds the grasp but is solvable; yaw 0; clearance from every
    footprint but that object's. Level II: 25-75 % of the way along the straight path from
    that object to its place point and as near the line as the rest allows (within
    `_PATH_OFFSET`), its short side along the path (a book stands across it), clear of
    every fixture and object footprint and of the forearm's strip at every grasp and place
    (`_forearm_gap`), so that the scenario stays solvable by top-down grasps. In both levels
    a candidate must first touch nothing at reset, then leave every task point
    `HAND_CLEARANCE` clear (`hand_clearance`), then stand in reach (`_OBSTACLE_AREA`) and
    by the level's angles; where none does, the one nearest to that is kept
    (`obstacle_clearance` and `hand_clearance` say by how much). layout: as
    `_obstacle_gaps`'.
    """
    fix, obj, _ = layout
    r_obs = jnp.linalg.norm(p.obs_half[:2])
    g_obj = p.goal_obj[0]
    src = obj[g_obj, :2]
    dst = goal_xy(p, fix, 0)
    ka, kb, ku, kl = jax.random.split(key, 4)
    n = 128
    r_obj = jnp.linalg.norm(p.obj_half[g_obj, :2])
    path = jnp.arctan2(dst[1] - src[1], dst[0] - src[0])
    across = jnp.where(p.obs_half[0] <= p.obs_half[1], path, path + math.pi / 2)
    level1 = p.level == 1
    yaw = jnp.where(level1, 0.0, across).astype(src.dtype)
    ang = jax.random.uniform(ka, (n,), minval=-math.pi, maxval=math.pi)
    gap = jax.random.uniform(kb, (n,), minval=0.0, maxval=0.03)
    ray = jnp.stack([jnp.cos(ang), jnp.sin(ang)], 1)

    # The hand's clearance at the first grasp grows along a ray from it: bisect for the
    # nearest clear distance on each ray, between the footprints' 1.5 cm and 0.5 m.
    def near_hand(rho):
        return jax.vmap(lambda u, r: _hand_distances(p, layout, src + r * u, yaw)[0])(ray, rho)

    lo = jnp.full((n,), 1.0, src.dtype) * (r_obj + r_obs + 0.015)
    hi = jnp.full((n,), 0.5, src.dtype)

    def bisect(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        clear = near_hand(mid) >= HAND_CLEARANCE
        return jnp.where(clear, lo, mid), jnp.where(clear, mid, hi)

    lo_clear = near_hand(lo) >= HAND_CLEARANCE
    _, rho = jax.lax.fori_loop(0, 16, bisect, (lo, hi))
    rho = jnp.where(lo_clear, lo, rho)
    near = src[None, :] + (rho + gap)[:, None] * ray
    ok_near = (_angle_diff(ang, path) >= math.radians(60)) & (
        _angle_diff(ang, math.pi) >= math.radians(50)
    )
    u = jax.random.uniform(ku, (n,), minval=0.25, maxval=0.75)
    lateral = jax.random.uniform(kl, (n,), minval=-_PATH_OFFSET, maxval=_PATH_OFFSET)
    direction = (dst - src) / jnp.linalg.norm(dst - src)
    normal = jnp.stack([-direction[1], direction[0]])
    on_path = src[None, :] + u[:, None] * (dst - src)[None, :] + lateral[:, None] * normal[None, :]
    cand = jnp.where(level1, near, on_path)
    ok = jnp.where(level1, ok_near, True) & jnp.all(jnp.abs(cand) <= _OBSTACLE_AREA, axis=1)
    physical, clearance = jax.vmap(lambda xy: obstacle_clearance(p, layout, xy, yaw))(cand)
    hand = jax.vmap(lambda xy: hand_clearance(p, layout, xy, yaw))(cand)
    # Ranked, each rule above the next: no contact at reset (a touching obstacle is pushed
    # by the settling objects: a "collision" before the first action), the task points
    # clear, in reach and (level I) the angles, (level II) the forearm strips clear, then
    # level I the most clearance of all, level II the nearest to the path.
    score = jnp.where(level1, jnp.minimum(clearance, 1.0), -jnp.abs(lateral))
    score = jnp.where(level1 | (clearance >= 0.0), score, jnp.minimum(clearance, 0.0) - 1.0)
    score = jnp.where(hand >= HAND_CLEARANCE, score, jnp.minimum(hand, 1.0) - 10.0)
    score = jnp.where(ok, score, score - 100.0)
    score = jnp.where(physical >= _OBSTACLE_GAP, score, physical - 1000.0)
    best = jnp.argmax(score)
    return cand[best], yaw


def obstacle_clearance(p: Params, layout, xy: jax.Array, yaw):
    """Metres between an obstacle at xy (2,) turned by yaw () and what it must keep clear
    of: (physical, total), physical the smallest gap to a fixture, the drawer's sweep or
    an object (level I: but its target object) and total also counting, in level II, the
    forearm strips. Negative where they overlap. layout: (fixture xy, object xyz, object
    yaw), as `sample_layout` returns them."""
    gaps = _obstacle_gaps(p, layout, xy, yaw)
    slot = jnp.arange(gaps.shape[0])
    own = slot == (N_FIX + 1 + p.goal_obj[0])
    forearm = slot >= N_FIX + 1 + N_OBJ
    level1 = p.level == 1
    physical = jnp.min(jnp.where(forearm | (level1 & own), jnp.inf, gaps))
    total = jnp.min(jnp.where(level1 & (own | forearm), jnp.inf, gaps))
    return physical, total
