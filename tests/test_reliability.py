"""Reliability (issue 8): bad input raises early, bad samples are flagged and never touch
their neighbours, the solver's invariants hold on random instances, float32 agrees with
float64, and a sharded batch gives the same bits as one device.

References: scipy SLSQP and the numpy residuals of `benchmarks/solver_vs_slsqp.py`
(independent of the code under test), and exact arithmetic identities (power-of-two
scaling). Every tolerance is derived where it is used.
"""

import functools
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import jaxsafe
from jaxsafe import _xla_flags, sampler
from jaxsafe.dynamics import MeanStdNormalizer
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.solvers import Status

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))

sys.path.insert(0, str(pathlib.Path(__file__).parents[1] / "benchmarks"))
import solver_vs_slsqp as ref  # noqa: E402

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
NO_SHRINK = (Phase.explicit, Phase.generate)  # an xfail must not spend minutes shrinking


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
    "inner_iters": (
        dict(method=jaxsafe.solvers.AugLag(inner_iters=0)),
        ["inner_iters", "0", "positive int"],
    ),
    "qp_iters": (
        dict(method=jaxsafe.solvers.SQP(qp_iters=(0, 0))),
        ["qp_iters", "(0, 0)", "not both 0"],
    ),
    "method object": (dict(method=3), ["method", "int", "options object"]),
    "interior needs structure": (
        dict(method="interior", predictor=lambda a, p: PREDICTOR(a, p)),
        ["interior", "AffinePredictor", "'auto'"],
    ),
    "bound negative": (dict(action_bound=-1.0), ["action_bound", "-1", "(0, inf]"]),
    "bound zero": (dict(action_bound=0.0), ["action_bound", "0", "(0, inf]"]),
    "bound nan": (dict(action_bound=np.nan), ["action_bound", "nan", "finite"]),
    "bound shape": (dict(action_bound=np.ones(2)), ["action_bound", "(2,)", "shape (3,)"]),
    "init type": (dict(init=jnp.zeros((H, 3))), ["init", "ArrayImpl", "Correction"]),
    "obstacles type": (dict(obstacles=[[0.1, 0, 0]]), ["obstacles", "list", "Spheres"]),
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

LANES = 8  # divisible by the 4 devices of section 5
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


# ----------------------------------------------------------------------------------------
# 3. Properties of the solver on random instances (hypothesis), one compiled program.
#
# Every example is a batch of B instances of the benchmark's family (H = 10, d = 7, K
# padded to 4 with dummies 100 m away, whose constraints never bind), solved by one
# jit(vmap(correct)) compiled once per option set and dtype: gamma, d_safe, the semi-axes
# and the predictor's dt and scale are traced arguments, so no example recompiles.

B = 8
# Running the whole iteration budget (no stopping test: tol = feas_tol = 0) makes the
# output a fixed function of the inputs, not of where a tolerance happened to cut. Every
# chunk then counts as unconverged, so the fallbacks stay off (they would replace the
# budget's answer); and the method is SQP, whose arithmetic has no absolute constants
# (the interior point's barrier floor and starting slacks are in action units), so that
# scaling every length by a power of two scales its answer exactly.
FULL_BUDGET = dict(method="sqp", tol=0.0, feas_tol=0.0, polish=False)
# float32 error of one residual g = B_j - (1-gamma) B_{j-1} at the benchmark's scales:
# positions p0 + 0.01 cumsum(a) of |p| <= 0.6 m carry <= (H + 2) eps32 0.6 m = 9e-7 m, the
# distance ||v|| - ||v||/||v/r|| - rho (|v| <= 1 m) <= 6 eps32 1 m = 7e-7 m more, and the
# chain combines two such values: |g32 - g| <= 2 (9e-7 + 7e-7) ~ 3e-6 m.
G_ERR32 = 3e-6


def _solve_one(actions, p0, centers, radii, semi_axes, d_safe, gamma, dt, scale, options):
    config = jaxsafe.SafetyConfig(semi_axes=semi_axes, d_safe=d_safe, gamma=gamma)
    predictor = jaxsafe.SingleIntegrator(dt=dt, scale=scale)
    return jaxsafe.correct(
        actions, p0, jaxsafe.Spheres(centers, radii), config, predictor, **options
    )


@functools.cache
def _solver(options_key=()):
    """One compiled batch solver per options (hypothesis's examples share it)."""
    one = functools.partial(_solve_one, options=dict(options_key))
    return jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0) + (None,) * 5))


def _call(solver, b, dtype, gamma, d_safe, scale_lengths=1.0, scale_step=1.0, actions=None):
    """Runs `solver` on the stacked batch `b`, every length scaled by `scale_lengths` and
    the metres per action unit by `scale_step` (powers of two: exact)."""
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    s = scale_lengths
    return solver(
        f(b["actions"] if actions is None else actions),
        f(s * b["p0"]),
        f(s * b["centers"]),
        f(s * b["radii"]),
        f(s * ref.SEMI_AXES),
        f(s * d_safe),
        f(gamma),
        f(0.05),
        f(scale_step * ref.STEP / 0.05),
    )


def _rounded(inst):
    """The instance as the float32 solver sees it, in float64 for the numpy reference."""
    return {k: np.asarray(np.asarray(v, np.float32), np.float64) for k, v in inst.items()}


@st.composite
def _batches(draw, setting=None):
    setting = setting or draw(st.sampled_from(sorted(ref.SETTINGS)))
    seed = draw(st.integers(0, 2**31 - 1))
    gamma = draw(st.floats(0.2, 1.0))
    d_safe = draw(st.floats(0.0, 0.01))  # <= the family's 0.01: B_0 > 0 still holds
    insts = [_rounded(i) for i in ref.make_instances(B, setting, seed)]
    return insts, gamma, d_safe


def _stacked(insts):
    return {k: np.asarray(v) for k, v in ref._stack(insts, np.float64).items()}


@settings(max_examples=15, **SETTINGS)
# XLA's CPU kernels flush subnormals to zero (a + 0 == 0 for |a| < 1.2e-38), so the
# factors stay clear of values that would make subnormal actions.
@given(
    _batches(),
    st.lists(
        st.floats(0.0, 1.0).map(lambda t: t if t > 1e-6 else 0.0), min_size=B - 1, max_size=B - 1
    ),
)
def test_safe_chunks_are_returned_unchanged(batch, shrink):
    # Slowing a chunk down (a[:, :3] * t) makes it safe for small t: t = 0 is standing
    # still, safe since B_0 > 0. Chunks the float64 reference finds safe by more than the
    # float32 evaluation error come back bit-identical, delta exactly 0; those it finds
    # unsafe by as much get a nonzero correction.
    insts, gamma, d_safe = batch
    for inst, t in zip(insts, [0.0] + shrink, strict=True):
        inst["actions"][:, :3] = np.float32(t) * inst["actions"][:, :3].astype(np.float32)
    b = _stacked(insts)
    out = _call(_solver(), b, jnp.float32, gamma, d_safe)
    for i, inst in enumerate(insts):
        g = np.min(ref.residuals_np(np.zeros(3 * H), inst, gamma, d_safe))
        if g > G_ERR32:
            np.testing.assert_array_equal(out.delta[i], 0.0)
            np.testing.assert_array_equal(out.actions[i], np.float32(b["actions"][i]))
            assert int(out.status[i]) == Status.SUCCESS and int(out.iterations[i]) == 0
        elif g < -G_ERR32:
            assert float(jnp.max(jnp.abs(out.delta[i]))) > 0


def _reference_solves(inst, gamma, d_safe):
    x, ok, _ = ref.slsqp(inst, gamma, d_safe)
    return ok and ref.violation_np(x, inst, gamma, d_safe) <= 1e-6


@pytest.mark.parametrize(
    "setting",
    [
        "paper",
        # Found here: at SQP's budget alone about 2 % of the hard setting's chunks that
        # SLSQP solves came back INFEASIBLE (up to 1.7 mm, in float64 too: a budget limit,
        # not rounding); the default method's fallbacks now reach feasibility on them.
        "hard",
    ],
)
def test_feasible_whenever_the_reference_is(setting):
    # Feasible means max violation <= 1e-4 m. The float32 solver declares success at
    # feas_tol = 1e-5 m in its own arithmetic, whose residuals are off by <= G_ERR32, but
    # near that floor it may stop INFEASIBLE by a few 1e-6 m (seen: 1.2e-5 m); 1e-4 m is
    # the bar, 10x feas_tol, far below any clearance that matters (1 cm d_safe).
    # Whatever it returns, its report must be honest: max_violation is the violation.
    @settings(max_examples=15, phases=NO_SHRINK, **SETTINGS)
    @given(_batches(setting))
    def check(batch):
        insts, gamma, d_safe = batch
        out = _call(_solver(), _stacked(insts), jnp.float32, gamma, d_safe)
        for i, inst in enumerate(insts):
            delta = np.asarray(out.delta[i], np.float64).reshape(-1)
            violation = ref.violation_np(delta, inst, gamma, d_safe)
            assert abs(float(out.max_violation[i]) - violation) <= G_ERR32, i
            feasible = int(out.status[i]) in (Status.SUCCESS, Status.MAX_ITERS)
            assert feasible == (float(out.max_violation[i]) <= 1e-5), i
            if _reference_solves(inst, gamma, d_safe):
                assert violation <= 1e-4, (i, violation)

    check()


@settings(max_examples=15, **SETTINGS)
@given(_batches())
def test_correcting_twice_changes_nothing(batch):
    # The first output a1 = a + delta1 violates by at most v = max_violation (<= 1e-5 m).
    # The minimum-norm move back into the feasible set is, to first order, at most
    # ||J_A^+|| ||v_A|| <= sqrt(m_A) (v + G_ERR32) / sigma_min(J_A) over the near-active
    # rows A (residual <= 1e-4 m); the second solve stops when its KKT residual is below
    # tol = 1e-4 relative to 1 + |delta|, which adds up to sqrt(3 H) 1e-4 (1 + |delta2|).
    # Curvature terms are O(|delta2|^2 / radius) ~ 1e-6: a factor 1.5 covers them.
    insts, gamma, d_safe = batch
    b = _stacked(insts)
    first = _call(_solver(), b, jnp.float32, gamma, d_safe)
    second = _call(_solver(), b, jnp.float32, gamma, d_safe, actions=first.actions)
    for i, inst in enumerate(insts):
        if int(first.status[i]) not in (Status.SUCCESS, Status.MAX_ITERS):
            continue
        d1 = np.asarray(first.delta[i], np.float64).reshape(-1)
        g = ref.residuals_np(d1, inst, gamma, d_safe)
        near = g <= 1e-4
        d2 = np.asarray(second.delta[i], np.float64)
        if not near.any():
            np.testing.assert_array_equal(d2, 0.0)
            continue
        jac = ref.jacobian_np(d1, inst, gamma)[near]
        sigma = np.linalg.svd(jac, compute_uv=False)[-1]
        v = float(first.max_violation[i])
        bound = 1.5 * (
            np.sqrt(near.sum()) * (v + G_ERR32) / sigma
            + np.sqrt(3 * H) * 1e-4 * (1 + np.max(np.abs(d2)))
        )
        assert np.linalg.norm(d2) <= bound, (i, np.linalg.norm(d2), bound)


@settings(max_examples=15, **SETTINGS)
@given(_batches(), st.integers(-2, 3))
def test_scaling_all_lengths(batch, k):
    # The barriers are homogeneous of degree 1 in lengths: B(s p; s c, s rho, s r, s d_safe)
    # = s B(p; c, rho, r, d_safe), and p_j = p0 + l sum_{i<j} (a_i + delta_i), l metres
    # per action unit and step. Hence:
    #  (A) all lengths and l scaled by s: g_s(delta) = s g(delta), the same feasible set in
    #      delta, so delta is unchanged and the multipliers scale by 1/s (delta = J^T lam);
    #  (B) all lengths but not l scaled by s, and the actions by s: g_s(s delta) =
    #      s g(delta), so delta scales by s and the multipliers by s. With the actions left
    #      alone delta does *not* simply scale by s: the chunk a/s relative to the scene is
    #      a different problem.
    # With s a power of two every rounding scales exactly too, and every constant inside
    # the solver is relative (regulariser, penalty, merit weight) or absolute only in the
    # stopping test (feas_tol in metres), which the full budget switches off: bit-identical.
    insts, gamma, d_safe = batch
    b = _stacked(insts)
    s = 2.0**k
    solver = _solver(tuple(FULL_BUDGET.items()))
    base = _call(solver, b, jnp.float32, gamma, d_safe)
    a = _call(solver, b, jnp.float32, gamma, d_safe, scale_lengths=s, scale_step=s)
    np.testing.assert_array_equal(a.delta, base.delta)
    np.testing.assert_array_equal(a.multipliers, base.multipliers / np.float32(s))
    scaled_actions = np.float32(s) * np.asarray(b["actions"], np.float32)
    bb = _call(solver, b, jnp.float32, gamma, d_safe, scale_lengths=s, actions=scaled_actions)
    np.testing.assert_array_equal(bb.delta, np.float32(s) * base.delta)
    np.testing.assert_array_equal(bb.multipliers, np.float32(s) * base.multipliers)


# ----------------------------------------------------------------------------------------
# 4. float32 against float64.


def test_float32_agrees_with_float64(x64):
    # At a nondegenerate minimiser (active rows A with lam_A > 0 and full row rank, every
    # other row slack) the solution is a smooth function of the data, and the float32
    # fixed point of the full-budget iteration solves the KKT system
    #   delta = J_A^T lam_A,  g_A(delta) = 0
    # up to its rounding: each g_A off by <= G_ERR32 (see above) and each entry of
    # J_A^T lam_A off by a few eps32 |delta| (a dot product of <= m terms, ~m eps32). The
    # KKT inverse maps these to |d delta| <= ||J_A^+|| ||r_g|| + ||r_s||
    #   <= sqrt(m_A) G_ERR32 / sigma_min(J_A) + sqrt(3 H) m eps32 |delta|_inf,
    # doubled for the Lagrangian's curvature (W = I - sum lam B'' differs from I by
    # ~lam/radius ~ 0.1 here). Instances where the active set is not unique and well
    # conditioned (a weakly active row, sigma_min < 1e-3, a slack row within 1e-4 m) are
    # left out: there the non-convex problem may land on another local optimum.
    insts = ref.make_instances(24, "paper", 17)
    b = _stacked(insts)
    solver = _solver(tuple(FULL_BUDGET.items()))
    gamma, d_safe = 0.9, 0.01
    out32 = _call(solver, b, jnp.float32, gamma, d_safe)
    out64 = _call(solver, b, jnp.float64, gamma, d_safe)
    assert out64.delta.dtype == jnp.float64 and out32.delta.dtype == jnp.float32
    checked = 0
    for i, inst in enumerate(insts):
        k = inst["radii"].shape[0]
        d64 = np.asarray(out64.delta[i]).reshape(-1)
        lam = np.asarray(out64.multipliers[i])[:, :k].reshape(-1)
        g = ref.residuals_np(d64, inst, gamma, d_safe)
        active = lam > 0
        if not active.any() or ref.violation_np(d64, inst, gamma, d_safe) > 1e-9:
            continue
        jac = ref.jacobian_np(d64, inst, gamma)[active]
        sigma = np.linalg.svd(jac, compute_uv=False)[-1]
        nondegenerate = (
            lam[active].min() >= 1e-3 * lam.max() and np.all(g[~active] >= 1e-4) and sigma >= 1e-3
        )
        if not nondegenerate:
            continue
        m = g.shape[0]
        bound = 2 * (
            np.sqrt(active.sum()) * G_ERR32 / sigma
            + np.sqrt(3 * H) * m * EPS32 * np.max(np.abs(d64))
        )
        err = np.linalg.norm(np.asarray(out32.delta[i], np.float64).reshape(-1) - d64)
        assert err <= bound, (i, err, bound)
        checked += 1
    assert checked >= 8


# ----------------------------------------------------------------------------------------
# 5. Same key, the same answers to the solver's tolerance on 1 and on 4 (forced host)
# devices.

_SHARDED = textwrap.dedent(
    """
    import sys
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec

    sys.path.insert(0, sys.argv[1])
    import test_reliability as T

    assert jax.device_count() == 4, jax.devices()
    run = jax.jit(jax.vmap(T._lane))
    batch = T._clean_batch()
    # Auto axes: the compiler propagates the batch sharding (the solver's gathers need no
    # sharding annotations, as they would with explicit axes).
    mesh = jax.make_mesh((4,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
    spread = jax.device_put(batch, NamedSharding(mesh, PartitionSpec("batch")))
    sharded = run(**spread)
    assert len(sharded.actions.sharding.device_set) == 4
    np.savez(sys.argv[2], **{f: np.asarray(getattr(sharded, f)) for f in T.FIELDS})
    """
)
FIELDS = ("actions", "min_barrier", "correction_norm", "solver_status", "max_violation", "status")


def test_sharded_over_four_devices_agrees(lanes, tmp_path):
    # Not bit-identical (found here): the SPMD-partitioned program is compiled and
    # vectorised differently from the one-device program (and a one-device batch of 2
    # differs from one of 8 the same way), so float32 rounding differs at the ulp level,
    # and the solver's tolerance-based stop turns that into up to ~1e-4 in the actions.
    # Each correction may stop anywhere inside its KKT band, |d delta| <= sqrt(3 H) tol
    # (1 + |delta|_inf) with tol = 1e-4; the N corrections add (the mixture field's Euler
    # map does not expand differences here: measured); final statuses must agree and
    # the lanes must not be mixed up (they differ by O(0.1)).
    flags = os.environ.get("XLA_FLAGS", _xla_flags.CPU_FAST_MATH_FLAGS)
    env = dict(os.environ, XLA_FLAGS=flags + " --xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    path = tmp_path / "out.npz"
    tests = str(pathlib.Path(__file__).parent)
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED, tests, str(path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    sharded = np.load(path)
    single = lanes[1]  # the same program on this process's one device
    # The final status must agree; an intermediate step's MAX_ITERS vs INFEASIBLE is a
    # threshold test at feas_tol and may flip with rounding (seen once in 80).
    np.testing.assert_array_equal(sharded["status"], np.asarray(single.status))
    norm = np.asarray(single.correction_norm)
    assert np.max(norm) > 0  # the lanes were corrected
    band = N * np.sqrt(3 * H) * 1e-4 * (1 + np.max(norm))
    diff = np.abs(sharded["actions"] - np.asarray(single.actions))
    assert np.max(diff) <= band, (np.max(diff), band)
    # The agreement check means something only if the lanes are farther apart than the
    # band: lanes more than 2 x band apart cannot be swapped and stay within it.
    actions = np.asarray(single.actions)
    lanes_apart = np.abs(actions[:, None] - actions[None])
    assert np.min(lanes_apart.max(axis=(2, 3)) + np.eye(LANES) * 1e9) > 2 * band
