"""The single-integrator predictor (paper eq. 7) and the action normalisers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxsafe


def test_single_integrator_matches_eq7_loop(x64):
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(10, 7))
    p0 = rng.normal(size=3)
    dt, scale = 0.05, 0.2
    expected = [p0]
    for k in range(10):  # p_i = p_{i-1} + dt * scale * a_i[:3]
        expected.append(expected[-1] + dt * scale * actions[k, :3])
    got = jaxsafe.SingleIntegrator(dt=dt, scale=scale)(jnp.asarray(actions), jnp.asarray(p0))
    np.testing.assert_allclose(got, np.stack(expected), atol=1e-14)


def test_default_is_one_centimetre_per_unit_step():
    positions = jaxsafe.SingleIntegrator()(jnp.ones((3, 7)), jnp.zeros(3))
    np.testing.assert_allclose(positions[:, 0], [0.0, 0.01, 0.02, 0.03], atol=1e-7)


def test_quantile_formula_and_round_trip(x64):
    q01 = np.array([-0.9, -0.5, -1.0, -0.3, -0.2, -0.1, -1.0])
    q99 = np.array([0.9, 0.7, 1.2, 0.3, 0.2, 0.1, 1.0])
    norm = jaxsafe.QuantileNormalizer(q01, q99)
    x = np.random.default_rng(1).uniform(-1, 1, size=(10, 7))
    np.testing.assert_allclose(norm.unnormalize(x), (x + 1) / 2 * (q99 - q01) + q01, atol=1e-15)
    np.testing.assert_allclose(norm.normalize(norm.unnormalize(x)), x, atol=1e-14)
    # x = -1 -> q01, x = +1 -> q99.
    np.testing.assert_allclose(norm.unnormalize(-np.ones(7)), q01, atol=1e-15)
    np.testing.assert_allclose(norm.unnormalize(np.ones(7)), q99, atol=1e-15)


def test_quantile_normalizer_built_inside_jit_from_constants():
    # A closed-over policy builds its normaliser while being traced: the construction check
    # must not turn the concrete statistics into tracers and fail.
    q01, q99 = jnp.full(7, -2.0), jnp.full(7, 2.0)
    out = jax.jit(lambda x: jaxsafe.QuantileNormalizer(q01, q99).unnormalize(x))(jnp.ones(7))
    np.testing.assert_array_equal(out, jnp.full(7, 2.0))
    with pytest.raises(ValueError, match="q99 - q01"):
        jaxsafe.QuantileNormalizer(q99, q01)


def test_padded_dims_pass_through(x64):
    norm = jaxsafe.MeanStdNormalizer(mean=np.ones(7), std=2 * np.ones(7))
    x = np.arange(32.0).reshape(1, 32)
    out = norm.unnormalize(x)
    np.testing.assert_allclose(out[0, :7], x[0, :7] * 2 + 1)
    np.testing.assert_allclose(out[0, 7:], x[0, 7:])
    np.testing.assert_allclose(norm.normalize(out), x, atol=1e-13)


def test_predict_in_metres_from_normalised_actions(x64):
    q01, q99 = -0.5 * np.ones(7), 1.5 * np.ones(7)  # x = 0 -> 0.5 env units
    predictor = jaxsafe.SingleIntegrator(
        dt=0.1, scale=1.0, normalizer=jaxsafe.QuantileNormalizer(q01, q99)
    )
    positions = predictor(jnp.zeros((2, 7)), jnp.zeros(3))
    np.testing.assert_allclose(positions[:, 0], [0.0, 0.05, 0.1], atol=1e-15)


def test_check_grads_predictor(x64):
    predictor = jaxsafe.SingleIntegrator(
        normalizer=jaxsafe.QuantileNormalizer(-np.ones(7), 2 * np.ones(7))
    )
    actions = jnp.asarray(np.random.default_rng(2).normal(size=(4, 7)))
    check_grads(lambda a, p: predictor(a, p), (actions, jnp.ones(3)), order=1, modes=("fwd", "rev"))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: jaxsafe.SingleIntegrator(dt=0.0), r"SingleIntegrator.dt must lie in \(0, inf\]"),
        (lambda: jaxsafe.SingleIntegrator(scale=-1.0), "SingleIntegrator.scale must lie in"),
        (lambda: jaxsafe.QuantileNormalizer(np.ones(3), np.zeros(3)), "q99 - q01 must lie in"),
        (lambda: jaxsafe.QuantileNormalizer(np.ones(3), np.ones(4)), r"q99 must have shape \(3,\)"),
        (lambda: jaxsafe.MeanStdNormalizer(np.zeros(3), np.zeros(3)), "std must lie in"),
    ],
)
def test_validation(make, match):
    with pytest.raises(ValueError, match=match):
        make()
