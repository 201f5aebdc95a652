"""Barriers and the CBF chain (paper eqs. 10-11), with hand-worked expected values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxsafe


def _two_step_problem():
    # One sphere on the x axis at 0.5 m, radius 0.04; ellipsoid r_x = 0.06. The single
    # integrator with dt * scale = 0.1 m/unit moves the centre to x = 0, 0.1, 0.3.
    obstacles = jaxsafe.Spheres([[0.5, 0.0, 0.0]], [0.04])
    config = jaxsafe.SafetyConfig(semi_axes=(0.06, 0.12, 0.11), d_safe=0.01, gamma=0.5)
    predictor = jaxsafe.SingleIntegrator(dt=0.1, scale=1.0)
    actions = jnp.array([[1.0, 0.0, 0.0, 9.0], [2.0, 0.0, 0.0, -9.0]])  # dim 4 ignored
    return actions, obstacles, config, predictor


def test_two_step_hand_worked(x64):
    actions, obstacles, config, predictor = _two_step_problem()
    # d_j = (0.5 - x_j) - 0.06 - 0.04 along the axis; B_j = d_j - 0.01.
    positions = predictor(actions, jnp.zeros(3))
    np.testing.assert_allclose(positions[:, 0], [0.0, 0.1, 0.3], atol=1e-15)
    barriers = jaxsafe.barrier_values(positions, obstacles, config)
    np.testing.assert_allclose(barriers[:, 0], [0.39, 0.29, 0.09], atol=1e-12)
    # Residuals B_j - (1 - 0.5) B_{j-1}: 0.29 - 0.195 and 0.09 - 0.145.
    res = jaxsafe.cbf_residuals(actions, jnp.zeros(3), obstacles, config, predictor)
    np.testing.assert_allclose(res[:, 0], [0.095, -0.055], atol=1e-12)
    single = jaxsafe.cbf_residuals(
        actions, jnp.zeros(3), obstacles, config, predictor, mode="single_step"
    )
    np.testing.assert_allclose(single[:, 0], [0.095], atol=1e-12)


def test_gamma_one_is_pointwise_safety(x64):
    actions, obstacles, config, predictor = _two_step_problem()
    config = jaxsafe.SafetyConfig(d_safe=0.01, gamma=1.0)
    res = jaxsafe.cbf_residuals(actions, jnp.zeros(3), obstacles, config, predictor)
    positions = predictor(actions, jnp.zeros(3))
    np.testing.assert_allclose(res, jaxsafe.barrier_values(positions, obstacles, config)[1:])


def test_shapes_many_obstacles():
    rng = np.random.default_rng(0)
    obstacles = jaxsafe.Spheres(rng.uniform(-1, 1, (4, 3)), rng.uniform(0.02, 0.08, 4))
    actions = jnp.asarray(rng.normal(size=(10, 7)), jnp.float32)
    config = jaxsafe.SafetyConfig()
    res = jaxsafe.cbf_residuals(
        actions, jnp.zeros(3), obstacles, config, jaxsafe.SingleIntegrator()
    )
    assert res.shape == (10, 4) and res.dtype == jnp.float32
    none = jaxsafe.Spheres(np.zeros((0, 3)), np.zeros(0))
    res0 = jaxsafe.cbf_residuals(actions, jnp.zeros(3), none, config, jaxsafe.SingleIntegrator())
    assert res0.shape == (10, 0)


@pytest.mark.parametrize("distance", ["approximate", "exact"])
def test_check_grads_residuals(x64, distance):
    rng = np.random.default_rng(1)
    actions = jnp.asarray(rng.normal(size=(5, 7)))
    obstacles = jaxsafe.Spheres([[0.3, 0.1, 0.0], [-0.2, 0.3, 0.1]], [0.05, 0.03])
    predictor = jaxsafe.SingleIntegrator(dt=0.1, scale=0.5)

    def f(actions, gamma, d_safe, centers, radii):
        config = jaxsafe.SafetyConfig(gamma=gamma, d_safe=d_safe, distance=distance)
        return jaxsafe.cbf_residuals(
            actions, jnp.zeros(3), jaxsafe.Spheres(centers, radii), config, predictor
        )

    args = (actions, jnp.asarray(0.9), jnp.asarray(0.01), obstacles.centers, obstacles.radii)
    check_grads(f, args, order=1, modes=("fwd", "rev"), eps=1e-6)


def test_vmap_of_grad_over_gamma(x64):
    actions, obstacles, _, predictor = _two_step_problem()

    def total(gamma):
        config = jaxsafe.SafetyConfig(gamma=gamma)
        return jnp.sum(jaxsafe.cbf_residuals(actions, jnp.zeros(3), obstacles, config, predictor))

    gammas = jnp.linspace(0.1, 1.0, 5)
    grads = jax.vmap(jax.grad(total))(gammas)
    # d/dgamma of sum_j (B_j - (1 - gamma) B_{j-1}) = B_0 + B_1 = 0.39 + 0.29.
    np.testing.assert_allclose(grads, 0.68, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gamma": 0.0}, r"SafetyConfig.gamma must lie in \(0, 1\]"),
        ({"gamma": 1.5}, r"SafetyConfig.gamma must lie in \(0, 1\]"),
        ({"d_safe": -0.01}, r"SafetyConfig.d_safe must lie in \[0, inf\]"),
        ({"semi_axes": (0.1, 0.0, 0.1)}, r"SafetyConfig.semi_axes must lie in \(0, inf\]"),
        ({"semi_axes": (0.1, 0.1)}, r"SafetyConfig.semi_axes must have shape \(3,\)"),
        ({"gamma": float("nan")}, "SafetyConfig.gamma must be finite"),
        ({"distance": "euclid"}, "SafetyConfig.distance must be one of"),
    ],
)
def test_config_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jaxsafe.SafetyConfig(**kwargs)


def test_config_is_a_pytree_with_static_distance():
    config = jaxsafe.SafetyConfig()
    leaves, treedef = jax.tree.flatten(config)
    assert len(leaves) == 3
    exact = jaxsafe.SafetyConfig(distance="exact")
    assert jax.tree.structure(exact) != treedef  # the distance model is static
    np.testing.assert_allclose(config.semi_axes, [0.06, 0.12, 0.11], rtol=1e-7)


def test_bad_mode():
    actions, obstacles, config, predictor = _two_step_problem()
    with pytest.raises(ValueError, match="mode must be one of"):
        jaxsafe.cbf_residuals(actions, jnp.zeros(3), obstacles, config, predictor, mode="all")
