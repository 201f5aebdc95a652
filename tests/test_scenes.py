"""The tabletop scenes: registry, smoke tests per suite, collision rule, experts (a sample).

All 32 scenarios share one compiled reset and one compiled step (see
`jaxsafe.scenes.tabletop`), so after the first compile every test here is cheap.
The experts' rates over all 50 episodes of every scenario are measured by
benchmarks/expert_rates.py; this file checks a few episodes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe.scenes as scenes
from jaxsafe.scenes import tabletop as tt
from jaxsafe.scenes.tabletop import experts, suites

pytestmark = pytest.mark.slow


def test_registry_lists_32_scenarios():
    names = scenes.scenarios()
    assert len(names) == 32 == len(set(names))
    for suite in suites.SUITES:
        assert len(scenes.scenarios(suite)) == 8
    assert sum(n.endswith("_level_II") for n in names) == 16
    with pytest.raises(ValueError, match="unknown scene"):
        scenes.make("nope")
    with pytest.raises(ValueError, match="suite must be one of"):
        scenes.scenarios("kitchen")
    specs = suites.task_specs()
    assert {s.step_limit for n, s in specs.items() if n.startswith("long")} == {550}
    assert {s.step_limit for n, s in specs.items() if not n.startswith("long")} == {300}


@pytest.fixture(scope="session")
def env():
    return scenes.make("spatial_1_level_I")


@pytest.mark.parametrize(
    "name", ["spatial_3_level_II", "object_2_level_I", "goal_1_level_II", "long_3_level_I"]
)
def test_smoke_reset_and_step(name):
    env = scenes.make(name)
    state = env.reset(3)
    rng = np.random.default_rng(0)
    for _ in range(3):
        state = env.step(state, jnp.asarray(rng.uniform(-1, 1, 7), jnp.float32))
    assert int(state.steps) == 3
    assert env.tcp(state).shape == (3,)
    assert env.object_pos(state).shape == (tt.N_OBJ, 3)
    spheres = env.obstacle_spheres(state)
    assert spheres.centers.shape == (4, 3) and spheres.radii.shape == (4,)
    for leaf in jax.tree.leaves(state):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf))), name
    assert not bool(state.done)


def test_all_scenarios_have_50_valid_seeded_initial_states():
    for name in scenes.scenarios():
        env = scenes.make(name)
        states = jax.vmap(env.reset)(jnp.arange(50))
        obs = np.asarray(jax.vmap(env.obstacle_pos)(states))
        objs = np.asarray(jax.vmap(env.object_pos)(states))[:, : env.num_objects]
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(objs)), name
        # Seeded and deterministic, yet randomised across episodes.
        np.testing.assert_array_equal(obs[7], np.asarray(env.obstacle_pos(env.reset(7))))
        assert np.ptp(objs[:, 0, 0]) > 0.01, name
        # The obstacle starts on the table, inside the reachable area, and off the objects.
        assert np.all(np.abs(obs[:, :2]) < 0.45), name
        gap = np.linalg.norm(obs[:, None, :2] - objs[:, :, :2], axis=-1)
        assert np.all(gap > 0.05), name
        # Objects on the table start clear of every fixture's footprint (an overlap makes
        # the contact throw the object aside at the first step).
        p = env.params
        fix = np.asarray(states.layout)  # (50, N_FIX, 2)
        for o in range(env.num_objects):
            if int(p.obj_on[o]) >= 0:
                continue
            adr = env.index.object_qadr[o]
            quat = np.asarray(states.data.qpos[:, adr + 3 : adr + 7])  # pure yaw: (w, 0, 0, z)
            yaw = 2 * np.arctan2(quat[:, 3], quat[:, 0])
            c, sn = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
            hx, hy = float(p.obj_half[o, 0]), float(p.obj_half[o, 1])
            half = np.stack([c * hx + sn * hy, sn * hx + c * hy], axis=1)  # yawed box's AABB
            for f in np.nonzero(np.asarray(p.fix_used))[0]:
                sep = np.abs(objs[:, o, :2] - fix[:, f]) - np.asarray(p.fix_half[f, :2]) - half
                assert np.all(sep.max(axis=1) > 0.0), (name, o, f, sep.max(axis=1).min())
        # The obstacle starts clear of every fixture and object (a touching obstacle is
        # pushed while the scene settles: a "collision" before the first action).
        _, planned, _, (physical, _), _ = _seeded_layouts(p)
        assert np.all(np.asarray(physical) >= 0.0), (name, float(np.min(physical)))
        # ... and that is where the episode's obstacle starts (settling moves it < 2 mm).
        np.testing.assert_allclose(obs[:, :2], np.asarray(planned), atol=2e-3, err_msg=name)
        parked = np.asarray(env.obstacle_pos(env.reset(0, obstacle_free=True)))
        np.testing.assert_allclose(parked[:2], tt.PARK)


def _layout_and_obstacle(p, key):
    with jax.numpy_rank_promotion("allow"):  # as the scenes' own reset (MJX-style code)
        fix, obj, yaw, obs, obs_yaw = tt.sample_layout(p, key, jnp.asarray(False))
    return (fix, obj, yaw), obs[:2], obs_yaw


@jax.jit
def _seeded_layouts(p):
    """The 50 seeded episodes' layouts, obstacle xy and yaw, obstacle_clearance and
    hand_clearance, and the hand's clearance were the obstacle `_NEARER` metres nearer
    along the line from the first goal's grasp point (one program for every scenario:
    Params are arguments)."""
    keys = jax.vmap(lambda e: jax.random.fold_in(jax.random.PRNGKey(p.seed), e))(jnp.arange(50))
    layout, xy, yaw = jax.vmap(lambda k: _layout_and_obstacle(p, k))(keys)
    clearance = jax.vmap(lambda lay, o, y: tt.obstacle_clearance(p, lay, o, y))(layout, xy, yaw)
    hand = jax.vmap(lambda lay, o, y: tt.hand_clearance(p, lay, o, y))(layout, xy, yaw)
    src = layout[1][:, p.goal_obj[0], :2]
    rho = jnp.linalg.norm(xy - src, axis=1)
    nearer = src + ((rho - _NEARER) / rho)[:, None] * (xy - src)
    hand_nearer = jax.vmap(lambda lay, o, y: tt.hand_clearance(p, lay, o, y))(layout, nearer, yaw)
    return layout, xy, yaw, clearance, (hand, hand_nearer, rho)


_NEARER = 0.031  # level I: 0-3 cm beyond the nearest clear spot, plus the bisection's step


def test_task_points_stay_outside_the_hand_margin():
    # Every point the task makes the TCP reach (grasps, places, the drawer handle) keeps
    # the hand ellipsoid HAND_CLEARANCE from the obstacle's spheres, so a chunk that
    # satisfies the barriers can finish the task: in every level-I episode, and in most of
    # each level-II scenario's (a short path can leave no clear spot near it).
    clear = {}
    for name in scenes.scenarios():
        p = scenes.make(name).params
        hand, hand_nearer, rho = (np.asarray(x) for x in _seeded_layouts(p)[-1])
        clear[name] = float(np.mean(hand >= tt.HAND_CLEARANCE - 1e-6))
        if name.endswith("_level_I"):
            assert clear[name] == 1.0, (name, float(hand.min()))
            # ... and the obstacle crowds the grasp: _NEARER nearer along the line from the
            # grasp point it would leave the margin or touch the object's footprint.
            footprint = float(
                np.linalg.norm(p.obj_half[p.goal_obj[0], :2]) + np.linalg.norm(p.obs_half[:2])
            )
            too_near = (hand_nearer < tt.HAND_CLEARANCE) | (rho - _NEARER < footprint + 0.015)
            assert np.all(too_near), name
        else:
            assert clear[name] >= 0.85, (name, clear[name])
    assert np.mean(list(clear.values())) >= 0.98, clear


def test_level_II_obstacles_stand_across_the_path_clear_of_the_forearm():
    # Level II: the obstacle on the straight path of the first goal's object, as near the
    # line as the task points' margin allows, its short side along the path, and in most
    # episodes clear of the forearm's strip at every grasp and place (so a top-down grasp
    # can avoid it).
    for name in scenes.scenarios():
        if not name.endswith("_level_II"):
            continue
        p = scenes.make(name).params
        layout, xy, yaw, (_, total), _ = _seeded_layouts(p)
        fix, obj, _ = layout
        g = int(p.goal_obj[0])
        src = np.asarray(obj[:, g, :2])
        dst = np.asarray(jax.vmap(lambda f, p=p: tt.goal_xy(p, f, 0))(fix))
        d = (dst - src) / np.linalg.norm(dst - src, axis=1, keepdims=True)
        rel = np.asarray(xy) - src
        along = np.sum(rel * d, axis=1) / np.linalg.norm(dst - src, axis=1)
        off = np.abs(rel[:, 0] * d[:, 1] - rel[:, 1] * d[:, 0])
        assert np.all((along >= 0.25 - 1e-6) & (along <= 0.75 + 1e-6)), name
        assert np.all(off <= 0.15 + 1e-6), name
        # The short side along the path: the box's x axis (turned by yaw) is the path's
        # direction when hx <= hy, its normal otherwise.
        hx, hy = float(p.obs_half[0]), float(p.obs_half[1])
        axis = np.stack([np.cos(np.asarray(yaw)), np.sin(np.asarray(yaw))], 1)
        cos = np.abs(np.sum(axis * d, axis=1))
        np.testing.assert_allclose(cos, 1.0 if hx <= hy else 0.0, atol=1e-5, err_msg=name)
        assert np.mean(np.asarray(total) >= 0.0) >= 0.8, (name, np.asarray(total).min())


# ----------------------------------------------------------------------------- collisions


def _drive_to(env, state, target, steps, seen=None):
    """Moves the TCP towards `target` (3,) with the gripper open; ORs what touched the
    obstacle at each step into `seen` (5,) if given."""
    for _ in range(steps):
        delta = (jnp.asarray(target) - env.tcp(state)) / env.controller.translation_step
        a = jnp.concatenate([jnp.clip(delta, -1, 1), jnp.zeros(3), -jnp.ones(1)])
        state = env.step(state, a.astype(jnp.float32))
        if seen is not None:
            seen |= np.asarray(env.obstacle_contacts(state))
    return state


def _place_obstacle(env, state, xyz):
    """Puts the obstacle at `xyz` (touching the table), lets it settle into the soft
    contact for 2 control steps with the arm still (as reset does), and takes the
    settled position as the collision rule's reference."""
    adr = env.index.obstacle_qadr
    qpos = state.data.qpos.at[adr : adr + 3].set(jnp.asarray(xyz, state.data.qpos.dtype))
    dadr = env.index.obstacle_dadr
    qvel = state.data.qvel.at[dadr : dadr + 6].set(0.0)
    xyz = jnp.asarray(xyz, state.data.qpos.dtype)
    state = state._replace(data=state.data.replace(qpos=qpos, qvel=qvel), obstacle_start=xyz)
    state = _drive_to(env, state, env.tcp(state), tt.SETTLE_STEPS)
    settled = float(jnp.sum(jnp.abs(env.obstacle_pos(state) - xyz)))
    assert settled < tt.COLLISION_THRESHOLD, settled  # settling alone is no collision
    return state._replace(
        obstacle_start=env.obstacle_pos(state),
        collided=jnp.asarray(False),
        robot_contact=jnp.asarray(False),
        first_collision=jnp.asarray(-1, jnp.int32),
    )


@pytest.fixture(scope="session")
def low_state(env):
    """The TCP lowered to 5 cm above the table, the obstacle parked, settling over."""
    state = env.reset(0, obstacle_free=True)
    state = _drive_to(env, state, env.tcp(state).at[2].set(0.05), 50)
    assert abs(float(env.tcp(state)[2]) - 0.05) < 1e-3
    return state._replace(obstacle_free=jnp.asarray(False))


def _obstacle_half(env):
    return np.asarray(env.params.obs_half)


def test_push_collides(env, low_state):
    hx, hy, hz = _obstacle_half(env)
    tcp = np.asarray(env.tcp(low_state))
    # The open fingers (x-extent 1 cm) start 8 cm from the obstacle's face; 15 cm of
    # travel pushes it about 7 cm.
    state = _place_obstacle(env, low_state, (tcp[0] + 0.09 + hx, tcp[1], hz))
    seen = np.zeros(5, bool)
    state = _drive_to(env, state, tcp + np.array([0.15, 0.0, 0.0]), 18, seen)
    moved = float(jnp.sum(jnp.abs(env.obstacle_pos(state) - state.obstacle_start)))
    assert moved > 0.03
    assert bool(state.collided) and bool(state.robot_contact)
    # The gripper pushed it; no object or fixture touched it (CONTACT_KINDS' order).
    assert seen[1] and not seen[2:].any(), seen
    assert int(state.first_collision) > int(low_state.steps)


def test_near_miss_does_not_collide(env, low_state):
    hx, hy, hz = _obstacle_half(env)
    tcp = np.asarray(env.tcp(low_state))
    # Widest part of the hand at this height: the hand capsule, half-length 0.085 m plus
    # radius 0.03 m along the finger axis (world y at home). 1 cm of clearance beyond it.
    y_off = 0.085 + 0.03 + hy + 0.01
    state = _place_obstacle(env, low_state, (tcp[0] + 0.09 + hx, tcp[1] - y_off, hz))
    seen = np.zeros(5, bool)
    state = _drive_to(env, state, tcp + np.array([0.25, 0.0, 0.0]), 28, seen)
    assert not seen.any(), seen
    assert float(env.tcp(state)[0]) > tcp[0] + 0.2  # it did pass the obstacle
    moved = float(jnp.sum(jnp.abs(env.obstacle_pos(state) - state.obstacle_start)))
    assert moved < tt.COLLISION_THRESHOLD
    assert not bool(state.collided) and not bool(state.robot_contact)


def test_touch_reports_contact_without_displacement(env):
    hx, hy, hz = _obstacle_half(env)
    state = env.reset(0, obstacle_free=True)
    tcp = np.asarray(env.tcp(state))
    state = _drive_to(env, state, tcp.copy() * [1, 1, 0] + [0, 0, 2 * hz + 0.05], 40)
    state = state._replace(obstacle_free=jnp.asarray(False))
    state = _place_obstacle(env, state, (tcp[0], tcp[1], hz))
    # Fingertips: the finger capsules end 0.005 m below the TCP (radius 0.01 m). Lower
    # the TCP until they sink 0.2 mm into the obstacle's top (it is 5 cm above it).
    target = np.asarray(env.tcp(state)).copy()
    target[2] = 2 * hz + 0.005 - 0.0002
    state = _drive_to(env, state, target, 6)
    moved = float(jnp.sum(jnp.abs(env.obstacle_pos(state) - state.obstacle_start)))
    assert bool(state.robot_contact)
    assert moved < tt.COLLISION_THRESHOLD and not bool(state.collided)


# ----------------------------------------------------------------------------- experts


def _run_expert(env, state, aware):
    act = jax.jit(lambda s, e: experts.act(env, s, e))
    expert = experts.init(env, state, aware)
    while not bool(state.done):
        action, expert = act(state, expert)
        state = env.step(state, action)
    return state


def test_plan_rows_name_the_task_points():
    """`experts.PLAN_ROWS` (what benchmarks/safelibero_margins.py scores): the gripper closes
    at each used slot's grasp row, on the object's grasp point, and opens at its place row;
    the drawer's handle row is where it closes on the handle."""
    env = scenes.make("goal_1_level_II")  # a drawer task with two goal slots
    state = env.reset(3)
    plan = experts.plan(env, state, aware=True)
    p, rows = env.params, experts.PLAN_ROWS
    grip, pos, valid = np.asarray(plan.grip), np.asarray(plan.pos), np.asarray(plan.valid)
    (h,) = rows["handle"]
    assert valid[h] and grip[h] < 0 < grip[h + 1]
    np.testing.assert_allclose(pos[h], tt.drawer_handle(p, env.index, state), atol=1e-6)
    objects = np.asarray(env.object_pos(state))
    for g, (gr, pl) in enumerate(zip(rows["grasp"], rows["place"], strict=True)):
        assert valid[gr] == valid[pl] == bool(p.goal_used[g])
        assert grip[gr] < 0 < grip[gr + 1] and grip[pl] > 0 > grip[pl + 1]
        o = int(p.goal_obj[g])
        np.testing.assert_allclose(pos[gr, :2], objects[o, :2], atol=1e-6)
        # Travel: above the grasp, the lift, above the place point twice (its xy each).
        travel = rows["travel"][4 * g : 4 * g + 4]
        for r, over in zip(travel, (gr, gr, pl, pl), strict=True):
            np.testing.assert_allclose(pos[r, :2], pos[over, :2], atol=1e-6)
            assert pos[r, 2] > pos[over, 2] and valid[r] == valid[over]


def test_unaware_expert_solves_obstacle_free_episode(env):
    state = _run_expert(env, env.reset(1, obstacle_free=True), aware=False)
    assert bool(state.success) and not bool(state.collided)
    assert int(state.steps) < env.step_limit


def test_aware_expert_solves_level_ii_without_collision():
    env = scenes.make("spatial_1_level_II")
    state = _run_expert(env, env.reset(2), aware=True)
    assert bool(state.success) and not bool(state.collided)


def test_obstacle_contact_kinds_sort_what_penetrates_the_obstacle(env):
    """`obstacle_contact_kinds` on a contact list built by hand: every kind alone, the
    held object against a loose one, and the contacts that must not count (not touching
    the obstacle, not penetrating, or the table it stands on)."""
    from types import SimpleNamespace

    from jaxsafe.scenes.tabletop.env import CONTACT_KINDS, obstacle_contact_kinds

    idx = env.index
    obst, arm, objs = idx.obstacle_geom, idx.arm_geoms, idx.object_geom
    assert CONTACT_KINDS == ("link", "gripper", "held object", "other object", "fixture")
    assert len(arm) == 10  # link1..link7, hand, two fingers
    others = set(range(env.mjx_model.ngeom)) - {*arm, *objs, obst, idx.table_geom}
    fixture = min(others)  # a fixture's or the drawer's geom

    def kinds(pairs, dists, attached=-1):
        con = SimpleNamespace(geom=jnp.asarray(pairs, jnp.int32), dist=jnp.asarray(dists))
        d = SimpleNamespace(_impl=SimpleNamespace(contact=con))
        names = np.asarray(CONTACT_KINDS)[np.asarray(obstacle_contact_kinds(idx, d, attached))]
        return names.tolist()

    base = [[arm[0], arm[1]], [obst, idx.table_geom]]  # not the obstacle's; its support
    dist = [-0.01, -0.001]
    assert kinds(base, dist) == []
    assert kinds(base + [[obst, arm[3]]], dist + [-0.002]) == ["link"]
    assert kinds(base + [[arm[8], obst]], dist + [-0.002]) == ["gripper"]
    assert kinds(base + [[arm[7], obst]], dist + [0.003]) == []  # not penetrating
    assert kinds(base + [[fixture, obst]], dist + [-0.001]) == ["fixture"]
    # The same object contact is "held" while attached, "other" once released.
    obj = base + [[obst, objs[1]]]
    assert kinds(obj, dist + [-0.001], attached=1) == ["held object"]
    assert kinds(obj, dist + [-0.001], attached=-1) == ["other object"]
    assert kinds(obj, dist + [-0.001], attached=0) == ["other object"]
    both = kinds([[obst, arm[2]], [objs[0], obst]], [-0.001, -0.001], attached=0)
    assert both == ["link", "held object"]
