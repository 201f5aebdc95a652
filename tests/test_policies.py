"""Velocity fields: the analytic Gaussian-mixture flow and the time-convention adapters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe import policies


def _euler(field, x, n):
    def body(i, x):
        return x + (-1.0 / n) * field(x, 1.0 - i.astype(x.dtype) / n)

    return jax.lax.fori_loop(0, n, body, x)


def _mixture(means, stds, weights):
    return policies.GaussianMixture(
        jnp.asarray(means), jnp.asarray(stds), jnp.log(jnp.asarray(weights))
    )


def test_velocity_at_noise_end_is_x_minus_mean(x64):
    # At tau = 1, x = eps is independent of the mode, so v = x - sum_m w_m mu_m.
    rng = np.random.default_rng(0)
    means = rng.normal(size=(3, 4, 2))
    w = np.array([0.2, 0.5, 0.3])
    mix = _mixture(means, [0.1, 0.2, 0.3], w)
    x = jnp.asarray(rng.normal(size=(4, 2)))
    v = policies.gaussian_mixture_velocity(x, jnp.asarray(1.0), mix)
    np.testing.assert_allclose(v, x - np.tensordot(w, means, axes=1), atol=1e-12)


def test_single_gaussian_flow_is_affine(x64):
    # For one mode the exact flow maps eps to mu + sigma * eps; Euler's error is O(1/N).
    rng = np.random.default_rng(1)
    mu = rng.normal(size=(5, 3))
    mix = _mixture(mu[None], [0.3], [1.0])
    eps = jnp.asarray(rng.normal(size=(5, 3)))
    x0 = jax.jit(
        lambda e: _euler(lambda x, t: policies.gaussian_mixture_velocity(x, t, mix), e, 2000)
    )(eps)
    np.testing.assert_allclose(x0, mu + 0.3 * eps, atol=2e-3)


def test_mixture_weights_are_reproduced(x64):
    means = np.stack([np.full((2, 2), -2.0), np.full((2, 2), 2.0)])
    mix = _mixture(means, [0.2, 0.2], [0.3, 0.7])
    eps = jax.random.normal(jax.random.key(0), (4000, 2, 2), jnp.float64)
    field = jax.vmap(lambda x, t: policies.gaussian_mixture_velocity(x, t, mix), (0, None))
    x0 = jax.jit(lambda e: _euler(field, e, 200))(eps)
    share = float(np.mean(np.asarray(x0).mean(axis=(1, 2)) > 0))
    # Binomial standard error at n = 4000 is 0.0072: 4 of them.
    assert abs(share - 0.7) < 0.03
    np.testing.assert_allclose(
        np.asarray(x0)[np.asarray(x0).mean(axis=(1, 2)) > 0].std(), 0.2, rtol=0.1
    )


def test_forward_time_adapter_round_trip_and_same_euler_points(x64):
    mix = _mixture(np.ones((1, 3, 2)), [0.5], [1.0])

    def v(x, tau, obs):
        return policies.gaussian_mixture_velocity(x, tau, mix) * obs

    u = policies.to_forward_time(v)
    back = policies.from_forward_time(u)
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, 2)))
    np.testing.assert_allclose(back(x, 0.3, 2.0), v(x, 0.3, 2.0), atol=1e-14)
    # Forward-time Euler (t: 0 -> 1, dt = +1/N) visits the same points as ours.
    xf, xb = x, x
    for i in range(10):
        xf = xf + 0.1 * u(xf, i / 10, 2.0)
        xb = xb - 0.1 * v(xb, 1.0 - i / 10, 2.0)
        np.testing.assert_allclose(xf, xb, atol=1e-12)


@pytest.mark.parametrize("width, depth", [(32, 2), (512, 4)])
def test_mlp_shapes(width, depth):
    params = policies.init_mlp(jax.random.key(0), 10, 7, 5, width=width, depth=depth)
    assert len(params) == depth + 1
    v = policies.mlp_velocity(params, jnp.zeros((10, 7)), jnp.asarray(0.5), jnp.zeros(5))
    assert v.shape == (10, 7) and bool(jnp.all(jnp.isfinite(v)))
