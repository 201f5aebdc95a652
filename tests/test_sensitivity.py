"""Sensitivities of the smooth outcome measures against central finite differences (float64).

Step sizes. The measures are smooth functions of theta = (gamma, d_safe, radius) inside
one active-set piece (jaxsafe/sensitivity.py's module docstring). Central differences err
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

from jaxsafe import sensitivity as se
from jaxsafe.scenes import point_robot as pr

STEPS = {"gamma": 1e-4, "d_safe": 1e-5, "radius": 1e-5}
# The solves stop at the first iterate that passes their KKT test (1e-7 in float64), an
# error that divided by h = 1e-5 is 1 % of a derivative: too coarse for these checks. An
# unreachable tolerance makes every solve run its whole budget, converged to ~1e-12.
FD_SOLVER = {**pr.DEMO_SOLVER_OPTIONS, "tol": 1e-15, "feas_tol": 1e-15}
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


def _value_and_jacrev(fn):
    """One compiled function returning the measures and their jacobian (FD uses its values)."""

    def both(p):
        return fn(p), jax.jacrev(fn)(p)

    return jax.jit(both)


_SAMPLER_CONFIGS = [
    # (gamma, d_safe, radius, key): corrections active at several Euler steps in each
    (0.5, 0.01, 0.06, 3),
    (0.9, 0.02, 0.065, 5),
    (0.3, 0.005, 0.06, 11),
]


def test_sampler_gradients_match_finite_differences_in_both_modes(x64):
    grads = {}
    for diff in ("implicit", "unrolled"):

        def measures(p, k, diff=diff):
            return se.sampler_measures(p, k, diff=diff, guide_iters=None, solver_options=FD_SOLVER)

        both = jax.jit(lambda p, k, f=measures: (f(p, k), jax.jacrev(f)(p, k)))  # one compile
        for gamma, d_safe, radius, seed in _SAMPLER_CONFIGS:
            key = jax.random.key(seed)
            values, g = _check(
                lambda p, key=key, both=both: both(p, key), se.make_params(gamma, d_safe, radius)
            )
            grads[diff, seed] = g
            # The configuration exercises the solver: it corrected, and d_safe matters.
            assert float(values["correction_sq"]) > 1e-3
            assert abs(float(g["predicted_clearance"].d_safe)) > 0.1
    # Both modes are exact for the converged solve: they differ by its residual only.
    for *_, seed in _SAMPLER_CONFIGS:
        for measure, g in grads["implicit", seed].items():
            for a, b in zip(g, grads["unrolled", seed][measure], strict=True):
                assert float(a) == pytest.approx(float(b), rel=1e-4, abs=1e-8)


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
    # arm (the gradient runs through the MJX rollout of the executed actions); unrolled, so
    # the derivative is that of the solver's fixed-iteration map.
    fn = _value_and_jacrev(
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
        }
    )
    values, grads = _check(fn, se.make_params(0.5, 0.01, float(setup.radius)))
    # Close to the obstacle and corrected: the margin moves the executed path.
    assert 0.0 < float(values["executed_clearance"]) < 0.05
    assert abs(float(grads["executed_clearance"].d_safe)) > 0.1
