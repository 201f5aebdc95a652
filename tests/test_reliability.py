"""Reliability (issue 8): bad input raises early, bad samples are flagged and never touch
their neighbours, the solver's invariants hold on random instances, float32 agrees with
float64, and a sharded batch gives the same bits as one device.

References: scipy SLSQP and the numpy residuals of `benchmarks/solver_vs_slsqp.py`
(independent of the code under test), and exact arithmetic identities (power-of-two
scaling). Every tolerance is derived where it is used.
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe import sampler
from jaxsafe.dynamics import MeanStdNormalizer
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.solvers import Status

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))

H, D, N = 10, 7, 10
EPS32 = float(np.finfo(np.float32).eps)
P0 = jnp.zeros(3)
OBSTACLES = jaxsafe.Spheres([[0.16, 0.0, 0.0], [0.0, 0.3, 0.05]], [0.04, 0.05])
CONFIG = jaxsafe.SafetyConfig()
PREDICTOR = jaxsafe.SingleIntegrator()
NO_OBSTACLES = jaxsafe.Spheres(np.zeros((0, 3)), np.zeros(0))


def _field(x, tau, obs):
    """The exact flow to two straight chunks (+x at speed obs[0], +y at speed 1)."""
    means = jnp.zeros((2, H, D), x.dtype).at[0, :, 0].set(obs[0]).at[1, :, 1].set(1.0)
    mix = GaussianMixture(
        means, jnp.asarray([0.2, 0.3], x.dtype), jnp.log(jnp.asarray([0.6, 0.4], x.dtype))
    )
    return gaussian_mixture_velocity(x, tau, mix)


OBS = jnp.asarray([1.5, 0.0, 0.0])
SETTINGS = dict(deadline=None, derandomize=True, database=None)


# ----------------------------------------------------------------------------------------
# 1. Eager validation: the argument, the value and what was expected.


def _correct_args():
    return dict(
        actions=jnp.full((H, D), 0.5),
        p0=P0,
        obstacles=OBSTACLES,
        config=CONFIG,
        predictor=PREDICTOR,
    )


# (change to the call, words the message must contain: the argument, the value, the
# expectation).
CORRECT_CASES = {
    "actions 2 dims": (dict(actions=jnp.zeros((H, 2))), ["actions", "(10, 2)", "d >= 3"]),
    "actions 3-d": (dict(actions=jnp.zeros((1, H, D))), ["actions", "(1, 10, 7)", "(H, d)"]),
    "actions empty": (dict(actions=jnp.zeros((0, D))), ["actions", "(0, 7)", "H >= 1"]),
    "actions int": (dict(actions=jnp.zeros((H, D), jnp.int32)), ["actions", "int32", "floating"]),
    "p0 shape": (dict(p0=jnp.zeros(4)), ["p0", "(4,)", "(3,)"]),
    "method": (dict(method="newton"), ["method", "'newton'", "'sqp'"]),
    "mode": (dict(mode="sideways"), ["mode", "'sideways'", "'trajectory'"]),
    "diff": (dict(diff="magic"), ["diff", "'magic'", "'implicit'"]),
    "max_iters 0": (dict(max_iters=0), ["max_iters", "0", "positive int"]),
    "max_iters float": (dict(max_iters=2.5), ["max_iters", "2.5", "positive int"]),
    "inner_iters": (dict(inner_iters=0), ["inner_iters", "0", "positive int"]),
    "qp_iters": (dict(qp_iters=(0, 0)), ["qp_iters", "(0, 0)", "not both 0"]),
    "bound negative": (dict(action_bound=-1.0), ["action_bound", "-1", "(0, inf]"]),
    "bound zero": (dict(action_bound=0.0), ["action_bound", "0", "(0, inf]"]),
    "bound nan": (dict(action_bound=np.nan), ["action_bound", "nan", "finite"]),
    "bound shape": (dict(action_bound=np.ones(2)), ["action_bound", "(2,)", "shape (3,)"]),
    "init type": (dict(init=jnp.zeros((H, 3))), ["init", "ArrayImpl", "Correction"]),
    "obstacles type": (dict(obstacles=[[0.1, 0, 0]]), ["obstacles", "list", "Spheres"]),
}

# Gaps in `solvers._validate` (not this file's to edit); strict, so they fail loudly
# once fixed. The change needed is in the final report of issue 8's work:
#   _checks.check_type("config", config, barriers.SafetyConfig, "jaxsafe.SafetyConfig")
#   _checks.check_finite_tree("p0", p0)
#   _checks.check_predictor_output(predictor, *actions.shape, actions.dtype, p0)
CORRECT_GAPS = {
    "config type": (dict(config={"gamma": 0.5}), ["config", "dict", "SafetyConfig"]),
    "p0 nan": (dict(p0=jnp.asarray([np.nan, 0.0, 0.0])), ["p0", "nan", "finite"]),
    "predictor output": (
        dict(predictor=lambda a, p: jnp.zeros((H, 3))),
        ["predictor", "(10, 3)", "(H+1, 3) = (11, 3)"],
    ),
}


def _raises_naming(fn, words):
    with pytest.raises(ValueError) as info:
        fn()
    message = str(info.value)
    for word in words:
        assert word in message, f"{word!r} not in {message!r}"


@pytest.mark.parametrize("case", sorted(CORRECT_CASES))
def test_correct_rejects_bad_input(case):
    change, words = CORRECT_CASES[case]
    args = _correct_args()
    options = {k: v for k, v in change.items() if k not in args}
    args.update({k: v for k, v in change.items() if k in args})
    _raises_naming(jax.jit(lambda: jaxsafe.correct(**args, **options)), words)


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(c, marks=pytest.mark.xfail(strict=True, reason="solvers._validate gap"))
        for c in sorted(CORRECT_GAPS)
    ],
)
def test_correct_rejects_bad_input_gaps(case):
    change, words = CORRECT_GAPS[case]
    args = _correct_args()
    args.update(change)
    # Under jit the closed-over arguments are still concrete, so the eager checks see them,
    # and a missed check costs one compilation instead of op-by-op dispatch.
    _raises_naming(jax.jit(lambda: jaxsafe.correct(**args)), words)


# Constructors validate what `correct` and `sample` receive as obstacles and configs.
CONSTRUCTOR_CASES = {
    "radius zero": (
        lambda: jaxsafe.Spheres([[0.1, 0, 0]], [0.0]),
        ["Spheres.radii", "0.", "(0, inf]"],
    ),
    "radius negative": (
        lambda: jaxsafe.Spheres([[0.1, 0, 0]], [-0.03]),
        ["Spheres.radii", "-0.03", "(0, inf]"],
    ),
    "radius nan": (
        lambda: jaxsafe.Spheres([[0.1, 0, 0]], [np.nan]),
        ["Spheres.radii", "nan", "finite"],
    ),
    "radii count": (
        lambda: jaxsafe.Spheres([[0.1, 0, 0]], [0.1, 0.2]),
        ["Spheres.radii", "(2,)", "(1,)"],
    ),
    "centre inf": (
        lambda: jaxsafe.Spheres([[np.inf, 0, 0]], [0.1]),
        ["Spheres.centers", "inf", "finite"],
    ),
    "centre shape": (
        lambda: jaxsafe.Spheres([[0.1, 0]], [0.1]),
        ["Spheres.centers", "(1, 2)", "(N, 3)"],
    ),
    "semi-axis zero": (
        lambda: jaxsafe.SafetyConfig(semi_axes=(0.06, 0.0, 0.11)),
        ["SafetyConfig.semi_axes", "0.", "(0, inf]"],
    ),
    "semi-axis negative": (
        lambda: jaxsafe.SafetyConfig(semi_axes=(0.06, -0.1, 0.11)),
        ["SafetyConfig.semi_axes", "-0.1", "(0, inf]"],
    ),
    "semi-axes shape": (
        lambda: jaxsafe.SafetyConfig(semi_axes=(0.06, 0.1)),
        ["SafetyConfig.semi_axes", "(2,)", "(3,)"],
    ),
    "gamma zero": (lambda: jaxsafe.SafetyConfig(gamma=0.0), ["SafetyConfig.gamma", "0.", "(0, 1]"]),
    "gamma above 1": (
        lambda: jaxsafe.SafetyConfig(gamma=1.5),
        ["SafetyConfig.gamma", "1.5", "(0, 1]"],
    ),
    "gamma nan": (
        lambda: jaxsafe.SafetyConfig(gamma=np.nan),
        ["SafetyConfig.gamma", "nan", "finite"],
    ),
    "d_safe negative": (
        lambda: jaxsafe.SafetyConfig(d_safe=-0.01),
        ["SafetyConfig.d_safe", "-0.01", "[0, inf]"],
    ),
    "d_safe inf": (
        lambda: jaxsafe.SafetyConfig(d_safe=np.inf),
        ["SafetyConfig.d_safe", "inf", "finite"],
    ),
    "distance": (
        lambda: jaxsafe.SafetyConfig(distance="manhattan"),
        ["SafetyConfig.distance", "'manhattan'", "'exact'"],
    ),
    "dt zero": (
        lambda: jaxsafe.SingleIntegrator(dt=0.0),
        ["SingleIntegrator.dt", "0.", "(0, inf]"],
    ),
    "scale nan": (
        lambda: jaxsafe.SingleIntegrator(scale=np.nan),
        ["SingleIntegrator.scale", "nan", "finite"],
    ),
}


@pytest.mark.parametrize("case", sorted(CONSTRUCTOR_CASES))
def test_constructors_reject_bad_input(case):
    build, words = CONSTRUCTOR_CASES[case]
    _raises_naming(build, words)


def test_boundary_values_are_accepted():
    # The closed ends of the documented intervals: gamma = 1 and d_safe = 0.
    config = jaxsafe.SafetyConfig(gamma=1.0, d_safe=0.0)
    args = {**_correct_args(), "config": config, "obstacles": NO_OBSTACLES}
    assert int(jaxsafe.correct(**args).status) == Status.SUCCESS


def _sample_call(**change):
    args = dict(
        velocity_fn=_field,
        key=jax.random.key(0),
        obs=OBS,
        p0=P0,
        obstacles=OBSTACLES,
        config=CONFIG,
        predictor=PREDICTOR,
        num_steps=N,
        horizon=H,
        action_dim=D,
    )
    args.update(change)
    return jax.jit(lambda: jaxsafe.sample(**args))


def _wrong_horizon_field(x, tau, obs):  # a field trained for H = 10, d = 7
    return jnp.zeros((H, D))


SAMPLE_CASES = {
    "p0 nan": (dict(p0=jnp.asarray([0.0, np.inf, 0.0])), ["p0", "inf", "finite"]),
    "p0 shape": (dict(p0=jnp.zeros(4)), ["p0", "(4,)", "(3,)"]),
    "noise nan": (dict(noise=jnp.full((H, D), np.nan)), ["noise", "nan", "finite"]),
    "noise shape": (dict(noise=jnp.zeros((3, D))), ["noise", "(3, 7)", "(10, 7)"]),
    "key missing": (dict(key=None), ["key", "NoneType", "PRNG key"]),
    "key int": (dict(key=0), ["key", "int", "PRNG key"]),
    "key batch": (dict(key=jax.random.split(jax.random.key(0), 2)), ["key", "(2,)", "shape ()"]),
    "obstacles type": (dict(obstacles=[[0.1, 0, 0]]), ["obstacles", "list", "Spheres"]),
    "config type": (dict(config=None), ["config", "NoneType", "SafetyConfig"]),
    "predictor type": (dict(predictor=None), ["predictor", "NoneType", "callable"]),
    "predictor output": (
        dict(predictor=lambda a, p: jnp.zeros((H, 3))),
        ["predictor", "(10, 3)", "(H+1, 3) = (11, 3)"],
    ),
    "field horizon": (
        dict(velocity_fn=_wrong_horizon_field, horizon=5),
        ["velocity_fn", "(10, 7)", "(horizon, action_dim) = (5, 7)"],
    ),
    "field action_dim": (
        dict(velocity_fn=_wrong_horizon_field, action_dim=4),
        ["velocity_fn", "(10, 7)", "(horizon, action_dim) = (10, 4)"],
    ),
    "field fails": (
        dict(horizon=5),  # the mixture's means are (10, 7): broadcasting fails
        ["velocity_fn", "(5, 7)", "failed"],
    ),
    "velocity_fn type": (dict(velocity_fn=None), ["velocity_fn", "NoneType", "callable"]),
    "num_steps": (dict(num_steps=0), ["num_steps", "0", "int >= 1"]),
    "action_dim": (dict(action_dim=2), ["action_dim", "2", "int >= 3"]),
    "correct_from": (dict(correct_from=N), ["correct_from", "10", "[0, 9]"]),
    "solver_options key": (
        dict(solver_options={"tolerance": 1.0}),
        ["solver_options", "tolerance", "subset"],
    ),
    "solver_options mode": (
        dict(solver_options={"mode": "single_step"}),
        ["solver_options", "mode", "subset"],
    ),
    "solver_options type": (
        dict(solver_options=[("method", "sqp")]),
        ["solver_options", "list", "dict"],
    ),
    "solver method": (
        dict(solver_options={"method": "newton"}),
        ["solver_options['method']", "'newton'", "'sqp'"],
    ),
}


@pytest.mark.parametrize("method", sampler.METHODS)
@pytest.mark.parametrize("case", sorted(SAMPLE_CASES))
def test_sample_rejects_bad_input(case, method):
    change, words = SAMPLE_CASES[case]
    _raises_naming(_sample_call(method=method, **change), words)


@pytest.mark.parametrize("method", ["sqp", "auglag"])
@pytest.mark.parametrize("mode", ["trajectory", "single_step"])
def test_correct_without_obstacles(method, mode):
    args = {**_correct_args(), "obstacles": NO_OBSTACLES}
    out = jaxsafe.correct(**args, method=method, mode=mode)
    np.testing.assert_array_equal(out.actions, args["actions"])
    np.testing.assert_array_equal(out.delta, 0.0)
    assert out.multipliers.shape == ((H if mode == "trajectory" else 1), 0)
    assert int(out.status) == Status.SUCCESS and float(out.max_violation) == 0.0


@pytest.mark.parametrize("method", sampler.METHODS)
def test_sample_without_obstacles(method):
    # Nothing to avoid: every method is plain Euler, bit for bit, and reports so.
    plain = _sample_call(method="none", obstacles=NO_OBSTACLES)()
    out = _sample_call(method=method, obstacles=NO_OBSTACLES)()
    np.testing.assert_array_equal(out.actions, plain.actions)
    np.testing.assert_array_equal(out.min_barrier, np.inf)
    np.testing.assert_array_equal(out.correction_norm, 0.0)
    np.testing.assert_array_equal(out.solver_status, Status.SUCCESS)
    assert int(out.status) == Status.SUCCESS and float(out.max_violation) == 0.0
    # With an action bound only the box is left: the min-norm answer is the clip.
    if method != "none":
        bounded = _sample_call(
            method=method, obstacles=NO_OBSTACLES, solver_options={"action_bound": 0.2}
        )()
        if method == "trajectory":  # clipped at every step: a different path
            # <= the float32 bound up to the two roundings derived below.
            assert np.max(np.abs(bounded.actions[:, :3])) <= np.float32(0.2) * (1 + 2 * EPS32)
        else:  # clipped once, after the last Euler step
            # The solver forms a + (clip(0, lo, hi)) with hi = bound - a: two roundings,
            # |fl(a + fl(b - a)) - b| <= eps (|b - a| + |b|) / 2 per entry, not the exact clip.
            a = np.asarray(plain.actions[:, :3])
            clipped = np.clip(a, -0.2, 0.2)
            err = np.abs(np.asarray(bounded.actions[:, :3]) - clipped)
            assert np.all(err <= EPS32 * (np.abs(a - clipped) + 0.2))
            np.testing.assert_array_equal(bounded.actions[:, 3:], plain.actions[:, 3:])


# ----------------------------------------------------------------------------------------
# 2. Inside the loop: a bad sample is flagged, its neighbours are bit-identical.
#
# One compiled vmapped sampler; every per-sample input is batched, so each case below is a
# lane of the same program: a start inside an obstacle (p0), overlapping obstacles
# (centres), no feasible correction (a drift in the predictor that a tight action bound
# cannot cancel), a field that returns NaN, or inf half-way (the `flags` of obs).

LANES = 6
BAD = 1  # the lane that gets the bad input (it draws the +x mode, into the spheres)


def _flagged_field(x, tau, obs):
    v = _field(x, tau, OBS)
    v = jnp.where(obs[1] > 0, jnp.nan, v)  # NaN from the first step
    return jnp.where((obs[2] > 0) & (tau < 0.5), jnp.inf, v)  # inf from step 6


def _lane(key, obs, p0, centers, radii, bound, drift):
    # velocity = a + drift (environment units); the drift is 0 except in the infeasible lane.
    predictor = jaxsafe.SingleIntegrator(normalizer=MeanStdNormalizer(drift, jnp.ones(D)))
    return jaxsafe.sample(
        _flagged_field,
        key,
        obs,
        p0,
        jaxsafe.Spheres(centers, radii),
        CONFIG,
        predictor,
        method="trajectory",
        num_steps=N,
        horizon=H,
        action_dim=D,
        solver_options={"action_bound": bound},
    )


def _clean_batch():
    return dict(
        key=jax.random.split(jax.random.key(11), LANES),
        obs=jnp.tile(OBS, (LANES, 1)),
        p0=jnp.zeros((LANES, 3)),
        centers=jnp.tile(OBSTACLES.centers, (LANES, 1, 1)),
        radii=jnp.tile(OBSTACLES.radii, (LANES, 1)),
        bound=jnp.full((LANES,), 10.0),  # never binds for the mixture's chunks
        drift=jnp.zeros((LANES, D)),
    )


def _bad(case):
    b = _clean_batch()
    if case == "start inside obstacle":
        b["p0"] = b["p0"].at[BAD].set(jnp.asarray([0.14, 0.0, 0.0]))  # 2 cm from a centre
    elif case == "overlapping obstacles":
        # Two spheres 4.2 cm apart with radii 4 cm straddle the +x path.
        b["centers"] = b["centers"].at[BAD].set(jnp.asarray([[0.16, 0.0, 0.0], [0.19, 0.03, 0.0]]))
        b["radii"] = b["radii"].at[BAD].set(jnp.asarray([0.04, 0.04]))
    elif case == "infeasible":
        # Velocity = a + 3 units along +x with |a| <= 0.5: at least 2.5 units (2.5 cm per
        # step) straight at the sphere at 16 cm, and at most 0.5 cm per step sideways, far
        # less than the 0.2 m the ellipsoid needs to pass it: no correction exists.
        b["drift"] = b["drift"].at[BAD, 0].set(3.0)
        b["bound"] = b["bound"].at[BAD].set(0.5)
    elif case == "nan field":
        b["obs"] = b["obs"].at[BAD, 1].set(1.0)
    elif case == "inf field mid-run":
        b["obs"] = b["obs"].at[BAD, 2].set(1.0)
    else:
        raise AssertionError(case)
    return b


@pytest.fixture(scope="module")
def lanes():
    run = jax.jit(jax.vmap(_lane))
    clean = run(**_clean_batch())
    return run, clean


def _recomputed_violation(out, b, i):
    predictor = jaxsafe.SingleIntegrator(normalizer=MeanStdNormalizer(b["drift"][i], jnp.ones(D)))
    res = jaxsafe.cbf_residuals(
        out.actions[i],
        b["p0"][i],
        jaxsafe.Spheres(b["centers"][i], b["radii"][i]),
        CONFIG,
        predictor,
    )
    return float(jnp.maximum(0.0, -jnp.min(res)))


@pytest.mark.parametrize(
    "case",
    [
        "start inside obstacle",
        "overlapping obstacles",
        "infeasible",
        "nan field",
        "inf field mid-run",
    ],
)
def test_bad_lane_is_flagged_and_neighbours_are_bit_identical(lanes, case):
    run, clean = lanes
    b = _bad(case)
    dirty = run(**b)
    others = np.arange(LANES) != BAD
    for field in dirty._fields:
        got, want = getattr(dirty, field), getattr(clean, field)
        if got is not None:
            np.testing.assert_array_equal(np.asarray(got)[others], np.asarray(want)[others], field)
    # The neighbours did get corrected: the equality above is not of untouched chunks.
    # (the lanes that drew the +y mode never come near an obstacle).
    assert np.sum(np.asarray(clean.correction_norm)[others].max(axis=1) > 0) >= 3
    for field in ("actions", "correction_norm", "max_violation"):
        assert np.all(np.isfinite(np.asarray(getattr(dirty, field))[BAD])), field
    status = int(dirty.status[BAD])
    violation = _recomputed_violation(dirty, b, BAD)
    if case == "start inside obstacle":
        assert status == Status.START_UNSAFE
        assert float(dirty.min_barrier[BAD, 0]) < 0
    elif case == "overlapping obstacles":
        # Nothing wrong with the scene: it is solved, and the report is honest. 1e-4 m: the
        # float32 solver's feas_tol 1e-5 m plus the sampler's own check's float32 rounding
        # (positions of ~0.2 m, ~20 operations: ~20 eps32 0.2 = 5e-7 m), with margin for
        # the solver stopping at MAX_ITERS feasible to its tolerance.
        assert status in (Status.SUCCESS, Status.MAX_ITERS)
        assert violation <= 1e-4
        assert float(dirty.correction_norm[BAD].max()) > 0
    elif case == "infeasible":
        assert status == Status.INFEASIBLE
        assert violation > 1e-3  # it really is infeasible, and said so
    else:
        assert status == Status.NONFINITE_INPUT
        np.testing.assert_array_equal(dirty.actions[BAD, :, :3], 0.0)  # the braking chunk
    # The sampler's own max_violation is the recomputed one (float32 rounding apart).
    if status != Status.NONFINITE_INPUT:
        assert abs(float(dirty.max_violation[BAD]) - violation) <= 1e-6
