"""Sensitivities of the smooth outcome measures against central finite differences (float64).

Step sizes. The measures are smooth functions of theta = (gamma, d_safe, radius) inside
one active-set piece (jaxsafe/bench/sensitivity.py's module docstring). Central differences err
by truncation ~h^2 |f'''| / 6 and rounding ~1e-16 |f| / h. The measures change on scales
of ~0.1 in gamma and ~1 cm in d_safe and radius, so h = 1e-4 (gamma) and h = 1e-5 m
(d_safe, radius) make the truncation ~1e-6 relative and the rounding ~1e-11, far inside
the 2 % tolerance; larger steps would risk crossing an active-set switch, smaller ones
would let the solver's convergence error (~1e-12 m in float64 after the full budget)
divided by h show.

Configurations. Each must lie inside one active-set piece, and `_check` asserts it: the
central differences at h and at h / 4 agree to 0.1 % (a switch inside the interval
shows as a disagreement of order one, since the one-sided derivatives differ there and
no tolerance would be meaningful).
The sampler runs with `guide_iters=None` (every correction at the full budget), so that
the implicit derivative is the derivative of the converged map; with the sampler's
default truncated guidance solves only the unrolled derivative is exact.

Absolute floor: derivatives that are zero in exact arithmetic (e.g. of the correction
of a chunk that needs none) are compared with an absolute 1e-7 per unit, the size of the
central difference's noise for measures of order one at these steps.
"""

import jax
import jax.numpy as jnp
import pytest

from jaxsafe.bench import demo
from jaxsafe.bench import sensitivity as se

STEPS = {"gamma": 1e-4, "d_safe": 1e-5, "radius": 1e-5}
# The solves stop at the first iterate that passes their KKT test (1e-7 in float64), an
# error that divided by h = 1e-5 is 1 % of a derivative: too coarse for these checks. An
# unreachable tolerance makes every solve run its whole budget, converged to ~1e-12. Every
# solve then counts as unconverged by design, so the fallbacks for unconverged chunks
# (SQP, and the blend towards zero motion where feasibility to 1e-15 m is not reached)
# must not run: they would replace the budget's answer, differently at each FD point.
FD_SOLVER = {**demo.DEMO_SOLVER_OPTIONS, "tol": 1e-15, "feas_tol": 1e-15, "polish": False}
REL, ABS = 0.02, 1e-7


def _check(value_and_grad, params, names=("gamma", "d_safe", "radius")):
    values, grads = value_and_grad(params)

    def central(name, h):
        up = value_and_grad(params._replace(**{name: getattr(params, name) + h}))[0]
        down = value_and_grad(params._replace(**{name: getattr(params, name) - h}))[0]
        return {m: float((up[m] - down[m]) / (2 * h)) for m in values}

    for name in names:
        fd, fd4 = central(name, STEPS[name]), central(name, STEPS[name] / 4)
        for measure in values:
            got = float(getattr(grads[measure], name))
            # Smooth on [theta - h, theta + h]: no active-set switch inside.
            assert abs(fd[measure] - fd4[measure]) <= 1e-3 * abs(fd[measure]) + ABS, (
                measure,
                name,
                fd[measure],
                fd4[measure],
            )
            assert abs(got - fd[measure]) <= REL * abs(fd[measure]) + ABS, (
                measure,
                name,
                got,
                fd[measure],
            )
    return values, grads


def _value_and_jacobian(fn, jacobian=jax.jacrev):
    """One compiled function returning the measures and their jacobian (FD uses its values)."""

    def both(p):
        return fn(p), jacobian(fn)(p)

    return jax.jit(both)


_SAMPLER_CONFIGS = [
    # (gamma, d_safe, radius, key): corrections active at several Euler steps in each
    (0.5, 0.01, 0.06, 3),
    (0.9, 0.02, 0.065, 5),
    (0.3, 0.005, 0.06, 11),
]


def test_sampler_gradients_match_finite_differences_in_both_modes(x64):
    """Implicit derivatives against central differences; unrolled ones against the implicit
    ones (both are exact for the converged solve, so they differ by its residual only):
    with the first check, that checks the unrolled ones against the differences too."""

    def measures(p, k, diff):
        return se.sampler_measures(p, k, diff=diff, guide_iters=None, solver_options=FD_SOLVER)

    # One compile per mode.
    implicit, unrolled = (
        jax.jit(lambda p, k, d=d: (measures(p, k, d), jax.jacrev(measures)(p, k, d)))
        for d in ("implicit", "unrolled")
    )
    for gamma, d_safe, radius, seed in _SAMPLER_CONFIGS:
        key = jax.random.key(seed)
        params = se.make_params(gamma, d_safe, radius)
        values, g = _check(lambda p, key=key: implicit(p, key), params)
        # The configuration exercises the solver: it corrected, and d_safe matters.
        assert float(values["correction_sq"]) > 1e-3
        assert abs(float(g["predicted_clearance"].d_safe)) > 0.1
        values_u, g_u = unrolled(params, key)
        for measure, grad in g.items():
            assert float(values_u[measure]) == pytest.approx(float(values[measure]), rel=1e-9)
            for a, b in zip(grad, g_u[measure], strict=True):
                assert float(b) == pytest.approx(float(a), rel=1e-4, abs=1e-8)


# Episodes switch active sets often: of 9 candidates ((0.6, 0.015), (0.5, 0.01),
# (0.8, 0.02) x keys 1, 2, 4), 5 had a switch within +-1e-4 of gamma (the h / 4 check
# failed, some by orders of magnitude: a correction starting to bind one replan earlier
# moves everything after it). These two passed it with ~1e-6 relative agreement.
_EPISODE_CONFIGS = [(0.6, 0.015, 4), (0.8, 0.02, 2)]


def test_episode_gradients_match_finite_differences(x64):
    both = jax.jit(
        lambda p, k: (
            se.episode_measures(p, k, num_replans=3, guide_iters=None, solver_options=FD_SOLVER),
            jax.jacrev(
                lambda q: se.episode_measures(
                    q, k, num_replans=3, guide_iters=None, solver_options=FD_SOLVER
                )
            )(p),
        )
    )
    for gamma, d_safe, seed in _EPISODE_CONFIGS:
        key = jax.random.key(seed)
        values, _ = _check(
            lambda p, key=key: both(p, key),
            se.make_params(gamma, d_safe, 0.06),
            names=("gamma", "d_safe"),
        )
        assert all(jnp.isfinite(v) for v in values.values())
        assert float(values["progress"]) > 0.3  # the robot moved past the box's front


@pytest.mark.slow
def test_mjx_rollout_gradients_match_finite_differences(x64):
    import jaxsafe.scenes as scenes

    setup = se.tabletop_setup(scenes.make("spatial_1_level_I"), dtype=jnp.float64)
    # One compiled function: a replan guarded by the single integrator, executed on the MJX
    # arm (the derivative runs through the MJX rollout of the executed actions); unrolled, so
    # the derivative is that of the solver's fixed-iteration map. Forward mode: three
    # parameters, and it compiles in half the time of reverse mode through the rollout
    # (whose reverse-mode rules tests/test_mjx_predictor.py checks against differences).
    fn = _value_and_jacobian(
        lambda p: {
            k: v
            for k, v in se.tabletop_measures(
                p,
                jax.random.key(0),
                setup,
                num_replans=1,
                execute=3,
                horizon=3,
                num_steps=2,
                diff="unrolled",
                guard="single_integrator",
            ).items()
            if k in ("executed_clearance", "final_distance", "predicted_clearance")
        },
        jacobian=jax.jacfwd,
    )
    values, grads = _check(fn, se.make_params(0.5, 0.01, float(setup.radius)))
    # Close to the obstacle and corrected: the margin moves the executed path.
    assert 0.0 < float(values["executed_clearance"]) < 0.05
    assert abs(float(grads["executed_clearance"].d_safe)) > 0.1


# ----------------------------------------------------------------------------- random scenes

# The paper's family (issue 18): the single integrator (0.01 m per unit per step), H = 10,
# d = 7, N = 10 Euler steps of a field that flows the noise straight to a target chunk
# heading into the first of K = 1-3 spheres (the others scattered along its path), p0
# outside every margin; gamma and d_safe drawn per scene. Drawn, not picked: every draw of
# the generator is used.
_H, _D, _N, _K = 10, 7, 10, 3
_SEMI_AXES = jnp.asarray([0.06, 0.12, 0.11])


def _random_scenes(n, seed):
    import numpy as np

    semi = np.asarray(_SEMI_AXES)
    rng = np.random.default_rng(seed)
    rows = []
    while len(rows) < n:
        gamma, d_safe = rng.uniform(0.2, 0.95), rng.uniform(0.005, 0.05)
        k = int(rng.integers(1, _K + 1))
        p0 = rng.uniform(-0.3, 0.3, 3)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        speed = rng.uniform(0.5, 2.0)
        target = rng.normal(0.0, 0.3, (_H, _D))
        target[:, :3] = speed * u + rng.normal(0.0, 0.15 * speed, (_H, 3))
        path = p0 + 0.01 * np.cumsum(target[:, :3], axis=0)
        radii = rng.uniform(0.02, 0.06, k)
        centers = np.empty((k, 3))
        extent = 1.0 / np.linalg.norm(u / semi)
        centers[0] = p0 + (extent + radii[0] + d_safe + rng.uniform(0.005, 0.06)) * u
        centers[0] += rng.normal(0.0, 0.01, 3)
        for i in range(1, k):
            centers[i] = path[rng.integers(_H)] + rng.normal(0.0, 0.08, 3)
        v = centers - p0  # the paper's approximate ellipsoid distance at p0
        dist = np.linalg.norm(v, axis=1) * (1 - 1 / np.linalg.norm(v / semi, axis=1)) - radii
        if np.min(dist) - d_safe <= 1e-3:
            continue  # p0 inside a margin: not a scene of the family
        pad = np.tile(p0 + 100.0, (_K - k, 1))  # far spheres: one program for every K
        rows.append(
            (
                target,
                p0,
                np.concatenate([centers, pad]),
                np.concatenate([radii, np.full(_K - k, 0.01)]),
                np.asarray([gamma, d_safe]),
            )
        )
    return [jnp.asarray(np.stack(col), jnp.float64) for col in zip(*rows, strict=True)]


def _flow(x, tau, target):
    """The straight flow from the noise to `target`: x_tau = tau noise + (1 - tau) target."""
    return (x - target) / tau


def _squared_correction(theta, key, target, p0, centers, radii, *, return_converged=False):
    """||delta||^2 summed over the draw's corrections (`se.correction_sq`), theta = (gamma,
    d_safe (m)); built on `jaxsafe.sample` with its default solver."""
    import jaxsafe

    config = jaxsafe.SafetyConfig(semi_axes=_SEMI_AXES, gamma=theta[0], d_safe=theta[1])
    s = jaxsafe.sample(
        _flow,
        key,
        target,
        p0,
        jaxsafe.Spheres(centers, radii),
        config,
        jaxsafe.SingleIntegrator(),
        method="trajectory",
        num_steps=_N,
        horizon=_H,
        action_dim=_D,
        return_trace=True,
    )
    values = {"correction_sq": se.correction_sq(s.trace, _flow, target)}
    return (values, se.draw_converged(s)) if return_converged else values


@pytest.mark.slow
def test_random_scene_gradients_match_finite_differences_where_converged(x64):
    n = 24
    target, p0, centers, radii, theta = _random_scenes(n, seed=2026)
    keys = jax.random.split(jax.random.key(7), n)
    scene = (target, p0, centers, radii)

    per = jax.jit(jax.vmap(lambda th, k, *sc: se.sensitivities(_squared_correction, th, k, *sc)))(
        theta, keys, *scene
    )
    value = jax.jit(jax.vmap(lambda th, k, *sc: _squared_correction(th, k, *sc)["correction_sq"]))

    # Central differences at h and h / 4 for both parameters, all draws in one call.
    steps = jnp.asarray([1e-4, 1e-5])  # gamma, d_safe (m): as STEPS above
    shifts = []
    for i in range(2):
        for h in (steps[i], steps[i] / 4):
            e = jnp.zeros(2).at[i].set(h)
            shifts += [e, -e]
    thetas = jnp.concatenate([theta + s[None, :] for s in shifts])
    tiled = [jnp.tile(a, (len(shifts),) + (1,) * (a.ndim - 1)) for a in scene]
    vals = value(thetas, jnp.tile(keys, (len(shifts),)), *tiled)
    vals = vals.reshape(len(shifts), n)
    grads = per.grads["correction_sq"]  # (n, 2)
    converged = per.converged
    checked = 0
    for i in range(2):
        up, down, up4, down4 = vals[4 * i : 4 * i + 4]
        fd = (up - down) / (2 * steps[i])
        fd4 = (up4 - down4) / (2 * steps[i] / 4)
        for j in range(n):
            smooth = abs(float(fd[j] - fd4[j])) <= 1e-3 * abs(float(fd[j])) + ABS
            if not (bool(converged[j]) and smooth):
                continue
            checked += 1
            got = float(grads[j, i])
            assert abs(got - float(fd[j])) <= REL * abs(float(fd[j])) + ABS, (j, i, got, fd[j])
    # Not vacuous: most draws converged and were checked, and some corrected.
    assert int(jnp.sum(converged)) >= n // 2, converged
    assert checked >= n // 2, checked
    assert float(jnp.max(per.values["correction_sq"])) > 1e-3


def test_mean_sensitivities_average_converged_draws_and_count_the_rest():
    """`mean_sensitivities` on a measure whose convergence flag is known: the means are over
    the flagged draws, the rest are counted, and no converged draw gives NaN."""

    def measure(theta, key, flag, *, return_converged=False):
        x = jax.random.normal(key, ())
        values = {"m": theta[0] ** 2 * x + theta[1] * x**2}
        return (values, flag) if return_converged else values

    theta = jnp.asarray([0.5, 0.02])
    keys = jax.random.split(jax.random.key(0), 5)
    flags = jnp.asarray([True, False, True, True, False])
    out = se.mean_sensitivities(measure, theta, keys, flags)
    x = jax.vmap(lambda k: jax.random.normal(k, ()))(keys)
    kept = x[flags]
    assert int(out.excluded) == 2 and out.converged.tolist() == flags.tolist()
    assert float(out.values["m"]) == pytest.approx(float(jnp.mean(0.25 * kept + 0.02 * kept**2)))
    grad = out.grads["m"]
    assert float(grad[0]) == pytest.approx(float(jnp.mean(2 * 0.5 * kept)))
    assert float(grad[1]) == pytest.approx(float(jnp.mean(kept**2)))
    none = se.mean_sensitivities(measure, theta, keys, jnp.zeros(5, bool))
    assert int(none.excluded) == 5 and bool(jnp.isnan(none.values["m"]))
