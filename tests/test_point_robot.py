"""The Figure 1 point-robot scene, and the paper's claim on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.bench import demo
from jaxsafe.scenes import point_robot as pr


@pytest.mark.parametrize("half, radius", [((0.05, 0.15), 0.06), ((0.3, 0.04), 0.05)])
def test_cover_rectangle_contains_it(half, radius):
    spheres = pr.cover_rectangle((0.5, -0.2), half, radius)
    rng = np.random.default_rng(0)
    pts = np.asarray((0.5, -0.2)) + rng.uniform(-1, 1, (20000, 2)) * np.asarray(half)
    corners = np.asarray((0.5, -0.2)) + np.asarray(half) * np.array(
        [[1, 1], [1, -1], [-1, 1], [-1, -1]]
    )
    pts = np.concatenate([pts, corners])
    d = np.linalg.norm(pts[:, None, :] - np.asarray(spheres.centers)[None, :, :2], axis=-1)
    assert np.all(d.min(axis=1) <= radius + 1e-12)


def test_cover_rectangle_rejects_thin_spheres():
    with pytest.raises(ValueError, match="radius must exceed"):
        pr.cover_rectangle((0, 0), (0.05, 0.2), 0.04)


def test_box_distance():
    scene = pr.PointRobotScene()
    r = scene.robot_radius
    # Facing the long side at x = 0.45: 0.1 m left of it, and inside at the centre.
    np.testing.assert_allclose(scene.box_distance(jnp.asarray([0.35, 0.0])), 0.1 - r, atol=1e-7)
    np.testing.assert_allclose(scene.box_distance(jnp.asarray([0.5, 0.0])), -0.05 - r, atol=1e-7)
    # Diagonal from the corner (0.55, 0.15).
    np.testing.assert_allclose(scene.box_distance(jnp.asarray([0.58, 0.19])), 0.05 - r, atol=1e-7)


def test_planar_integrator_ignores_vz():
    p = pr.PlanarIntegrator(dt=0.1, speed=0.5)(jnp.ones((4, 3)), jnp.zeros(3))
    np.testing.assert_allclose(p[:, 2], 0.0)
    np.testing.assert_allclose(p[:, 0], [0.0, 0.05, 0.1, 0.15, 0.2], atol=1e-7)


@pytest.mark.slow
def test_paper_claim_over_100_episodes():
    """'trajectory' collides less than 'none' and deadlocks less than 'single_step'."""
    scene = pr.PointRobotScene()
    key = jax.random.key(0)
    out = {
        m: demo.summarize(
            demo.run_episodes(
                key, scene, m, num_episodes=100, solver_options=demo.DEMO_SOLVER_OPTIONS
            )
        )
        for m in ("none", "single_step", "trajectory")
    }
    assert out["trajectory"]["collision_rate"] < out["none"]["collision_rate"]
    assert out["trajectory"]["deadlock_rate"] < out["single_step"]["deadlock_rate"]
