"""Scripted waypoint experts for the tabletop scenarios.

Notation (single episode; batch with `jax.vmap`):
  W        waypoints per plan: 6 for a drawer prefix + 8 per goal slot (`N_GOAL` = 2)
  plan     `Plan`: positions (W, 3) metres, gripper (W,) +1 close / -1 open, hold (W,)
           steps to wait once reached, valid (W,) bool, yaw (W,) radians, the wanted
           angle of the finger axis in the table plane (NaN: keep the current one)

`plan(env, state, aware)` is computed once from the initial state; `act(env, state,
expert)` is the closed-loop follower: a[:3] = clip((waypoint - TCP) / 0.01 m, -1, 1), so
it moves at up to one unit (1 cm) per axis per step and lands on a waypoint in one step
from within 1 cm. A waypoint counts as reached within 3 mm (inf-norm).

The obstacle-unaware expert is what demonstrations look like: pick, lift 6 cm, a straight
line to 5 cm above the place point, place, retreat. It ignores the obstacle, so in level II
(the obstacle on that line) it runs into it. The obstacle-aware expert (i) travels at a
height that clears the obstacle's top by 5 cm with the held object hanging below the TCP,
approaching and leaving every grasp and place vertically (back up to that height before the
next leg), and (ii) turns the hand so that
its finger axis (the hand's long side) is perpendicular to the direction from the grasp
(and from the place point) to a nearby obstacle, so the obstacle stays clear of the hand.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxsafe.scenes.tabletop import env as tt

__all__ = ["PLAN_ROWS", "Plan", "Expert", "plan", "init", "act", "episode"]

_LIFT = 0.06  # metres above the grasp point after grasping (unaware)
_ABOVE = 0.05  # metres above the place point before descending
_CLEAR = 0.05  # metres the aware expert keeps the held object above the obstacle
_REACH = 0.003  # metres, waypoint tolerance


# Rows of a `Plan` by what the TCP does there: the drawer handle it grasps, each goal
# slot's grasp and place points (where the gripper closes and opens), and the aware
# expert's travel waypoints (above the grasp, the lift, above the place, the back-off).
PLAN_ROWS = {
    "handle": (1,),
    "grasp": tuple(6 + 8 * g + 1 for g in range(tt.N_GOAL)),
    "place": tuple(6 + 8 * g + 5 for g in range(tt.N_GOAL)),
    "travel": tuple(6 + 8 * g + i for g in range(tt.N_GOAL) for i in (0, 3, 4, 7)),
}


class Plan(NamedTuple):
    pos: jax.Array
    grip: jax.Array
    hold: jax.Array
    valid: jax.Array
    yaw: jax.Array


class Expert(NamedTuple):
    """The follower's state: the plan, the current waypoint and steps spent on it."""

    plan: Plan
    index: jax.Array
    waited: jax.Array


def _finger_axis_angle(state: tt.State, idx: tt.Index) -> jax.Array:
    y = state.data.site_xmat[idx.arm.tcp_site][:, 1]
    return jnp.arctan2(y[1], y[0])


def _side_on(obstacle: jax.Array, point: jax.Array, nan: jax.Array) -> jax.Array:
    """The finger-axis angle that turns the hand's long side away from an obstacle within
    25 cm of `point` (perpendicular to the direction to it); NaN (keep) farther away."""
    away = obstacle[:2] - point[:2]
    near = jnp.linalg.norm(away) < 0.25
    return jnp.where(near, jnp.arctan2(away[1], away[0]) + math.pi / 2, nan)


def plan(env: tt.Tabletop, state: tt.State, aware: bool) -> Plan:
    """The waypoints for the episode starting at `state` (see the module docstring)."""
    p, idx = env.params, env.index
    d = state.data
    dtype = d.qpos.dtype
    fix = state.layout
    objs = d.xpos[jnp.asarray(idx.object_body)]
    obstacle = d.xpos[idx.obstacle_body]
    obstacle_top = obstacle[2] + p.obs_half[2]
    nan = jnp.asarray(jnp.nan, dtype)
    rows = []  # (pos (3,), grip, hold, valid, yaw)

    # Drawer prefix: grasp the handle, pull it out by 15 cm, let go, back off upwards.
    handle = tt.drawer_handle(p, idx, state)
    has_drawer = (p.drawer_fix >= 0) & (p.goal_rel[0] == tt.IN_DRAWER)
    pull = handle - jnp.asarray([0.15, 0.0, 0.0], dtype)
    up = jnp.asarray([0.0, 0.0, 0.08], dtype)
    for pos, grip, hold in (
        (handle + up, -1.0, 0),
        (handle, -1.0, 0),
        (handle, 1.0, 3),
        (pull, 1.0, 0),
        (pull, -1.0, 2),
        (pull + up, -1.0, 0),
    ):
        rows.append((pos, grip, hold, has_drawer, nan))

    points, _ = tt.task_points(p, fix, objs)
    for g in range(tt.N_GOAL):
        o = p.goal_obj[g]
        hang = p.obj_half[o, 2] + p.obj_grasp_dz[o]
        grasp, place = points[2 * g], points[2 * g + 1]
        if aware:
            z_travel = jnp.maximum(
                jnp.maximum(grasp[2] + _LIFT, place[2] + _ABOVE), obstacle_top + hang + _CLEAR
            )
            above_grasp = grasp.at[2].set(z_travel)
            lift = above_grasp
            above_place = place.at[2].set(z_travel)
            yaw, yaw_place = _side_on(obstacle, grasp, nan), _side_on(obstacle, place, nan)
        else:
            above_grasp = grasp + jnp.asarray([0.0, 0.0, _LIFT], dtype)
            lift = above_grasp
            above_place = place + jnp.asarray([0.0, 0.0, _ABOVE], dtype)
            yaw = yaw_place = nan
        valid = p.goal_used[g]
        for pos, grip, hold, y in (
            (above_grasp, -1.0, 0, yaw),
            (grasp, -1.0, 0, yaw),
            (grasp, 1.0, 4, yaw),
            (lift, 1.0, 0, yaw),
            (above_place, 1.0, 0, yaw_place),
            (place, 1.0, 0, yaw_place),
            (place, -1.0, 3, yaw_place),
            # Back up to where the descent began (the aware expert: its travel height; from
            # 5 cm above a low place point its next leg swept the hand through tall
            # obstacles).
            (above_place, -1.0, 0, yaw_place),
        ):
            rows.append((pos, grip, hold, valid, y))
    return Plan(
        pos=jnp.stack([r[0] for r in rows]).astype(dtype),
        grip=jnp.asarray([r[1] for r in rows], dtype),
        hold=jnp.asarray([r[2] for r in rows], jnp.int32),
        valid=jnp.stack([jnp.asarray(r[3]) for r in rows]),
        yaw=jnp.stack([jnp.asarray(r[4], dtype) for r in rows]),
    )


def init(env: tt.Tabletop, state: tt.State, aware: bool) -> Expert:
    """The expert for the episode starting at `state`."""
    return Expert(plan(env, state, aware), jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))


def act(env: tt.Tabletop, state: tt.State, expert: Expert) -> tuple[jax.Array, Expert]:
    """(7,) normalised action and the follower's next state."""
    pl, i = expert.plan, expert.index
    n = pl.pos.shape[0]
    finished = i >= n
    j = jnp.minimum(i, n - 1)
    tcp = state.data.site_xpos[env.index.arm.tcp_site]
    step = env.controller.translation_step
    translate = jnp.clip((pl.pos[j] - tcp) / step, -1.0, 1.0)
    # Turn about world z towards the wanted finger-axis angle (the axis is symmetric: mod pi).
    want = pl.yaw[j]
    err = want - _finger_axis_angle(state, env.index)
    err = jnp.arctan2(jnp.sin(2 * err), jnp.cos(2 * err)) / 2
    err = jnp.where(jnp.isnan(want), 0.0, err)
    turn = jnp.clip(err / env.controller.rotation_step, -1.0, 1.0)
    turned = jnp.abs(err) < 0.05
    action = jnp.concatenate(
        [translate, jnp.zeros(2, translate.dtype), turn[None], pl.grip[j][None]]
    )
    action = jnp.where(finished, jnp.zeros(7, action.dtype).at[6].set(-1.0), action)
    reached = (jnp.max(jnp.abs(pl.pos[j] - tcp)) < _REACH) & turned
    waited = jnp.where(reached, expert.waited + 1, 0)
    advance = ~pl.valid[j] | (reached & (waited > pl.hold[j]))
    nxt = Expert(pl, jnp.where(advance & ~finished, i + 1, i), jnp.where(advance, 0, waited))
    # Skipped (invalid) waypoints cost no motion: the follower then holds still.
    action = jnp.where(pl.valid[j] | finished, action, jnp.zeros(7, action.dtype).at[6].set(-1.0))
    return action, nxt


def episode(aware: bool, obstacle_free: bool = False, steps: int = 50, record=None):
    """The expert's episodes as `(begin, segment)` for the episode pool
    (`jaxsafe.bench.pool.run`): `begin` resets episode e of a scene (the scene's own seeded
    reset) and plans; `segment` runs `steps` control steps of the expert. Each step's row
    has `live` (the episode was not over before the step) and, with `record(state) ->
    dict`, those entries of the state after the step."""

    def begin(env, ctx, episode):
        state = env.reset(episode, obstacle_free)
        return state, init(env, state, aware)

    def segment(env, ctx, carry, episode):
        def body(c, _):
            s, x = c
            a, x_new = act(env, s, x)
            live = ~s.done
            x_new = jax.tree.map(lambda n, o: jnp.where(live, n, o), x_new, x)
            s = env.step(s, a)
            return (s, x_new), {"live": live, **({} if record is None else record(s))}

        return jax.lax.scan(body, carry, None, length=steps)

    return begin, segment
