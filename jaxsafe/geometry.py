"""Signed distances between the guarded end effector and obstacles.

Notation (single sample; batch with `jax.vmap`):
  p       (3,)   end-effector centre, metres, world frame
  r       (3,)   semi-axes of the axis-aligned end-effector ellipsoid, metres
  c       (3,)   sphere obstacle centre, metres;  rho: () its radius, metres
  K              number of obstacles; `Spheres.centers` (K, 3), `Spheres.radii` (K,)

Positive distances mean separation, negative mean penetration.

Two ellipsoid-to-sphere distances live here:
  * `approx_ellipsoid_sphere_distance`, the paper's eqs. 4-6. With q = (c - p) / r, the
    paper's  d = ||c - p_surf|| sign(||q|| - 1) - rho  simplifies exactly to
    d = ||c - p|| - ||c - p|| / ||q|| - rho: the gap along the ray from p towards c between
    the ellipsoid surface and c. That closed form is smooth everywhere but at c = p.
  * `ellipsoid_sphere_distance`, the exact one: the signed distance from c to the
    ellipsoid surface (closest point by safeguarded Newton on the standard 1-D root,
    Eberly's parametrisation), minus rho.
Outside the ellipsoid the approximation measures to a surface point that is generally not
the closest one, so it can only over-state clearance (approx >= exact); along the
principal axes the two agree.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxsafe import _checks, _pytree

__all__ = [
    "Spheres",
    "approx_ellipsoid_sphere_distance",
    "approx_ellipsoid_sphere_distance_derivatives",
    "ellipsoid_sphere_distance",
    "point_ellipsoid_signed_distance",
    "point_segment_distance",
    "capsule_sphere_distance",
    "box_sphere_distance",
]

# Newton iterations for the exact closest point. The safeguarded iteration halves the
# bracket at worst, so 64 steps resolve the root to float64 resolution from any start.
_NEWTON_STEPS = 64


@dataclasses.dataclass(frozen=True)
class Spheres:
    """K sphere obstacles.

    Attributes:
      centers: (K, 3) centres in metres.
      radii: (K,) radii in metres, > 0.

    A pytree (both fields are array leaves), so obstacles can be traced, vmapped and
    differentiated. K = 0 is allowed: nothing to avoid.
    """

    centers: jax.Array
    radii: jax.Array

    def __post_init__(self):
        object.__setattr__(self, "centers", _checks.as_float_array(self.centers))
        object.__setattr__(self, "radii", _checks.as_float_array(self.radii))
        if _checks.is_concrete(self.centers) and _checks.is_concrete(self.radii):
            centers = _checks.check_shape("Spheres.centers", self.centers, (None, 3))
            _checks.check_finite("Spheres.centers", centers)
            _checks.check_shape("Spheres.radii", self.radii, (centers.shape[0],))
            _checks.check_range("Spheres.radii", self.radii, low=0.0, low_inclusive=False)

    @property
    def num(self) -> int:
        """Number of obstacles K."""
        return self.radii.shape[-1]


_pytree.register(Spheres, ["centers", "radii"])


def approx_ellipsoid_sphere_distance(
    p: jax.Array, semi_axes: jax.Array, center: jax.Array, radius: jax.Array
) -> jax.Array:
    """The paper's approximate signed distance (eqs. 4-6), metres.

    Args:
      p: (3,) ellipsoid centre. semi_axes: (3,) > 0. center: (3,) sphere centre.
      radius: () sphere radius.
    Returns:
      () signed distance. At c = p (a direction-less point) it returns the exact value
      -min(r) - rho with a zero gradient, so values and gradients are finite everywhere.
    """
    v = center - p
    return _approx_distance_by_component(
        [v[..., i] for i in range(3)], [semi_axes[..., i] for i in range(3)], radius
    )


def _approx_distance_by_component(v, semi_axes, radius):
    """d = s - s / t - rho with s = ||v||, t = ||v / r|| (the ellipsoid's extent along the
    ray is s / t), from the components of v = c - p; at v = 0 the shortest axis's extent,
    -min(r) - rho. Explicit sums over the three components: under vmap a reduction over a
    trailing axis of 3 ran about 5x slower on XLA's CPU backend (barrier values at batch
    1024: 0.66 against 0.13 us per chunk)."""
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    at_centre = sq <= 0
    t2 = sum(v[i] * v[i] / (semi_axes[i] * semi_axes[i]) for i in range(3))
    s = jnp.sqrt(jnp.where(at_centre, 1.0, sq))
    t = jnp.sqrt(jnp.where(at_centre, 1.0, t2))
    shortest = jnp.minimum(jnp.minimum(semi_axes[0], semi_axes[1]), semi_axes[2])
    return jnp.where(at_centre, -shortest, s - s / t) - radius


def approx_ellipsoid_sphere_distance_derivatives(
    p: jax.Array, semi_axes: jax.Array, center: jax.Array, radius: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`approx_ellipsoid_sphere_distance` with its gradient and Hessian in p, in closed form.

    With v = c - p, s = ||v||, t = ||v / r||, u = v / r^2 and d = s - s / t - rho:
      grad_p d = -((1 - 1/t) v / s + s u / t^3)
      hess_p d = (1 - 1/t)(I - v v^T / s^2) / s + (v u^T + u v^T) / (s t^3)
                 + s diag(1 / r^2) / t^3 - 3 s u u^T / t^5
    (about five times cheaper than nested forward-mode autodiff under vmap, which the
    interior-point solver needs at every point and obstacle in every iteration).

    Args:
      p: (..., 3) ellipsoid centres. semi_axes: (3,) > 0. center: (..., 3) sphere centres.
      radius: (...) sphere radii. Leading axes broadcast.
    Returns:
      d (...), metres; grad (..., 3), dimensionless; hess (..., 3, 3), per metre. At c = p
      the value of `approx_ellipsoid_sphere_distance` with zero derivatives.
    """
    v = center - p
    d, grad, hess = approx_distance_derivatives_by_component(
        [v[..., i] for i in range(3)], [semi_axes[i] for i in range(3)], radius
    )
    return d, jnp.stack(grad, axis=-1), jnp.stack([jnp.stack(row, -1) for row in hess], -2)


def approx_distance_derivatives_by_component(v, semi_axes, radius):
    """The closed form of `approx_ellipsoid_sphere_distance_derivatives`, component by
    component: v = c - p and semi_axes as lists of three arrays (any broadcastable
    shapes), radius an array. Returns d, grad (a list of 3) and hess (3 lists of 3).

    Every operation is elementwise over the arrays, with no reduction over a length-3 axis:
    XLA's CPU backend vectorises that over long batch axes, where sums over a trailing
    axis of 3 ran several times slower (measured in `jaxsafe._interior`).
    """
    inv_r2 = [1.0 / (r * r) for r in semi_axes]
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    at_centre = sq <= 0
    s = jnp.sqrt(jnp.where(at_centre, 1.0, sq))
    t2 = v[0] * v[0] * inv_r2[0] + v[1] * v[1] * inv_r2[1] + v[2] * v[2] * inv_r2[2]
    t = jnp.sqrt(jnp.where(at_centre, 1.0, t2))
    u = [v[i] * inv_r2[i] for i in range(3)]
    one_minus = 1.0 - 1.0 / t
    t3 = t * t * t
    shortest = jnp.minimum(jnp.minimum(semi_axes[0], semi_axes[1]), semi_axes[2])
    d = jnp.where(at_centre, -shortest, s - s / t) - radius
    a = one_minus / s
    b = 1.0 / (s * t3)
    e = s / t3
    f = 3.0 * s / (t3 * t * t)
    keep = ~at_centre
    grad = [jnp.where(keep, -(a * v[i] + e * u[i]), 0.0) for i in range(3)]
    hess = [[None] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(i + 1):
            h = -a * v[i] * v[j] / (s * s) + b * (v[i] * u[j] + u[i] * v[j]) - f * u[i] * u[j]
            if i == j:
                h = h + a + e * inv_r2[i]
            hess[i][j] = hess[j][i] = jnp.where(keep, h, 0.0)
    return d, grad, hess


def _closest_root(y: jax.Array, r: jax.Array) -> jax.Array:
    """Root of F(t) = sum((r y / (t + r^2))^2) - 1 on (-min r^2, inf), for y > 0.

    Solved for u = t + min(r)^2, the distance from the pole, so that roots next to the
    pole (points near a symmetry plane, inside) keep their relative precision in float32.
    F is strictly decreasing and convex in u > 0. The bracket starts at
    lo = max_i(r_i y_i - r_i^2) + min(r)^2 (F >= 0 there) and hi = max(r) ||y|| + min(r)^2
    (F <= 0); a Newton step that leaves the bracket is replaced by bisection. Returns u.
    """
    shift = r * r - jnp.min(r) ** 2  # t + r_i^2 = u + shift_i
    ry = r * y

    def f_and_df(u):
        w = ry / (u + shift)
        return jnp.sum(w * w) - 1.0, -2.0 * jnp.sum(w * w / (u + shift))

    lo = jnp.max(ry - shift)
    hi = jnp.maximum(jnp.max(r) * jnp.linalg.norm(y) + jnp.min(r) ** 2, lo)

    def step(carry, _):
        u, lo, hi = carry
        f, df = f_and_df(u)
        lo = jnp.where(f > 0, u, lo)
        hi = jnp.where(f <= 0, u, hi)
        newton = u - f / jnp.where(df < 0, df, -1.0)
        inside = (newton > lo) & (newton < hi)
        return (jnp.where(inside, newton, 0.5 * (lo + hi)), lo, hi), None

    (u, _, _), _ = jax.lax.scan(step, (lo, lo, hi), None, length=_NEWTON_STEPS)
    return u


def point_ellipsoid_signed_distance(point: jax.Array, semi_axes: jax.Array) -> jax.Array:
    """Exact signed distance (metres) from `point` (3,) to the ellipsoid surface.

    The ellipsoid is centred at the origin, axis-aligned, with semi-axes (3,). The closest
    surface point is x_i = r_i^2 y_i / (t + r_i^2) with t the root of `_closest_root`,
    and y - x = t y / (t + r^2), so the signed distance is t ||y / (t + r^2)||: smooth
    through the surface (t = 0). The root is found without gradients and then refined by
    one differentiable Newton step, which gives exactly the implicit-function derivative.
    """
    # Symmetry: solve in the first octant. A component exactly on a symmetry plane is
    # nudged off it by a relative 1e-6 so the root stays strictly right of the pole.
    eps = 1e-6 * jnp.min(semi_axes)
    y = jnp.maximum(jnp.abs(point), eps)
    r = semi_axes
    u_star = jax.lax.stop_gradient(
        _closest_root(jax.lax.stop_gradient(y), jax.lax.stop_gradient(r))
    )
    shift = r * r - jnp.min(r) ** 2
    w = r * y / (u_star + shift)
    f = jnp.sum(w * w) - 1.0
    df = -2.0 * jnp.sum(w * w / (u_star + shift))
    u = u_star - f / df
    t = u - jnp.min(r) ** 2
    return t * jnp.linalg.norm(y / (u + shift))


def ellipsoid_sphere_distance(
    p: jax.Array, semi_axes: jax.Array, center: jax.Array, radius: jax.Array
) -> jax.Array:
    """Exact signed distance (metres) between an axis-aligned ellipsoid at `p` and a sphere.

    Separated: the gap between the bodies. Overlapping: the sphere centre's signed distance
    to the ellipsoid surface minus the radius (a penetration measure, negative).
    Arguments as in `approx_ellipsoid_sphere_distance`.
    """
    return point_ellipsoid_signed_distance(center - p, semi_axes) - radius


# ----------------------------------------------------------------------------- capsules
# Whole-arm barriers: each arm link is a capsule (segment a-b, radius r), obstacles are
# spheres. Distances come from geom poses, never from MJX contact distances (those are
# constant once boxes separate, so their gradient is zero).


def point_segment_distance(point: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Distance (metres) from `point` (3,) to the segment from `a` (3,) to `b` (3,).

    The closest point is a + t (b - a) with t = clip(<point - a, b - a> / |b - a|^2, 0, 1)
    (a degenerate segment, a = b, is the point a). Values and gradients are finite
    everywhere: where the point lies exactly on the segment the distance is 0 and its
    gradient is set to 0 (the direction is undefined there).
    """
    ab = b - a
    denom = jnp.sum(ab * ab)
    degenerate = denom <= 0
    t = jnp.sum((point - a) * ab) / jnp.where(degenerate, 1.0, denom)
    t = jnp.where(degenerate, 0.0, jnp.clip(t, 0.0, 1.0))
    diff = point - (a + t * ab)
    sq = jnp.sum(diff * diff)
    on = sq <= 0
    return jnp.where(on, 0.0, jnp.sqrt(jnp.where(on, 1.0, sq)))


def capsule_sphere_distance(
    a: jax.Array, b: jax.Array, radius: jax.Array, center: jax.Array, sphere_radius: jax.Array
) -> jax.Array:
    """Signed distance (metres) between a capsule (segment a-b (3,) each, radius ()) and a
    sphere (centre (3,), radius ()). Exact when separated; when overlapping, minus the
    penetration depth along the closest-point direction. A sphere is a capsule with a = b.
    """
    return point_segment_distance(center, a, b) - radius - sphere_radius


def box_sphere_distance(
    box_center: jax.Array,
    box_rot: jax.Array,
    half: jax.Array,
    center: jax.Array,
    sphere_radius: jax.Array,
) -> jax.Array:
    """Signed distance (metres) between an oriented box and a sphere.

    The box: centre (3,), rotation (3, 3) whose columns are its axes in the world frame,
    half-sizes (3,) along them (zeros: the point `box_center`). The sphere: centre (3,),
    radius (). With q = R^T (c - box_center) the sphere's centre in the box frame and
    e = |q| - half, the box's signed distance field is ||max(e, 0)|| + min(max_i e_i, 0):
    exact outside (the distance to the closest point clip(q, -half, half)) and minus the
    depth to the nearest face inside. The sphere's radius is subtracted. Continuous with
    a continuous gradient outside the box; where c lies on the surface the outside norm's
    gradient is set to 0 (its direction is undefined there).
    """
    q = box_rot.T @ (center - box_center)
    e = jnp.abs(q) - half
    out = jnp.maximum(e, 0.0)
    sq = jnp.sum(out * out)
    on = sq <= 0
    outside = jnp.where(on, 0.0, jnp.sqrt(jnp.where(on, 1.0, sq)))
    return outside + jnp.minimum(jnp.max(e), 0.0) - sphere_radius
