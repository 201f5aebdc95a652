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
    # The arm's 10 capsules and the held object's two (nothing is held: the TCP, radius 0).
    assert traj.seg_a.shape == (11, 12, 3) and traj.radii.shape == (12,)
    np.testing.assert_allclose(
        traj.radii[:10], [c[3] for c in scenes.panda.ARM_CAPSULES], rtol=1e-6
    )
    np.testing.assert_array_equal(traj.radii[10:], [0.0, 0.0])
    for c in (10, 11):
        np.testing.assert_array_equal(traj.seg_a[:, c], traj.ee)
        np.testing.assert_array_equal(traj.seg_b[:, c], traj.ee)
    # Capsule end points are rigid in their link: the length of each segment is constant.
    lengths = jnp.linalg.norm(traj.seg_b - traj.seg_a, axis=-1)
    np.testing.assert_allclose(lengths, jnp.broadcast_to(lengths[0], lengths.shape), atol=1e-5)
    obstacles = env.obstacle_spheres(state0)
    cfg = jaxsafe.SafetyConfig()
    res = jaxsafe.barriers.residuals_from_barriers(
        jaxsafe.barrier_values(traj, obstacles, cfg), cfg.gamma, "trajectory"
    )
    assert res.shape == (10, 13 * obstacles.num)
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
    half = np.asarray(env.model_arrays["geom_size"])[env.index.object_geom[0]].astype(np.float64)
    order = np.argsort(-half, kind="stable")
    h = half[order]
    radius = np.hypot(h[1] / 2, h[2])
    np.testing.assert_allclose(traj.radii[10:], [radius, radius], rtol=1e-6)
    # Points of the box in its own frame: uniform draws, its corners, and the mid-plane
    # edges (the points farthest from both segments, exactly `radius` away).
    grid = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 1])).reshape(3, -1).T
    box = np.concatenate([rng.uniform(-1, 1, (500, 3)), grid[:, np.argsort(order)]]) * half
    # The executed scene carries the object the same way: its pose after every step
    # gives the capsules' centre and axes (at t = 0 the box sits where it lay; the scene
    # moves it onto the TCP in its first step). The TCP agrees to 5e-6 m (above); the
    # object sits <= 0.11 m from it, so the hand's float32 rotation error adds ~1e-6 m.
    qadr = env.index.object_qadr[0]
    s = state
    for t in range(1, actions.shape[0] + 1):
        s = env.step(s, actions[t - 1])
        pos = np.asarray(s.data.qpos[qadr : qadr + 3], np.float64)
        wxyz = np.asarray(s.data.qpos[qadr + 3 : qadr + 7], np.float64)  # MuJoCo: w first
        rot = Rotation.from_quat(np.roll(wxyz, -1)).as_matrix()
        a = np.asarray(traj.seg_a[t, 10:], np.float64)
        b = np.asarray(traj.seg_b[t, 10:], np.float64)
        np.testing.assert_allclose((a + b).mean(axis=0) / 2, pos, atol=1e-5)
        np.testing.assert_allclose((b - a) / 2, [h[0] * rot[:, order[0]]] * 2, atol=1e-5)
        np.testing.assert_allclose(b[0] - b[1], h[1] * rot[:, order[1]], atol=1e-5)
        # Every point of the box is within one of the capsules, to that 1e-5 m agreement.
        points = pos + box @ rot.T
        ab = b - a
        u = np.clip(np.einsum("pcj,cj->pc", points[:, None] - a[None], ab) / np.sum(ab**2, 1), 0, 1)
        gap = np.linalg.norm(points[:, None] - (a[None] + u[..., None] * ab[None]), axis=-1)
        nearest = np.min(gap, axis=1)
        assert np.max(nearest) <= radius + 2e-5
        assert np.max(nearest) >= radius - 2e-5  # and no larger than it must be
    # Switched off, the prediction holds the arm's capsules only: the same arm path, to
    # the rounding of another compiled program (a few float32 ulps of 0.6 m over 10 steps).
    arm_only = jax.jit(MJXPredictor.from_env(env, links=True).with_carried(False))(actions, state)
    assert arm_only.radii.shape == (10,)
    np.testing.assert_allclose(arm_only.seg_a, traj.seg_a[:, :10], atol=1e-6)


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
    pred = MJXPredictor.from_env(env, links=True)
    pred = MJXPredictor(
        _to64(pred.model_arrays), pred.index, pred.controller, pred.arm_geoms, links=True
    )
    state = _to64(state0)
    obstacles = _to64(env.obstacle_spheres(state0))
    cfg = jaxsafe.SafetyConfig(d_safe=0.01, gamma=0.5)
    weights = jnp.linspace(0.5, 1.5, 3 * 13 * obstacles.num).reshape(3, -1)

    def loss(actions):
        res = jaxsafe.cbf_residuals(actions, state, obstacles, cfg, pred)
        return jnp.sum(weights * res)

    actions = _chunk(5, h=3).astype(jnp.float64) * 0.8
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    jvp = jax.jit(lambda a, v: jax.jvp(loss, (a,), (v,))[1])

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
        assert float(jvp(actions, v)) == pytest.approx(float(fd), abs=1e-6 * scale)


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
