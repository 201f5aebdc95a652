"""How wrong is the paper's approximate ellipsoid-to-sphere distance?

For the paper's end-effector ellipsoid r = (0.06, 0.12, 0.11) m and sphere obstacles of
radius 0.02-0.08 m, this script compares eqs. 4-6 with the exact signed distance
(`jaxsafe.ellipsoid_sphere_distance`) where it matters for safety: at contact. For every
direction u from the ellipsoid centre it places the sphere centre on the ray along u

  * at exact contact (exact distance = 0): the approximation's value there is how much
    clearance it claims that does not exist ("over-statement at contact"), and
  * where the approximation reports contact (approx = 0): the exact distance there is the
    penetration the approximation would accept.

The error approx - exact = ||c - p|| - extent(u) - sd(c - p) does not depend on the sphere
radius except through where contact happens. Along a ray it grows with distance, towards
h(u) - extent(u) (h the ellipsoid's support function), so larger spheres, whose centres
touch further out, see more of it.

Writes benchmarks/results/geometry_error.{json,md,png}.

    python benchmarks/geometry_error.py [--n-azimuth 181 --n-elevation 91]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS, write_results  # noqa: E402

from jaxsafe import geometry  # noqa: E402

SEMI_AXES = np.array([0.06, 0.12, 0.11])
RADII = (0.02, 0.04, 0.06, 0.08)
D_SAFE = 0.01  # the paper's margin: an over-statement above it eats the whole margin


def _directions(n_az: int, n_el: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    az = np.linspace(-np.pi, np.pi, n_az)
    el = np.linspace(-np.pi / 2, np.pi / 2, n_el)
    a, e = np.meshgrid(az, el)
    u = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    return az, el, u


def _ray_root(fn, u, radius, lo, hi, steps=80):
    """s in [lo, hi] with fn(s u, radius) = 0 by bisection (fn increases along the ray)."""

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        up = fn(mid * u, radius) > 0
        return jnp.where(up, lo, mid), jnp.where(up, mid, hi)

    lo, hi = jax.lax.fori_loop(0, steps, body, (lo, hi))
    return 0.5 * (lo + hi)


def _per_direction(u, radius):
    r = jnp.asarray(SEMI_AXES)
    zero = jnp.zeros(3)

    def exact(c, rad):
        return geometry.ellipsoid_sphere_distance(zero, r, c, rad)

    def approx(c, rad):
        return geometry.approx_ellipsoid_sphere_distance(zero, r, c, rad)

    hi = jnp.max(r) + radius + 0.1
    s_contact = _ray_root(exact, u, radius, 0.0, hi)
    over_statement = approx(s_contact * u, radius)  # exact is 0 there
    s_claim = _ray_root(approx, u, radius, 0.0, hi)
    accepted_penetration = -exact(s_claim * u, radius)
    return over_statement, accepted_penetration, s_contact


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-azimuth", type=int, default=181)
    parser.add_argument("--n-elevation", type=int, default=91)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    az, el, u = _directions(args.n_azimuth, args.n_elevation)
    flat = jnp.asarray(u.reshape(-1, 3))
    fn = jax.jit(jax.vmap(_per_direction, in_axes=(0, None)))
    # Area weights on the sphere of directions: cos(elevation).
    weights = np.broadcast_to(np.cos(el)[:, None], u.shape[:2]).reshape(-1)
    weights = weights / weights.sum()

    summary, maps = {}, {}
    for radius in RADII:
        over, pen, _ = (np.asarray(x) for x in fn(flat, radius))
        i = int(np.argmax(over))
        summary[f"{radius:.2f}"] = {
            "max_over_statement_m": float(over.max()),
            "mean_over_statement_m": float(np.sum(weights * over)),
            "min_over_statement_m": float(over.min()),
            "max_accepted_penetration_m": float(pen.max()),
            "share_of_directions_over_d_safe": float(np.sum(weights * (over > D_SAFE))),
            "worst_direction_unit_vector": [float(v) for v in flat[i]],
        }
        maps[radius] = over.reshape(u.shape[:2])

    # Planar slice: the error field approx - exact in the x-y plane (z = 0), radius-free.
    xs = np.linspace(-0.3, 0.3, 241)
    gx, gy = np.meshgrid(xs, xs)
    pts = jnp.asarray(np.stack([gx, gy, np.zeros_like(gx)], -1).reshape(-1, 3))
    r = jnp.asarray(SEMI_AXES)

    def err(c):
        z = jnp.zeros(3)
        return geometry.approx_ellipsoid_sphere_distance(
            z, r, c, 0.0
        ) - geometry.ellipsoid_sphere_distance(z, r, c, 0.0)

    slice_err = np.asarray(jax.jit(jax.vmap(err))(pts)).reshape(gx.shape)
    outside = (gx / SEMI_AXES[0]) ** 2 + (gy / SEMI_AXES[1]) ** 2 >= 1

    _plot(args.out / "geometry_error.png", az, el, maps, xs, slice_err, outside)

    rows = [
        "| obstacle radius (m) | max over-statement at contact (mm) | mean (mm) "
        "| max accepted penetration (mm) | directions with over-statement > d_safe |",
        "| --- | --- | --- | --- | --- |",
    ]
    for key, s in summary.items():
        rows.append(
            f"| {key} | {1e3 * s['max_over_statement_m']:.2f} | "
            f"{1e3 * s['mean_over_statement_m']:.2f} | "
            f"{1e3 * s['max_accepted_penetration_m']:.2f} | "
            f"{100 * s['share_of_directions_over_d_safe']:.1f} % |"
        )
    table = "\n".join(rows)
    write_results(
        "geometry_error",
        {
            "semi_axes_m": SEMI_AXES.tolist(),
            "d_safe_m": D_SAFE,
            "grid": {"n_azimuth": args.n_azimuth, "n_elevation": args.n_elevation},
            "by_radius": summary,
            "xy_slice_max_error_outside_m": float(slice_err[outside].max()),
            "xy_slice_min_error_outside_m": float(slice_err[outside].min()),
        },
        table,
        args.out,
    )
    print(table)


def _plot(path, az, el, maps, xs, slice_err, outside):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(maps) + 1, figsize=(4.2 * (len(maps) + 1), 3.6))
    vmax = 1e3 * max(m.max() for m in maps.values())
    for ax, (radius, m) in zip(axes[:-1], maps.items(), strict=True):
        im = ax.imshow(
            1e3 * m,
            origin="lower",
            aspect="auto",
            extent=[np.degrees(az[0]), np.degrees(az[-1]), np.degrees(el[0]), np.degrees(el[-1])],
            cmap="magma",
            vmin=0,
            vmax=vmax,
        )
        ax.contour(
            np.degrees(az),
            np.degrees(el),
            1e3 * m,
            levels=[1e3 * D_SAFE],
            colors="cyan",
            linewidths=1,
        )
        ax.set_title(f"sphere radius {radius * 100:.0f} cm")
        ax.set_xlabel("azimuth (deg)")
    axes[0].set_ylabel("elevation (deg)")
    fig.colorbar(im, ax=axes[:-1], label="clearance over-stated at contact (mm)", shrink=0.85)
    ax = axes[-1]
    shown = np.where(outside, 1e3 * slice_err, np.nan)
    im2 = ax.imshow(
        shown,
        origin="lower",
        extent=[xs[0], xs[-1], xs[0], xs[-1]],
        cmap="magma",
        vmin=0,
    )
    t = np.linspace(0, 2 * np.pi, 200)
    ax.plot(SEMI_AXES[0] * np.cos(t), SEMI_AXES[1] * np.sin(t), "w-", lw=1)
    ax.set_title("approx - exact, z = 0 plane")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.colorbar(im2, ax=ax, label="mm", shrink=0.85)
    fig.suptitle(
        "Paper's ellipsoid distance vs exact, ellipsoid (0.06, 0.12, 0.11) m; "
        "cyan: over-statement = d_safe (1 cm)"
    )
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
