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
        (
            lambda: jaxsafe.QuantileNormalizer(np.ones(3), np.zeros(3)),
            r"q99 - q01 \+ eps must lie in",
        ),
        (
            lambda: jaxsafe.QuantileNormalizer(np.zeros(3), np.zeros(3)),  # zero range, eps 0
            r"q99 - q01 \+ eps must lie in",
        ),
        (lambda: jaxsafe.QuantileNormalizer(np.ones(3), np.ones(4)), r"q99 must have shape \(3,\)"),
        (lambda: jaxsafe.MeanStdNormalizer(np.zeros(3), np.zeros(3)), r"std \+ eps must lie in"),
        (lambda: jaxsafe.MeanStdNormalizer(np.zeros(3), np.ones(3), eps=-1e-6), "eps must be"),
        (lambda: jaxsafe.QuantileNormalizer(-np.ones(3), np.ones(3), eps=np.nan), "eps must be"),
    ],
)
def test_validation(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# Statistics as float32 values (the normalisers store float32), 7 real dims then 25 of
# openpi's zero-range padding.
_Q01 = np.array([-0.5, -0.75, -1.0, -0.25, -0.125, -0.5, 0.0] + [0.0] * 25)
_Q99 = np.array([1.5, 0.75, 0.5, 0.25, 0.375, 0.5, 1.0] + [0.0] * 25)
_MEAN = np.array([1.0, 0.0, -0.5, 0.0, 0.0, 0.0, 0.5] + [0.0] * 25)
_STD = np.array([0.3, 0.25, 0.5, 0.125, 0.125, 0.25, 0.5] + [0.0] * 25)


def _openpi(x, use_quantiles, eps=1e-6):
    """openpi's transforms.Unnormalize / Normalize in float64 (its numpy arithmetic):
    quantile dims beyond the statistics pass through, mean/std pads std 1, mean 0."""
    x = np.asarray(x, np.float64)
    q01, q99, mean, std = (v[: x.shape[-1]] for v in (_Q01, _Q99, _MEAN, _STD))
    if use_quantiles:
        a = (x + 1.0) / 2.0 * (q99 - q01 + eps) + q01
        back = lambda a: (a - q01) / (q99 - q01 + eps) * 2.0 - 1.0  # noqa: E731
    else:
        a = x * (std + eps) + mean
        back = lambda a: (a - mean) / (std + eps)  # noqa: E731
    return a, back


@pytest.mark.parametrize("use_quantiles", [True, False])
def test_openpi_formulas_with_eps_and_zero_range_padding(use_quantiles, x64):
    # In float64 jaxsafe's regrouped multiply-add and openpi's formula agree to rounding
    # of O(1) values (1e-15); the padded dims' zero ranges are usable through eps.
    norm = (
        jaxsafe.QuantileNormalizer(_Q01, _Q99, eps=1e-6)
        if use_quantiles
        else jaxsafe.MeanStdNormalizer(_MEAN, _STD, eps=1e-6)
    )
    x = np.random.default_rng(3).uniform(-1.0, 1.0, size=(5, 32))
    a, back = _openpi(x, use_quantiles)
    np.testing.assert_allclose(norm.unnormalize(x), a, atol=1e-15, rtol=0)
    # Normalising: openpi divides by the zero-padded range (1e-6), so the padded dims'
    # values are amplified 1e6 times; compare the real dims at 1e-15 and the padded ones
    # relative to that amplification (1e6 * 1e-15).
    env = np.random.default_rng(4).uniform(-1.0, 1.0, size=(5, 32))
    got = np.asarray(norm.normalize(env))
    np.testing.assert_allclose(got[:, :7], back(env)[:, :7], atol=1e-14, rtol=0)
    np.testing.assert_allclose(got[:, 7:], back(env)[:, 7:], rtol=1e-9)
    np.testing.assert_allclose(norm.normalize(norm.unnormalize(x)), x, atol=1e-9)


@pytest.mark.parametrize("use_quantiles", [True, False])
def test_openpi_formulas_in_float32(use_quantiles):
    # float32 against openpi's float64: |a| < 2, so each of the four roundings (range +
    # eps, offset, product, sum) is at most half an ulp of 2 (2^-23): 2^-22 = 2.4e-7 in all.
    # Without eps the result is up to 1e-6 away, more than 3x that.
    q01, q99, mean, std = (v[:7].astype(np.float32) for v in (_Q01, _Q99, _MEAN, _STD))
    norm = (
        jaxsafe.QuantileNormalizer(q01, q99, eps=1e-6)
        if use_quantiles
        else jaxsafe.MeanStdNormalizer(mean, std, eps=1e-6)
    )
    x = np.random.default_rng(5).uniform(-1.0, 1.0, size=(50, 7)).astype(np.float32)
    got = np.asarray(norm.unnormalize(jnp.asarray(x)))
    assert got.dtype == np.float32
    tol = 2.0**-22
    np.testing.assert_allclose(got, _openpi(x, use_quantiles)[0], atol=tol, rtol=0)
    assert np.max(np.abs(got - _openpi(x, use_quantiles, eps=0.0)[0])) > 3 * tol


def test_eps_zero_is_the_shipped_policys_arithmetic_bitwise():
    # The shipped policy was trained with a = x * (q99 - q01) / 2 + (q01 + (q99 - q01) / 2)
    # in float32 and without eps: the default eps = 0 must reproduce it bit for bit.
    rng = np.random.default_rng(6)
    q01 = rng.uniform(-1.0, 0.0, 7).astype(np.float32)
    q99 = (q01 + rng.uniform(0.02, 2.0, 7)).astype(np.float32)
    x = jnp.asarray(rng.uniform(-1.0, 1.0, (10, 7)), jnp.float32)
    half = 0.5 * (jnp.asarray(q99) - jnp.asarray(q01))
    offset = q01 + half
    norm = jaxsafe.QuantileNormalizer(q01, q99)
    assert norm.eps == 0.0
    np.testing.assert_array_equal(norm.unnormalize(x), x * half[None] + offset[None])
    np.testing.assert_array_equal(
        norm.normalize(x), x * (1.0 / half)[None] + (-offset / half)[None]
    )


def test_mean_std_padding_is_openpis_std_one(x64):
    # openpi's Unnormalize pads std with 1 and mean with 0 beyond the statistics:
    # x (1 + eps) there; exactly x at eps = 0.
    x = np.random.default_rng(7).normal(size=(3, 32))
    padded = jaxsafe.MeanStdNormalizer(_MEAN[:7], _STD[:7], eps=1e-6)
    np.testing.assert_allclose(padded.unnormalize(x)[:, 7:], x[:, 7:] * (1 + 1e-6), rtol=1e-15)
    np.testing.assert_allclose(padded.normalize(padded.unnormalize(x)), x, atol=1e-14)
    plain = jaxsafe.MeanStdNormalizer(_MEAN[:7], _STD[:7])
    np.testing.assert_array_equal(plain.unnormalize(x)[:, 7:], x[:, 7:])
    quantile = jaxsafe.QuantileNormalizer(_Q01[:7], _Q99[:7], eps=1e-6)
    np.testing.assert_array_equal(quantile.unnormalize(x)[:, 7:], x[:, 7:])  # passes through
    with pytest.raises(ValueError, match="fewer than the statistics' 7"):
        quantile.unnormalize(x[:, :5])


def test_eps_is_static_and_the_statistics_are_leaves():
    norm = jaxsafe.QuantileNormalizer(_Q01[:7], _Q99[:7], eps=1e-6)
    assert len(jax.tree.leaves(norm)) == 2
    rebuilt = jax.tree.map(lambda v: v, norm)
    assert rebuilt.eps == 1e-6
    traces = []

    @jax.jit
    def f(n, x):
        traces.append(1)
        return n.unnormalize(x)

    x = jnp.zeros(7)
    f(norm, x)
    f(jaxsafe.QuantileNormalizer(_Q01[:7] - 0.1, _Q99[:7], eps=1e-6), x)  # new stats: reused
    assert len(traces) == 1
    f(jaxsafe.QuantileNormalizer(_Q01[:7], _Q99[:7]), x)  # another eps: a new program
    assert len(traces) == 2
