"""The MJX predictor, capsule distances and whole-arm barriers.

One scene (spatial_1_level_I) is built per session; its compiled programs are shared by
every test here and in test_scenes.py (all scenarios share one compiled program).
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxsafe
import jaxsafe.scenes as scenes
from jaxsafe import geometry
from jaxsafe.barriers import ArmTrajectory, arm_barrier_values
from jaxsafe.dynamics.mjx import MJXPredictor

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def env():
    return scenes.make("spatial_1_level_I")


@pytest.fixture(scope="session")
def state0(env):
    return env.reset(0)


@pytest.fixture(scope="session")
def predict(env):
    return jax.jit(MJXPredictor.from_env(env))


def _chunk(seed, h=10, rotation=True):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1.0, 1.0, (h, 7))
    if not rotation:
        a[:, 3:6] = 0.0
    a[:, 6] = -1.0  # gripper open: nothing is grasped
    return jnp.asarray(a, jnp.float32)


# ----------------------------------------------------------------------------- geometry


def _brute_segment_distance(p, a, b, n=200001):
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.min(np.linalg.norm(p[None] - (a[None] + t * (b - a)[None]), axis=1))


@pytest.mark.parametrize("seed", range(4))
def test_point_segment_distance_matches_brute_force(x64, seed):
    rng = np.random.default_rng(seed)
    p, a, b = rng.normal(size=(3, 3))
    got = float(geometry.point_segment_distance(jnp.asarray(p), jnp.asarray(a), jnp.asarray(b)))
    # Sampling t at 1/200000 spacing: the brute minimum is within |b - a| * 5e-6 / 2 of
    # the continuous one, times at most 1 (distance is 1-Lipschitz in the point).
    assert got == pytest.approx(_brute_segment_distance(p, a, b), abs=np.linalg.norm(b - a) * 3e-6)


def test_capsule_sphere_distance_cases(x64):
    a, b = jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    d = geometry.capsule_sphere_distance
    # beside the middle, beyond an end, overlapping, degenerate capsule (a sphere)
    assert float(d(a, b, 0.1, jnp.array([0.5, 0.5, 0.0]), 0.2)) == pytest.approx(0.2)
    assert float(d(a, b, 0.1, jnp.array([2.0, 0.0, 0.0]), 0.2)) == pytest.approx(0.7)
    assert float(d(a, b, 0.1, jnp.array([0.5, 0.05, 0.0]), 0.2)) == pytest.approx(-0.25)
    assert float(d(a, a, 0.1, jnp.array([0.0, 0.0, 3.0]), 0.2)) == pytest.approx(2.7)


def test_capsule_distance_gradients_finite_everywhere(x64):
    a, b = jnp.array([0.0, 0.0, 0.0]), jnp.array([1.0, 0.0, 0.0])
    grad = jax.grad(geometry.capsule_sphere_distance, argnums=(0, 1, 3))
    for c in (jnp.array([0.5, 0.0, 0.0]), jnp.array([0.0, 0.0, 0.0]), jnp.array([0.3, 0.2, 0.1])):
        for g in grad(a, b, 0.1, c, 0.2):
            assert np.all(np.isfinite(np.asarray(g)))
    for g in grad(a, a, 0.1, jnp.array([0.0, 0.0, 1.0]), 0.2):  # degenerate segment
        assert np.all(np.isfinite(np.asarray(g)))
    jax.test_util.check_grads(
        lambda aa, bb, cc: geometry.capsule_sphere_distance(aa, bb, 0.1, cc, 0.2),
        (a, b, jnp.array([0.3, 0.2, 0.1])),
        order=1,
        modes=("fwd", "rev"),
    )


def _box_distance_reference(q, half):
    """Signed distance from q (box frame) to the box [-half, half]: minus or plus the
    smallest distance to its six faces, each found by a bounded minimisation."""
    from scipy.optimize import minimize

    best = np.inf
    for axis in range(3):
        free = [i for i in range(3) if i != axis]
        for side in (-1.0, 1.0):

            def sq(y, axis=axis, side=side, free=free):
                x = np.empty(3)
                x[axis] = side * half[axis]
                x[free] = y
                return float(np.sum((x - q) ** 2))

            bounds = [(-half[i], half[i]) for i in free]
            r = minimize(sq, np.zeros(2), bounds=bounds, method="L-BFGS-B", tol=1e-14)
            best = min(best, np.sqrt(r.fun))
    inside = np.all(np.abs(q) < half)
    return -best if inside else best


@pytest.mark.parametrize("seed", range(6))
def test_box_sphere_distance_matches_the_distance_to_the_faces(x64, seed):
    rng = np.random.default_rng(seed)
    rot = Rotation.random(random_state=rng).as_matrix()
    centre, half = rng.normal(size=3), rng.uniform(0.01, 0.1, 3)
    radius = rng.uniform(0.0, 0.05)
    d = jax.jit(geometry.box_sphere_distance)
    # Sphere centres near the box: inside it, beside a face, an edge or a corner.
    for q in rng.uniform(-2.0, 2.0, (40, 3)) * half:
        c = centre + rot @ q
        got = float(
            d(jnp.asarray(centre), jnp.asarray(rot), jnp.asarray(half), jnp.asarray(c), radius)
        )
        # The minimisations converge to ~1e-8 m on these quadratics; float64 otherwise.
        assert got == pytest.approx(_box_distance_reference(q, half) - radius, abs=1e-7)


def test_box_distance_gradients_finite_everywhere(x64):
    rot, half = jnp.eye(3), jnp.array([0.1, 0.05, 0.02])
    centre = jnp.zeros(3)
    grad = jax.grad(geometry.box_sphere_distance, argnums=(0, 1, 3))
    cases = [
        (half, jnp.array([0.1, 0.0, 0.0])),  # on a face
        (half, jnp.array([0.1, 0.05, 0.02])),  # on a corner
        (half, jnp.zeros(3)),  # at the centre
        (jnp.zeros(3), jnp.zeros(3)),  # nothing held: a point, at the point
        (jnp.zeros(3), jnp.array([0.0, 0.3, 0.0])),
    ]
    for h, c in cases:
        for g in grad(centre, rot, h, c, 0.01):
            assert np.all(np.isfinite(np.asarray(g)))
    for c in (jnp.array([0.3, 0.2, 0.1]), jnp.array([0.02, 0.01, 0.005])):  # outside, inside
        jax.test_util.check_grads(
            lambda cc, pp: geometry.box_sphere_distance(pp, rot, half, cc, 0.01),
            (c, jnp.array([0.001, -0.002, 0.003])),
            order=1,
            modes=("fwd", "rev"),
        )


def test_arm_barriers_shape_and_order(x64):
    h, n_links, k = 2, 3, 2
    rng = np.random.default_rng(0)
    traj = ArmTrajectory(
        ee=jnp.asarray(rng.normal(size=(h + 1, 3))),
        seg_a=jnp.asarray(rng.normal(size=(h + 1, n_links, 3))),
        seg_b=jnp.asarray(rng.normal(size=(h + 1, n_links, 3))),
        radii=jnp.asarray([0.05, 0.06, 0.07]),
    )
    obs = jaxsafe.Spheres(jnp.asarray(rng.normal(size=(k, 3)) * 3), jnp.asarray([0.1, 0.2]))
    cfg = jaxsafe.SafetyConfig()
    full = arm_barrier_values(traj, obs, cfg)
    assert full.shape == (h + 1, n_links + 1, k)
    np.testing.assert_allclose(full[:, 0], jaxsafe.barrier_values(traj.ee, obs, cfg))
    want = (
        geometry.capsule_sphere_distance(
            traj.seg_a[1, 2], traj.seg_b[1, 2], 0.07, obs.centers[1], 0.2
        )
        - cfg.d_safe
    )
    assert float(full[1, 3, 1]) == pytest.approx(float(want))
    flat = jaxsafe.barrier_values(traj, obs, cfg)
    np.testing.assert_allclose(flat, full.reshape(h + 1, -1))
    # Carried boxes come after the links, one row each.
    rot = jnp.asarray(Rotation.random(2, random_state=rng).as_matrix())
    boxed = ArmTrajectory(
        traj.ee,
        traj.seg_a,
        traj.seg_b,
        traj.radii,
        box_center=jnp.asarray(rng.normal(size=(h + 1, 1, 3))),
        box_rot=jnp.broadcast_to(rot[:1], (h + 1, 1, 3, 3)),
        box_half=jnp.asarray([[0.05, 0.03, 0.02]]),
    )
    full = arm_barrier_values(boxed, obs, cfg)
    assert full.shape == (h + 1, n_links + 2, k)
    np.testing.assert_allclose(full[:, : n_links + 1], arm_barrier_values(traj, obs, cfg))
    want = geometry.box_sphere_distance(
        boxed.box_center[2, 0], rot[0], boxed.box_half[0], obs.centers[0], 0.1
    )
    assert float(full[2, n_links + 1, 0]) == pytest.approx(float(want) - cfg.d_safe)


# ----------------------------------------------------------------------------- predictor


def test_predictor_equals_executed_rollout(env, state0, predict):
    actions = _chunk(1)
    predicted = predict(actions, state0)
    state, executed = state0, [env.tcp(state0)]
    for a in actions:
        state = env.step(state, a)
        executed.append(env.tcp(state))
    assert predicted.shape == (11, 3)
    # Same arithmetic on the arm (the arm is kinematic; physics never moves it), so the
    # two agree to float32 rounding of ~0.5 m coordinates over 10 steps: 10 * 6e-8 * 8.
    np.testing.assert_allclose(predicted, jnp.stack(executed), atol=5e-6)


@pytest.mark.parametrize("seed", [2, 3])
def test_predictor_agrees_with_single_integrator_in_free_motion(env, state0, predict, seed):
    # Free motion: no rotation, from home (> 0.2 m from limits of the workspace box).
    actions = _chunk(seed, rotation=False)
    tcp0 = env.tcp(state0)
    mjx_path = predict(actions, state0)
    si_path = jaxsafe.SingleIntegrator()(actions, tcp0)
    # The controller tracks an integrated target; its error does not accumulate and is
    # bounded by the DLS shrink (< 0.5 % of a 1.7 cm diagonal step, < 1e-4 m) plus the
    # linearisation of one step (< 2e-4 m): the documented bound is 1e-3 m.
    assert float(jnp.max(jnp.abs(mjx_path - si_path))) < 1e-3


def test_predictor_with_links(env, state0):
    predict = jax.jit(MJXPredictor.from_env(env, links=True))
    traj = predict(_chunk(4), state0)
    assert isinstance(traj, ArmTrajectory)
    # The arm's 10 capsules and the held object's box (nothing is held: the TCP, size 0).
    assert traj.seg_a.shape == (11, 10, 3) and traj.radii.shape == (10,)
    np.testing.assert_allclose(traj.radii, [c[3] for c in scenes.panda.ARM_CAPSULES], rtol=1e-6)
    assert traj.box_center.shape == (11, 1, 3) and traj.box_rot.shape == (11, 1, 3, 3)
    np.testing.assert_array_equal(traj.box_half, [[0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(traj.box_center[:, 0], traj.ee)
    # Capsule end points are rigid in their link: the length of each segment is constant.
    lengths = jnp.linalg.norm(traj.seg_b - traj.seg_a, axis=-1)
    np.testing.assert_allclose(lengths, jnp.broadcast_to(lengths[0], lengths.shape), atol=1e-5)
    obstacles = env.obstacle_spheres(state0)
    cfg = jaxsafe.SafetyConfig()
    res = jaxsafe.barriers.residuals_from_barriers(
        jaxsafe.barrier_values(traj, obstacles, cfg), cfg.gamma, "trajectory"
    )
    assert res.shape == (10, 12 * obstacles.num)
    assert np.all(np.isfinite(np.asarray(res)))
    # The arm is above the table, the obstacle on it: the lowest capsule point is higher
    # than the hand's, so every barrier is positive at home.
    assert float(jnp.min(jaxsafe.barrier_values(traj, obstacles, cfg)[0])) > 0


@pytest.mark.parametrize("seed", [6, 7])
def test_predictor_guards_the_held_object(env, state0, seed):
    # A random grasp: object 0 held at a random offset and orientation in the TCP frame.
    rng = np.random.default_rng(seed)
    rel_pos = rng.uniform(-0.05, 0.05, 3) + np.array([0.0, 0.0, -0.05])
    rel_rot = Rotation.random(random_state=rng).as_matrix()
    state = state0._replace(
        attached=jnp.asarray(0, jnp.int32),
        attach_pos=jnp.asarray(rel_pos, jnp.float32),
        attach_rot=jnp.asarray(rel_rot, jnp.float32),
    )
    actions = _chunk(seed).at[:, 6].set(1.0)  # gripper closing: it stays held
    traj = jax.jit(MJXPredictor.from_env(env, links=True))(actions, state)
    geom = env.index.object_geom[0]
    half = np.asarray(env.model_arrays["geom_size"])[geom]
    np.testing.assert_array_equal(traj.box_half, half[None].astype(np.float32))
    # The executed scene carries the object the same way: its collision box's pose after
    # every step (the body's free joint in qpos, then the geom's offset in the body) is
    # the predicted box's (at t = 0 the box sits where it lay; the scene moves it onto
    # the TCP in its first step). The TCP agrees to 5e-6 m (above); the object sits
    # <= 0.11 m from it, so the hand's float32 rotation error adds ~1e-6 m.
    model = MJXPredictor.from_env(env).controller.model(env.model_arrays)
    offset = np.asarray(model.geom_pos, np.float64)[geom]
    offset_rot = Rotation.from_quat(
        np.roll(np.asarray(model.geom_quat, np.float64)[geom], -1)
    ).as_matrix()
    qadr = env.index.object_qadr[0]
    s = state
    for t in range(1, actions.shape[0] + 1):
        s = env.step(s, actions[t - 1])
        wxyz = np.asarray(s.data.qpos[qadr + 3 : qadr + 7], np.float64)  # MuJoCo: w first
        body_rot = Rotation.from_quat(np.roll(wxyz, -1)).as_matrix()
        pos = np.asarray(s.data.qpos[qadr : qadr + 3], np.float64) + body_rot @ offset
        rot = body_rot @ offset_rot
        np.testing.assert_allclose(traj.box_center[t, 0], pos, atol=1e-5)
        np.testing.assert_allclose(traj.box_rot[t, 0], rot, atol=1e-5)
    # Its barrier row is the exact distance from that box to each obstacle sphere.
    obstacles = env.obstacle_spheres(state)
    cfg = jaxsafe.SafetyConfig()
    rows = arm_barrier_values(traj, obstacles, cfg)
    assert rows.shape == (11, 12, obstacles.num)
    for t in (1, 5, 10):
        box_rot = np.asarray(traj.box_rot[t, 0], np.float64)
        box_centre = np.asarray(traj.box_center[t, 0], np.float64)
        for k in range(obstacles.num):
            q = box_rot.T @ (np.asarray(obstacles.centers[k], np.float64) - box_centre)
            want = _box_distance_reference(q, half.astype(np.float64)) - float(obstacles.radii[k])
            # float32 on ~0.5 m coordinates (ulp 6e-8) through a rotation and a norm.
            assert float(rows[t, 11, k]) == pytest.approx(want - float(cfg.d_safe), abs=5e-7)
    # Switched off, the prediction holds the arm's capsules only: the same arm path, to
    # the rounding of another compiled program (a few float32 ulps of 0.6 m over 10 steps).
    arm_only = jax.jit(MJXPredictor.from_env(env, links=True).with_carried(False))(actions, state)
    assert arm_only.box_center is None and arm_only.radii.shape == (10,)
    np.testing.assert_allclose(arm_only.seg_a, traj.seg_a, atol=1e-6)


def _to64(tree):
    return jax.tree.map(
        lambda x: (
            x.astype(jnp.float64)
            if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)
            else x
        ),
        tree,
    )


def test_gradients_through_rollout_match_finite_differences(env, state0, x64):
    # Reverse mode through the predictor's MJX rollout; forward mode through MJX steps is
    # checked against differences by tests/test_sensitivity.py (jacfwd through the executed
    # rollout), which the linearisation's forward-mode Jacobians share.
    pred = MJXPredictor.from_env(env, links=True)
    pred = MJXPredictor(
        _to64(pred.model_arrays), pred.index, pred.controller, pred.arm_geoms, links=True
    )
    state = _to64(state0)
    obstacles = _to64(env.obstacle_spheres(state0))
    cfg = jaxsafe.SafetyConfig(d_safe=0.01, gamma=0.5)
    # Rows per step: the end effector, 10 link capsules and the held box (here a point).
    weights = jnp.linspace(0.5, 1.5, 3 * 12 * obstacles.num).reshape(3, -1)

    def loss(actions):
        res = jaxsafe.cbf_residuals(actions, state, obstacles, cfg, pred)
        return jnp.sum(weights * res)

    actions = _chunk(5, h=3).astype(jnp.float64) * 0.8
    value_and_grad = jax.jit(jax.value_and_grad(loss))

    def f(a):
        return value_and_grad(a)[0]

    _, g = value_and_grad(actions)
    assert np.all(np.isfinite(np.asarray(g)))
    rng = np.random.default_rng(0)
    eps = 1e-5
    for _ in range(2):
        v = jnp.asarray(rng.normal(size=actions.shape))
        fd = (f(actions + eps * v) - f(actions - eps * v)) / (2 * eps)
        # Central differences: truncation ~eps^2 |f'''| (~1e-10 here, the map is smooth
        # away from joint limits) and rounding ~1e-16 |f| / eps (~1e-11); 1e-6 relative
        # leaves room for the float32 constants of the shared model template.
        scale = max(1.0, abs(float(fd)))
        assert float(jnp.vdot(g, v)) == pytest.approx(float(fd), abs=1e-6 * scale)


# ----------------------------------------------------------------------------- flags

_REFERENCE = textwrap.dedent(
    """
    import json, os, sys
    import jax, jax.numpy as jnp, numpy as np
    import jaxsafe.scenes as scenes
    from jaxsafe.dynamics.mjx import MJXPredictor
    env = scenes.make("spatial_1_level_I")
    # The start state is the parent's (its leaves in an npz, the structure from tracing
    # reset without compiling it): only the predictor runs under the default flags.
    leaves = np.load(sys.argv[1])
    structure = jax.tree.structure(jax.eval_shape(env.reset, 0))
    state = jax.tree.unflatten(structure, [leaves[f"l{i}"] for i in range(len(leaves.files))])
    rng = np.random.default_rng(7)
    a = rng.uniform(-1, 1, (6, 7)); a[:, 6] = -1
    p = jax.jit(MJXPredictor.from_env(env))(jnp.asarray(a, jnp.float32), state)
    print(json.dumps({"flags": os.environ.get("XLA_FLAGS", ""), "p": np.asarray(p).tolist()}))
    """
)


def test_fast_math_matches_default_flags(env, state0, predict, tmp_path):
    """The predictor under XLA's default CPU flags (a subprocess) equals the fast-math one,
    from the same start state."""
    leaves = tmp_path / "state0.npz"
    np.savez(leaves, **{f"l{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state0))})
    env_vars = dict(os.environ, XLA_FLAGS="", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _REFERENCE, str(leaves)],
        env=env_vars,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    ref = json.loads(out.stdout.strip().splitlines()[-1])
    assert ref["flags"] == ""  # the library left the user's (empty) choice alone
    rng = np.random.default_rng(7)
    a = rng.uniform(-1, 1, (6, 7))
    a[:, 6] = -1
    fast = predict(jnp.asarray(a, jnp.float32), state0)
    # Fast math reorders float32 sums: ANCHORS measured 6e-8 rad after 40 MJX steps; over
    # 6 steps of kinematics and a 6x6 solve, 1e-5 m is two orders above that.
    np.testing.assert_allclose(fast, np.asarray(ref["p"]), atol=1e-5)


def test_fast_math_flags_active_in_this_process():
    """The suite's MJX work runs with the fast-math flags (set by .ci/run or the library)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_enable_fast_math" not in flags:
        pytest.skip(f"XLA_FLAGS chosen by the user: {flags!r}")
    assert "xla_cpu_fast_math_honor_nans=true" in flags
    assert "xla_cpu_fast_math_honor_infs=true" in flags
