"""Geometry: expected values come from the paper's eqs. 4-6 and from the ellipsoid itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy import optimize

import jaxsafe
from jaxsafe import geometry

R = np.array([0.06, 0.12, 0.11])  # the paper's end-effector semi-axes, metres


def _exact(point, radius=0.0, semi_axes=R):
    return geometry.ellipsoid_sphere_distance(
        jnp.zeros(3), jnp.asarray(semi_axes), jnp.asarray(point), jnp.asarray(radius)
    )


def _approx(point, radius=0.0, semi_axes=R):
    return geometry.approx_ellipsoid_sphere_distance(
        jnp.zeros(3), jnp.asarray(semi_axes), jnp.asarray(point), jnp.asarray(radius)
    )


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("offset", [0.15, 0.3, 1.0])
@pytest.mark.parametrize("radius", [0.0, 0.02, 0.08])
def test_along_axes_outside_both_equal_offset_minus_radii(x64, axis, sign, offset, radius):
    point = np.zeros(3)
    point[axis] = sign * offset
    expected = offset - R[axis] - radius
    # Eq. 6 along an axis is exact arithmetic on three numbers: float64 round-off only.
    np.testing.assert_allclose(_approx(point, radius), expected, atol=1e-12)
    # The exact distance carries the 1e-6 * min(r) nudge off the symmetry planes, which
    # moves the distance by O(nudge^2 / r): far below 1e-9 m.
    np.testing.assert_allclose(_exact(point, radius), expected, atol=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("frac", [0.2, 0.6, 0.95])
def test_along_axes_inside(x64, axis, frac):
    point = np.zeros(3)
    point[axis] = frac * R[axis]
    # The approximation measures along the axis: |offset| - r_axis.
    np.testing.assert_allclose(_approx(point), frac * R[axis] - R[axis], atol=1e-12)
    # The exact depth is to the nearest surface point, never deeper than along the axis.
    assert _exact(point) < 0
    assert _exact(point) >= _approx(point) - 1e-12


def _random_points(rng, n, low, high):
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    # Scale in ellipsoid-normalised units so `low`/`high` are generalised radii ||q||.
    return direction * R * rng.uniform(low, high, size=(n, 1))


def test_signs(x64):
    rng = np.random.default_rng(0)
    outside = _random_points(rng, 200, 1.05, 3.0)
    inside = _random_points(rng, 200, 0.0, 0.95)
    for fn in (_exact, _approx):
        assert np.all(jax.vmap(fn)(jnp.asarray(outside)) > 0)
        assert np.all(jax.vmap(fn)(jnp.asarray(inside)) < 0)


def test_approximation_never_understates_distance_outside(x64):
    """Eq. 6 measures to the radial surface point, which is no closer than the closest."""
    rng = np.random.default_rng(1)
    pts = jnp.asarray(_random_points(rng, 500, 1.01, 4.0))
    approx, exact = jax.vmap(_approx)(pts), jax.vmap(_exact)(pts)
    assert np.all(approx >= exact - 1e-12)
    assert np.max(approx - exact) > 1e-3  # and the gap is real off the axes


def _brute_force_distance(point, semi_axes):
    """Closest surface point by a dense angle grid, polished by Nelder-Mead."""
    theta, phi = np.meshgrid(np.linspace(0, np.pi, 400), np.linspace(-np.pi, np.pi, 800))

    def surface(t, f):
        return np.stack(
            [
                semi_axes[0] * np.sin(t) * np.cos(f),
                semi_axes[1] * np.sin(t) * np.sin(f),
                semi_axes[2] * np.cos(t),
            ],
            axis=-1,
        )

    dist = np.linalg.norm(surface(theta, phi) - point, axis=-1)
    i = np.unravel_index(np.argmin(dist), dist.shape)
    res = optimize.minimize(
        lambda x: np.linalg.norm(surface(x[0], x[1]) - point),
        [theta[i], phi[i]],
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-12},
    )
    inside = np.sum((point / semi_axes) ** 2) < 1
    return -res.fun if inside else res.fun


def test_exact_matches_brute_force_surface_sampling(x64):
    rng = np.random.default_rng(2)
    pts = np.concatenate([_random_points(rng, 12, 1.02, 3.0), _random_points(rng, 12, 0.1, 0.98)])
    pts = np.concatenate([pts, [[0.0, 0.05, 0.0], [0.0, 0.0, 0.0], [0.02, 0.0, 0.09]]])
    for point in pts:
        np.testing.assert_allclose(_exact(point), _brute_force_distance(point, R), atol=1e-4)


def test_exact_matches_brute_force_float32():
    rng = np.random.default_rng(3)
    for point in _random_points(rng, 8, 0.3, 3.0):
        got = _exact(point.astype(np.float32), semi_axes=R.astype(np.float32))
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(got, _brute_force_distance(point, R), atol=1e-4)


SPECIAL_POINTS = {
    "generic_outside": [0.1, 0.08, -0.05],
    "generic_inside": [0.02, -0.03, 0.04],
    "on_surface": list(R * np.array([0.6, 0.0, 0.8])),
    "on_axis": [0.0, 0.3, 0.0],
}


@pytest.mark.parametrize("name", SPECIAL_POINTS)
@pytest.mark.parametrize("fn_name", ["approx", "exact"])
def test_check_grads(x64, name, fn_name):
    fn = {
        "approx": geometry.approx_ellipsoid_sphere_distance,
        "exact": geometry.ellipsoid_sphere_distance,
    }[fn_name]
    p = jnp.array([0.01, -0.02, 0.005])
    center = p + jnp.asarray(SPECIAL_POINTS[name])
    if name == "on_axis":
        center = center + 1e-4  # check_grads' finite differences need a smooth neighbourhood
    args = (p, jnp.asarray(R), center, jnp.asarray(0.03))
    check_grads(fn, args, order=1, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize(
    "fn", [geometry.approx_ellipsoid_sphere_distance, geometry.ellipsoid_sphere_distance]
)
@pytest.mark.parametrize("where", ["centre", "surface", "axis_plane"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_finite_values_and_gradients_at_singular_points(fn, where, dtype):
    with jax.enable_x64(dtype == jnp.float64):
        r = jnp.asarray(R, dtype)
        offsets = {
            "centre": [0.0, 0.0, 0.0],
            "surface": [0.06, 0.0, 0.0],
            "axis_plane": [0.0, 0.05, 0.0],
        }
        p = jnp.zeros(3, dtype)
        c = jnp.asarray(offsets[where], dtype)
        value = fn(p, r, c, jnp.asarray(0.02, dtype))
        grads = jax.grad(fn, argnums=(0, 1, 2, 3))(p, r, c, jnp.asarray(0.02, dtype))
        assert np.isfinite(value)
        assert all(np.all(np.isfinite(g)) for g in grads)
        if where == "centre":
            # Both give the exact value at the centre: the shortest semi-axis, inside.
            np.testing.assert_allclose(value, -0.06 - 0.02, atol=1e-6)


def test_spheres_is_a_pytree_and_validates():
    obs = jaxsafe.Spheres(centers=[[0.0, 0.0, 0.5], [0.1, 0.2, 0.3]], radii=[0.05, 0.02])
    assert obs.num == 2
    leaves = jax.tree.leaves(obs)
    assert len(leaves) == 2
    doubled = jax.tree.map(lambda x: 2 * x, obs)
    np.testing.assert_allclose(doubled.radii, [0.1, 0.04])
    empty = jaxsafe.Spheres(np.zeros((0, 3)), np.zeros((0,)))
    assert empty.num == 0


@pytest.mark.parametrize(
    "centers, radii, match",
    [
        (np.zeros((2, 2)), np.ones(2), r"Spheres.centers must have shape \(N, 3\)"),
        (np.zeros((2, 3)), np.ones(3), r"Spheres.radii must have shape \(2,\)"),
        (np.zeros((1, 3)), -np.ones(1), r"Spheres.radii must lie in \(0, inf\]"),
        (np.zeros((1, 3)), np.zeros(1), r"Spheres.radii must lie in \(0, inf\]"),
        (np.full((1, 3), np.nan), np.ones(1), "Spheres.centers must be finite"),
    ],
)
def test_spheres_rejects_bad_input(centers, radii, match):
    with pytest.raises(ValueError, match=match):
        jaxsafe.Spheres(centers, radii)


def test_spheres_accept_traced_values():
    def total(radii):
        return jnp.sum(jaxsafe.Spheres(jnp.zeros((2, 3)), radii).radii ** 2)

    np.testing.assert_allclose(jax.grad(total)(jnp.array([1.0, 2.0])), [2.0, 4.0])


def test_pytree_rebuilds_skip_validation():
    """Cotangents and tree maps are not user input: a zero or negative radius is fine there."""
    obs = jaxsafe.Spheres([[0.3, 0.0, 0.0], [5.0, 0.0, 0.0]], [0.05, 0.02])
    zeros = jax.tree.map(jnp.zeros_like, obs)
    assert float(jnp.sum(zeros.radii)) == 0.0

    def clearance(obstacles):
        d = jax.vmap(geometry.approx_ellipsoid_sphere_distance, in_axes=(None, None, 0, 0))(
            jnp.zeros(3), jnp.asarray(R), obstacles.centers, obstacles.radii
        )
        return jnp.min(d)  # only the nearer sphere gets a gradient

    grads = jax.grad(clearance)(obs)
    assert isinstance(grads, jaxsafe.Spheres)
    np.testing.assert_allclose(grads.radii, [-1.0, 0.0], atol=1e-6)


def test_closed_form_derivatives_match_autodiff(x64):
    # The interior-point solver's closed-form gradient and Hessian of the paper's distance
    # against nested autodiff of the distance itself, at random points (float64: both sides
    # are exact formulas, so agreement to rounding, ~1e-12 relative).
    rng = np.random.default_rng(4)
    r = jnp.asarray([0.06, 0.12, 0.11])
    p = jnp.asarray(rng.uniform(-0.3, 0.3, (64, 3)))
    c = jnp.asarray(rng.uniform(-0.3, 0.3, (64, 3)))
    rho = jnp.asarray(rng.uniform(0.01, 0.06, 64))
    d, grad, hess = geometry.approx_ellipsoid_sphere_distance_derivatives(p, r, c, rho)
    f = geometry.approx_ellipsoid_sphere_distance
    np.testing.assert_allclose(d, jax.vmap(f, in_axes=(0, None, 0, 0))(p, r, c, rho), rtol=1e-12)
    np.testing.assert_allclose(
        grad, jax.vmap(jax.grad(f), in_axes=(0, None, 0, 0))(p, r, c, rho), rtol=1e-10, atol=1e-12
    )
    np.testing.assert_allclose(
        hess, jax.vmap(jax.hessian(f), in_axes=(0, None, 0, 0))(p, r, c, rho), rtol=1e-9, atol=1e-9
    )
    # The degenerate point c = p: the distance's documented value, zero derivatives.
    d0, g0, h0 = geometry.approx_ellipsoid_sphere_distance_derivatives(p[0], r, p[0], rho[0])
    np.testing.assert_allclose(d0, f(p[0], r, p[0], rho[0]))
    assert np.all(np.asarray(g0) == 0) and np.all(np.asarray(h0) == 0)
