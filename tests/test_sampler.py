"""The guided sampler: one compiled scan, exact Euler when unguided, safe when guided."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe import barriers, sampler, solvers
from jaxsafe.policies import GaussianMixture, gaussian_mixture_velocity

H, D, N = 10, 7, 10


def _field(x, tau, obs):
    """Exact flow to two straight-line chunk modes; obs (3,) scales the +x mode's speed."""
    means = jnp.zeros((2, H, D)).at[0, :, 0].set(obs[0]).at[1, :, 1].set(1.0)
    mix = GaussianMixture(means, jnp.asarray([0.2, 0.3]), jnp.log(jnp.asarray([0.6, 0.4])))
    return gaussian_mixture_velocity(x, tau, mix)


OBS = jnp.asarray([1.5, 0.0, 0.0])
P0 = jnp.zeros(3)
OBSTACLES = jaxsafe.Spheres([[0.16, 0.0, 0.0], [0.0, 0.3, 0.05]], [0.04, 0.05])
CONFIG = jaxsafe.SafetyConfig()
PREDICTOR = jaxsafe.SingleIntegrator()


def _sample(method, key, obs=OBS, obstacles=OBSTACLES, config=CONFIG, **kw):
    return jaxsafe.sample(
        _field,
        key,
        obs,
        P0,
        obstacles,
        config,
        PREDICTOR,
        method=method,
        num_steps=N,
        horizon=H,
        action_dim=D,
        **kw,
    )


@pytest.fixture(scope="module")
def trajectory_fn():
    """One compiled float32 "trajectory" sampler shared by the tests below."""
    return jax.jit(lambda k: _sample("trajectory", k, return_trace=True))


def _top_level(jaxpr):
    """The program's equations, with `sample`'s own compiled call (a `jit` equation, see
    jaxsafe/_jit.py) opened: what runs at the top level of the one program."""
    eqns = []
    for e in jaxpr.eqns:
        if e.primitive.name in ("jit", "pjit"):
            eqns += _top_level(e.params["jaxpr"].jaxpr)
        else:
            eqns.append(e)
    return eqns


@pytest.mark.parametrize("method", sampler.METHODS)
def test_one_top_level_scan_of_length_num_steps(method):
    jaxpr = jax.make_jaxpr(lambda k: _sample(method, k).actions)(jax.random.key(0)).jaxpr
    eqns = _top_level(jaxpr)
    scans = [e for e in eqns if e.primitive.name == "scan"]
    assert [e.params["length"] for e in scans] == [N]
    names = {e.primitive.name for e in eqns}
    assert "while" not in names
    assert not any("callback" in n for n in names)


def _count_loops(jaxpr) -> int:
    """Loops (while, scan) anywhere in the program (inside scans, conds, jits, custom
    rules)."""
    n = 0
    for e in jaxpr.eqns:
        n += e.primitive.name in ("while", "scan")
        for sub in jax.extend.core.jaxprs_in_params(e.params):
            n += _count_loops(sub)
    return n


def test_guidance_and_last_correction_share_one_solver_program():
    """With the full budget at every step (the interior point's default), the guidance
    corrections and the last one differ only in the fallbacks, which take a traced switch:
    "trajectory" then holds the solver once, as the post-hoc method does, rather than once
    per branch. The interior point's and the sequential linearisation's short guidance
    budget is a traced bound in that program; a dense method's is a second program (its
    own iteration count, differentiated through its iterations)."""

    def loops(method, **kw):
        jaxpr = jax.make_jaxpr(lambda k: _sample(method, k, **kw).actions)(jax.random.key(0))
        return _count_loops(jaxpr.jaxpr)

    once = loops("posthoc_trajectory")
    assert once > 0
    assert loops("trajectory") == once
    assert loops("trajectory", guide_iters=3) == once
    sqp = {"solver_options": {"method": "sqp"}}
    assert loops("trajectory", guide_iters=3, **sqp) > loops("posthoc_trajectory", **sqp)
    lin = {"solver_options": {"method": "linearized"}}
    lin_once = loops("posthoc_trajectory", **lin)
    assert loops("trajectory", guide_iters=2, **lin) == loops("trajectory", **lin) == lin_once


@pytest.mark.parametrize(
    ("method", "seed", "budget"),
    [(solvers.Interior(max_iters=12), 1, 3), (solvers.Linearized(max_iters=6), 1, 1)],
    ids=("interior", "linearized"),
)
def test_traced_guidance_budget_is_the_euler_loop_with_that_budget(method, seed, budget):
    """With the interior point and the sequential linearisation, `guide_iters` bounds the
    guidance corrections' iterations (rounds) as a traced bound in the one program, and
    the last step keeps the full budget and its fallbacks: the same chunk as the Euler loop
    written out with those budgets (static), to float32 rounding of differently fused
    programs (1e-5 action units on O(1) entries). The draw is one that needs correcting,
    and the budget bites (a guidance correction ends unconverged; one round of the
    linearisation only tests its start, so its guidance leaves the chunk as it is)."""
    noise = jax.random.normal(jax.random.key(seed), (H, D))
    got = jax.jit(
        lambda: _sample(
            "trajectory",
            jax.random.key(0),
            noise=noise,
            guide_iters=budget,
            solver_options={"method": method},
        )
    )()

    def euler_then_correct(chunk, i, **options):
        chunk = chunk - _field(chunk, 1.0 - i / N, OBS) / N
        return jaxsafe.correct(
            chunk, P0, OBSTACLES, CONFIG, PREDICTOR, method=method, **options
        ).actions

    @jax.jit
    def written_out():
        guided = lambda c, i: (euler_then_correct(c, i, max_iters=budget, polish=False), None)  # noqa: E731
        chunk, _ = jax.lax.scan(guided, noise, jnp.arange(N - 1))
        return euler_then_correct(chunk, N - 1)

    want = written_out()
    assert float(jnp.max(jnp.abs(want - noise))) > 0.1  # the field moved the chunk
    np.testing.assert_allclose(np.asarray(got.actions), np.asarray(want), atol=1e-5)
    # The last correction keeps the full budget: the executed chunk is safe however short
    # the guidance budget (the KKT test's feasibility tolerance, 1e-4 in float32).
    assert int(got.solver_status[-1]) == int(solvers.Status.SUCCESS)
    assert float(got.max_violation) <= 1e-4
    assert not bool(np.all(np.asarray(got.converged)))  # a guidance correction ran out
    assert float(np.max(np.asarray(got.correction_norm))) > 0  # a draw that needs correcting


def test_no_retrace_on_new_values():
    traces = []

    def field(x, tau, obs):
        traces.append(1)
        return _field(x, tau, obs)

    run = jax.jit(
        lambda k, obs, obstacles, config: (
            jaxsafe.sample(
                field,
                k,
                obs,
                P0,
                obstacles,
                config,
                PREDICTOR,
                method="trajectory",
                horizon=H,
                action_dim=D,
            ).actions
        )
    )
    run(jax.random.key(0), OBS, OBSTACLES, CONFIG)
    n = len(traces)
    other = jaxsafe.Spheres(OBSTACLES.centers + 0.01, OBSTACLES.radii * 1.1)
    run(jax.random.key(1), OBS * 0.9, other, jaxsafe.SafetyConfig(gamma=0.5, d_safe=0.02))
    assert len(traces) == n


def test_eager_calls_compile_once():
    """Outside jit, `sample` runs as one compiled program per signature (jaxsafe/_jit.py):
    a new key, obs, obstacles and config reuse it; the same key gives the same bits."""
    traces = []

    def field(x, tau, obs):
        traces.append(1)
        return _field(x, tau, obs)

    def draw(key, obs, obstacles, config):
        return jaxsafe.sample(
            field, key, obs, P0, obstacles, config, PREDICTOR, horizon=H, action_dim=D
        )

    a = draw(jax.random.key(0), OBS, OBSTACLES, CONFIG)
    n = len(traces)
    other = jaxsafe.Spheres(OBSTACLES.centers + 0.01, OBSTACLES.radii * 1.1)
    b = draw(jax.random.key(1), OBS * 0.9, other, jaxsafe.SafetyConfig(gamma=0.5, d_safe=0.02))
    np.testing.assert_array_equal(
        draw(jax.random.key(0), OBS, OBSTACLES, CONFIG).actions, a.actions
    )
    assert len(traces) == n
    assert not np.array_equal(a.actions, b.actions)


def test_same_key_same_result(trajectory_fn):
    a = trajectory_fn(jax.random.key(3)).actions
    b = trajectory_fn(jax.random.key(3)).actions
    np.testing.assert_array_equal(a, b)
    c = trajectory_fn(jax.random.key(4)).actions
    assert not np.array_equal(a, c)
    # A separately traced and compiled copy of the same program gives the same bits too.
    d = jax.jit(lambda k: _sample("trajectory", k).actions)(jax.random.key(3))
    np.testing.assert_array_equal(a, d)


def test_none_is_plain_euler_bit_identical():
    key = jax.random.key(5)
    noise = jax.random.normal(key, (H, D))

    @jax.jit
    def euler(x, taus):
        # The hand-written loop: tau_i = 1 - i/N, x += (-1/N) v. The taus come in as an
        # argument so XLA cannot constant-fold the field's tau-only terms (its compile-time
        # evaluator rounds log/exp differently from the compiled kernels).
        for i in range(N):
            x = x + jnp.asarray(-1.0 / N, x.dtype) * _field(x, taus[i], OBS)
        return x

    taus = jnp.asarray([1.0 - i / N for i in range(N)])
    got = jax.jit(lambda k: _sample("none", k).actions)(key)
    np.testing.assert_array_equal(got, euler(noise, taus))
    with_noise = jax.jit(lambda x: _sample("none", None, noise=x).actions)(noise)
    np.testing.assert_array_equal(with_noise, got)


def test_vmap_equals_single_calls(x64):
    # vmap only changes how XLA vectorises the same arithmetic (reduction order in dots).
    # The solver stops at its KKT tolerance (1e-7 in float64), so round-off can move where
    # it stops by up to about that tolerance in action units; 1e-6 leaves 10x for the
    # ten Euler steps that follow, and is far below what mixing up samples would give
    # (chunks differ by O(0.1)). In float32 the tolerance is 1e-4 and too loose a check.
    # 64 draws: below the 128 lanes from which the interior point compacts its batch,
    # whose equality with single calls test_solvers checks on the solver alone.
    keys = jax.random.split(jax.random.key(6), 64)
    single = jax.jit(lambda k: _sample("trajectory", k))
    batched = jax.jit(jax.vmap(lambda k: _sample("trajectory", k)))(keys)
    assert batched.actions.dtype == jnp.float64
    for i in range(keys.shape[0]):
        one = single(keys[i])
        np.testing.assert_allclose(batched.actions[i], one.actions, atol=1e-6, rtol=0)
        # SUCCESS vs MAX_ITERS is a KKT test at its tolerance and may flip with round-off;
        # whether a correction is feasible may not.
        feasible = (jaxsafe.Status.SUCCESS, jaxsafe.Status.MAX_ITERS)
        np.testing.assert_array_equal(
            np.isin(batched.solver_status[i], feasible), np.isin(one.solver_status, feasible)
        )


def _random_scene(rng, k=3):
    # Obstacles ahead of the +x mode's path, clear of the start (B_0 > 0).
    centers = np.stack(
        [rng.uniform(0.12, 0.25, k), rng.uniform(-0.05, 0.05, k), rng.uniform(-0.05, 0.05, k)], -1
    )
    radii = rng.uniform(0.02, 0.05, k)
    return jaxsafe.Spheres(centers, radii)


def test_trajectory_chunks_satisfy_constraints_on_random_scenes():
    rng = np.random.default_rng(0)
    run = jax.jit(
        jax.vmap(
            lambda k, obstacles: _sample(
                "trajectory", k, obstacles=obstacles, solver_options={"action_bound": 3.0}
            ),
            in_axes=(0, None),
        )
    )
    unguided_run = jax.jit(
        jax.vmap(lambda k, obstacles: _sample("none", k, obstacles=obstacles), in_axes=(0, None))
    )
    checked = 0
    for _ in range(5):
        obstacles = _random_scene(rng)  # K = 3 each time: one compilation
        b0 = barriers.barrier_values(P0[None], obstacles, CONFIG)
        assert np.all(b0 > 0)  # a safe start: zero motion is feasible, so a solution exists
        out = run(jax.random.split(jax.random.key(int(rng.integers(1 << 30))), 48), obstacles)
        res = jax.vmap(
            lambda a, obstacles=obstacles: jaxsafe.cbf_residuals(
                a, P0, obstacles, CONFIG, PREDICTOR
            )
        )(out.actions)
        assert float(jnp.min(res)) >= -1e-4
        checked += 48
        unguided = unguided_run(jax.random.split(jax.random.key(1), 32), obstacles).actions
        res0 = jax.vmap(
            lambda a, obstacles=obstacles: jaxsafe.cbf_residuals(
                a, P0, obstacles, CONFIG, PREDICTOR
            )
        )(unguided)
        assert float(jnp.min(res0)) < -1e-3  # the scenes do call for corrections
    assert checked == 240


def test_diagnostics_and_trace_shapes(trajectory_fn):
    out = trajectory_fn(jax.random.key(7))
    assert out.actions.shape == (H, D)
    assert out.min_barrier.shape == out.correction_norm.shape == (N,)
    assert out.solver_status.shape == out.converged.shape == (N,)
    assert out.trace.shape == (N + 1, H, D)
    np.testing.assert_array_equal(out.trace[-1], out.actions)
    post = jax.jit(lambda k: _sample("posthoc_trajectory", k))(jax.random.key(7))
    assert np.all(np.asarray(post.correction_norm[:-1]) == 0)


def test_correct_from_schedule():
    late = jax.jit(lambda k: _sample("trajectory", k, correct_from=7))(jax.random.key(8))
    assert np.all(np.asarray(late.correction_norm[:7]) == 0)
    assert float(late.max_violation) <= 1e-4


def test_field_horizon_mismatch():
    def fixed_shape_field(x, tau, obs):  # a field trained for H = 10, d = 7
        return jnp.zeros((10, 7))

    with pytest.raises(ValueError, match=r"must return shape \(horizon, action_dim\) = \(5, 7\)"):
        jaxsafe.sample(
            fixed_shape_field,
            jax.random.key(0),
            OBS,
            P0,
            OBSTACLES,
            CONFIG,
            PREDICTOR,
            horizon=5,
            action_dim=7,
        )


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "guided"}, "method must be one of"),
        ({"num_steps": 0}, "num_steps must be an int >= 1"),
        ({"horizon": 5}, r"velocity_fn failed on a chunk of shape \(horizon, action_dim\)"),
        ({"action_dim": 2}, "action_dim must be an int >= 3"),
        ({"correct_from": 10}, r"correct_from must be an int in \[0, num_steps - 1\]"),
        ({"noise": np.zeros((3, 7))}, r"noise must have shape \(10, 7\)"),
        ({"guide_iters": 0}, "guide_iters must be a positive int, None or .auto."),
    ],
)
def test_validation(kwargs, match):
    args = dict(method="trajectory", num_steps=N, horizon=H, action_dim=D)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jaxsafe.sample(_field, jax.random.key(0), OBS, P0, OBSTACLES, CONFIG, PREDICTOR, **args)


@pytest.mark.parametrize("method", ["none", "trajectory"])
def test_nonfinite_field_is_flagged_and_neighbours_untouched(method):
    """A field that returns NaN for one sample: that sample brakes, the rest are unchanged."""

    def field(x, tau, obs):
        v = _field(x, tau, OBS)
        return jnp.where(obs[1] > 0, jnp.nan, v)  # obs[1] > 0 marks the faulty sample

    def one(key, obs):
        return jaxsafe.sample(
            field,
            key,
            obs,
            P0,
            OBSTACLES,
            CONFIG,
            PREDICTOR,
            method=method,
            horizon=H,
            action_dim=D,
        )

    run = jax.jit(jax.vmap(one))
    keys = jax.random.split(jax.random.key(9), 8)
    good = jnp.tile(OBS, (8, 1))
    bad = good.at[3, 1].set(1.0)
    clean, dirty = run(keys, good), run(keys, bad)
    rows = np.arange(8) != 3
    np.testing.assert_array_equal(np.asarray(dirty.actions)[rows], np.asarray(clean.actions)[rows])
    assert int(dirty.status[3]) == jaxsafe.Status.NONFINITE_INPUT
    assert np.all(np.isfinite(np.asarray(dirty.actions[3])))
    np.testing.assert_array_equal(np.asarray(dirty.actions[3])[:, :3], 0.0)
    assert np.all(np.asarray(clean.status)[rows] != jaxsafe.Status.NONFINITE_INPUT)
