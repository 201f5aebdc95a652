"""The observation a tabletop policy reads (the trained policy's, `jaxsafe.policies.trained`).

Notation (single state; batch with `jax.vmap`):
  O        `OBS_DIM` observation features, built by `observation(env, state, task)`
  task     () int, `task_index` of the scenario: which of the 16 `TASKS` it belongs to

The observation (world frame, metres; all from the simulator state, as LIBERO's
state-based policies see it):
  tcp (3), hand x and y axes (6), finger opening (1), holding an object (1),
  holding the drawer (1), object grasp points (N_OBJ x 3) and the same relative to the TCP
  (N_OBJ x 3), goal targets of the object centres (N_GOAL x 3) relative to the TCP
  (N_GOAL x 3) and relative to their objects (N_GOAL x 3), drawer handle relative to the
  TCP (3), drawer opening (1), goals in use (N_GOAL), a one-hot task (16), and the active
  goal (the first not yet holding): its object's grasp point and its target relative to
  the TCP, the target relative to that object, and whether it is the second goal (10).
No obstacle feature: like pi0.5, the policy never sees obstacles.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxsafe.scenes.tabletop import env as tt
from jaxsafe.scenes.tabletop.mjcf import N_GOAL, N_OBJ

__all__ = ["TASKS", "OBS_DIM", "task_index", "observation"]

TASKS = tuple(
    f"{suite}_{i}" for suite in ("spatial", "object", "goal", "long") for i in range(1, 5)
)
OBS_DIM = 3 + 6 + 1 + 1 + 1 + 2 * N_OBJ * 3 + 3 * N_GOAL * 3 + 3 + 1 + N_GOAL + len(TASKS) + 10


def task_index(name: str) -> int:
    """Index 0..15 of the task a scenario name belongs to ("goal_3_level_II" -> 10)."""
    task = name.rsplit("_level_", 1)[0]
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (from {name!r}); tasks: {', '.join(TASKS)}")
    return TASKS.index(task)


def observation(env: Any, state: Any, task: jax.Array) -> jax.Array:
    """(OBS_DIM,) the policy's observation of a tabletop state (module docstring).

    Args:
      env: a `jaxsafe.scenes.Tabletop` (its params may be traced, as in vmapped rollouts).
      state: its `State`. task: () int, `task_index` of the scenario.
    Returns:
      float features in metres (world frame) plus flags and the one-hot task; no obstacle.
    """
    p, idx = env.params, env.index
    d = state.data
    dtype = d.qpos.dtype
    tcp = d.site_xpos[idx.arm.tcp_site]
    rot = d.site_xmat[idx.arm.tcp_site]
    objs = d.xpos[jnp.asarray(idx.object_body)]
    grasp = objs + jnp.concatenate([jnp.zeros((N_OBJ, 2), dtype), p.obj_grasp_dz[:, None]], 1)
    targets, target_rel_obj = [], []
    for g in range(N_GOAL):
        o = p.goal_obj[g]
        xy = tt.goal_xy(p, state.layout, g)
        z = tt.goal_z(p, g) + p.obj_half[o, 2]
        target = jnp.concatenate([xy, z[None]])
        targets.append(target)
        target_rel_obj.append(target - objs[o])
    targets = jnp.stack(targets)
    handle = tt.drawer_handle(p, idx, state)
    has_drawer = p.drawer_fix >= 0
    handle_rel = jnp.where(has_drawer, handle - tcp, 0.0)
    holding = (state.attached >= 0) & (state.attached < N_OBJ)
    feats = [
        tcp,
        rot[:, 0],
        rot[:, 1],
        state.fingers[None],
        holding.astype(dtype)[None],
        (state.attached == N_OBJ).astype(dtype)[None],
        grasp.reshape(-1),
        (grasp - tcp[None, :]).reshape(-1),
        (targets - tcp[None, :]).reshape(-1),
        jnp.stack(target_rel_obj).reshape(-1),
        targets.reshape(-1),
        handle_rel,
        state.drawer[None],
        p.goal_used.astype(dtype),
        jax.nn.one_hot(task, len(TASKS), dtype=dtype),
        *_active_goal_features(p, idx, state, grasp, objs, targets, tcp),
    ]
    return jnp.concatenate(feats)


def _active_goal_features(p, idx, state, grasp, objs, targets, tcp):
    """The goal being worked on, in the same slots for every task: its object's grasp
    point and its target relative to the TCP, the target relative to the object (3 each),
    and whether it is the task's second goal (1). The active goal is the first goal in use
    that does not hold yet (`tabletop.goal_satisfied`), so a two-object task's second
    pick-and-place looks like a one-object task's only one."""
    pending = jnp.stack([~tt.goal_satisfied(p, idx, state, g) for g in range(N_GOAL)])
    active = jnp.argmax(pending)  # 0 once every goal holds (the episode has ended)
    o = p.goal_obj[active]
    second = (active == 1).astype(tcp.dtype)[None]
    return grasp[o] - tcp, targets[active] - tcp, targets[active] - objs[o], second
