"""The min-norm correction (paper eq. 10): against scipy SLSQP, its statuses, its gradients.

References are independent of the code under test: SLSQP with the analytic Jacobians of
`benchmarks/solver_vs_slsqp.py` (checked here against jax), hand-built trivial cases, and
central finite differences of the solver's own output for the derivatives.
"""

import functools
import importlib.util
import pathlib

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe.solvers import Status

_BENCH = pathlib.Path(__file__).parents[1] / "benchmarks" / "solver_vs_slsqp.py"
_spec = importlib.util.spec_from_file_location("solver_vs_slsqp", _BENCH)
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)

METHODS = ["sqp", "auglag", "interior"]
PREDICTOR_ARGS = dict(dt=0.05, scale=ref.STEP / 0.05)


def _instances(n, setting="paper", seed=3):
    return ref.make_instances(n, setting, seed)


def _problem(inst, dtype, gamma=0.9, d_safe=0.01):
    config = jaxsafe.SafetyConfig(
        semi_axes=jnp.asarray(ref.SEMI_AXES, dtype),
        d_safe=jnp.asarray(d_safe, dtype),
        gamma=jnp.asarray(gamma, dtype),
    )
    predictor = jaxsafe.SingleIntegrator(
        dt=jnp.asarray(PREDICTOR_ARGS["dt"], dtype),
        scale=jnp.asarray(PREDICTOR_ARGS["scale"], dtype),
    )
    obstacles = jaxsafe.Spheres(
        jnp.asarray(inst["centers"], dtype), jnp.asarray(inst["radii"], dtype)
    )
    return (
        jnp.asarray(inst["actions"], dtype),
        jnp.asarray(inst["p0"], dtype),
        obstacles,
        config,
        predictor,
    )


# One jitted solver per (method, options), shared by every test that uses them. The tests
# of a method check the method's own answer (polish=False unless asked): the fallbacks
# would hide a method that fails, and they have their own tests
# (test_fallbacks_converge_what_the_method_leaves, test_restore_blends_towards_zero_motion).
_JITTED = {}


def _jit(**options):
    options = {"polish": False, **options}
    key = tuple(sorted(options.items()))
    if key not in _JITTED:

        def run(actions, p0, obstacles, config, predictor):
            return jaxsafe.correct(actions, p0, obstacles, config, predictor, **options)

        _JITTED[key] = jax.jit(run)
    return _JITTED[key]


def test_reference_jacobian_matches_jax(x64):
    # The benchmark's analytic SLSQP Jacobian is what makes the reference fair: check it.
    inst = _instances(1)[0]
    actions, p0, obstacles, config, predictor = _problem(inst, jnp.float64)
    delta = np.random.default_rng(0).normal(0.0, 0.5, 3 * ref.H)

    def g(d):
        return jaxsafe.cbf_residuals(
            actions.at[:, :3].add(d.reshape(ref.H, 3)), p0, obstacles, config, predictor
        ).reshape(-1)

    np.testing.assert_allclose(ref.residuals_np(delta, inst, 0.9, 0.01), g(delta), atol=1e-14)
    np.testing.assert_allclose(ref.jacobian_np(delta, inst, 0.9), jax.jacfwd(g)(delta), atol=1e-13)


@pytest.mark.parametrize(
    "options",
    [
        dict(method="sqp"),
        dict(method="auglag"),
        dict(method=jaxsafe.solvers.SQP(curvature=False)),
        dict(method="linearized"),
    ],
    ids=["sqp", "auglag", "sqp-euclid", "linearized"],
)
def test_matches_slsqp(x64, options):
    # SLSQP (maxiter 50, ftol 1e-8, the paper's settings) from delta = 0 on fixed instances;
    # the bars are the issue's: feasible to 1e-6 m, objective <= 1.01 x SLSQP's.
    solve = _jit(**options)
    checked = 0
    for inst in _same_k(8, 2):
        x, ok, _ = ref.slsqp(inst, 0.9, 0.01)
        if not (ok and ref.violation_np(x, inst, 0.9, 0.01) <= 1e-6) or x @ x == 0:
            continue  # unsolved by the reference, or already safe (tested separately)
        out = solve(*_problem(inst, jnp.float64))
        delta = np.asarray(out.delta).reshape(-1)
        assert ref.violation_np(delta, inst, 0.9, 0.01) <= 1e-6
        assert delta @ delta <= 1.01 * (x @ x) + 1e-12
        assert int(out.status) in (Status.SUCCESS, Status.MAX_ITERS)
        checked += 1
    assert checked >= 4


def test_interior_matches_slsqp_but_may_pass_on_the_far_side(x64):
    # The interior point is feasible to 1e-6 m wherever SLSQP is, and within 1.01 x its
    # objective except where its Newton path crosses to the other side of an obstacle, a
    # farther local optimum (1.2 % of the paper-setting benchmark; 1 of these instances).
    solve = _jit(method="interior")
    checked, farther = 0, 0
    for inst in _same_k(8, 2):
        x, ok, _ = ref.slsqp(inst, 0.9, 0.01)
        if not (ok and ref.violation_np(x, inst, 0.9, 0.01) <= 1e-6) or x @ x == 0:
            continue
        out = solve(*_problem(inst, jnp.float64))
        delta = np.asarray(out.delta).reshape(-1)
        assert ref.violation_np(delta, inst, 0.9, 0.01) <= 1e-6
        assert int(out.status) in (Status.SUCCESS, Status.MAX_ITERS)
        farther += int(delta @ delta > 1.01 * (x @ x) + 1e-12)
        checked += 1
    assert checked >= 4 and farther <= 1


@pytest.mark.parametrize("method", METHODS)
def test_safe_chunk_returns_exactly_zero(x64, method):
    inst = _same_k(1, 2)[0]  # shares test_matches_slsqp's compiled solver
    actions, p0, obstacles, config, predictor = _problem(inst, jnp.float64)
    far = jaxsafe.Spheres(obstacles.centers + 5.0, obstacles.radii)  # 5 m away: safe
    out = _jit(method=method)(actions, p0, far, config, predictor)
    assert np.all(np.asarray(out.delta) == 0.0)
    assert np.array_equal(np.asarray(out.actions), np.asarray(actions))
    assert int(out.status) == Status.SUCCESS and bool(out.converged)
    assert int(out.iterations) == 0 and float(out.max_violation) == 0.0


@pytest.mark.parametrize("method", METHODS)
def test_single_step_mode(x64, method):
    # Only j = 1 is constrained, and B_1 depends on a_0 alone: the other rows stay exactly
    # unchanged, and the answer matches SLSQP on the single-step problem.
    inst = _instances(2)[1]
    actions, p0, obstacles, config, predictor = _problem(inst, jnp.float64)
    # Make the first step violate: aim a_0 straight at the first obstacle, fast.
    u = np.asarray(obstacles.centers[0] - p0)
    actions = actions.at[0, :3].set(jnp.asarray(8.0 * u / np.linalg.norm(u)))
    out = _jit(method=method, mode="single_step")(actions, p0, obstacles, config, predictor)
    assert np.all(np.asarray(out.delta[1:]) == 0.0)
    res = jaxsafe.cbf_residuals(out.actions, p0, obstacles, config, predictor, "single_step")
    # The solve stops at the first iterate that is feasible to feas_tol (1e-7 m in float64)
    # with a small KKT residual: that is the guarantee, not exact feasibility.
    assert float(jnp.min(res)) >= -1e-7
    assert out.multipliers.shape == (1, obstacles.radii.shape[0])

    from scipy.optimize import minimize

    def g(x):
        d = jnp.zeros((ref.H, 3)).at[0].set(jnp.asarray(x))
        return np.asarray(
            jaxsafe.cbf_residuals(
                actions.at[:, :3].add(d), p0, obstacles, config, predictor, "single_step"
            ).reshape(-1)
        )

    sl = minimize(
        lambda x: x @ x,
        np.zeros(3),
        jac=lambda x: 2 * x,
        method="SLSQP",
        constraints=[dict(type="ineq", fun=g)],
        options=dict(maxiter=100, ftol=1e-12),
    )
    assert sl.success
    obj = float(jnp.sum(out.delta**2))
    assert obj > 0 and obj <= 1.01 * float(sl.fun) + 1e-12


@pytest.mark.parametrize("method", METHODS)
def test_action_bounds(x64, method):
    # The bound binds (the unbounded correction exceeds it): the corrected chunk respects
    # |a + delta| <= bound and matches SLSQP with the same bounds.
    from scipy.optimize import minimize

    inst = _instances(4, "hard")[0]
    args = _problem(inst, jnp.float64, gamma=0.2)
    free = _jit(method=method)(*args)
    bound = 0.9 * float(jnp.max(jnp.abs(free.actions[:, :3])))
    out = _jit(method=method, action_bound=bound)(*args)
    assert float(jnp.max(jnp.abs(out.actions[:, :3]))) <= bound * (1 + 1e-12)
    assert int(out.status) == Status.SUCCESS
    assert ref.violation_np(np.asarray(out.delta).reshape(-1), inst, 0.2, 0.01) <= 1e-6
    a = np.asarray(args[0][:, :3]).reshape(-1)
    lo, hi = -bound - a, bound - a
    best = np.inf
    # SLSQP with bounds is fragile here (it can stop with "positive directional derivative"):
    # the reference is the best successful, feasible run from a few starts in the box.
    for x0 in [np.zeros(3 * ref.H)] + [
        np.clip(s, lo, hi) for s in np.random.default_rng(2).normal(0.0, 1.0, (4, 3 * ref.H))
    ]:
        sl = minimize(
            lambda x: x @ x,
            x0,
            jac=lambda x: 2 * x,
            method="SLSQP",
            bounds=list(zip(lo, hi, strict=True)),
            constraints=[
                dict(
                    type="ineq",
                    fun=lambda x: ref.residuals_np(x, inst, 0.2, 0.01),
                    jac=lambda x: ref.jacobian_np(x, inst, 0.2),
                )
            ],
            options=dict(maxiter=200, ftol=1e-10),
        )
        if sl.success and ref.violation_np(sl.x, inst, 0.2, 0.01) <= 1e-6:
            best = min(best, sl.fun)
    assert np.isfinite(best)
    assert float(jnp.sum(out.delta**2)) <= 1.01 * best
    # Non-translational dims are never touched.
    np.testing.assert_array_equal(np.asarray(out.actions[:, 3:]), np.asarray(args[0][:, 3:]))


def test_no_obstacles():
    inst = _instances(1)[0]
    actions, p0, _, config, predictor = _problem(inst, jnp.float32)
    none = jaxsafe.Spheres(np.zeros((0, 3), np.float32), np.zeros(0, np.float32))
    out = jaxsafe.correct(actions, p0, none, config, predictor)
    assert np.array_equal(np.asarray(out.actions), np.asarray(actions))
    assert out.multipliers.shape == (ref.H, 0) and int(out.status) == Status.SUCCESS
    bounded = jaxsafe.correct(actions, p0, none, config, predictor, action_bound=0.5)
    np.testing.assert_array_equal(
        np.asarray(bounded.actions[:, :3]), np.clip(np.asarray(actions[:, :3]), -0.5, 0.5)
    )


def _grad_case():
    # A chunk heading into two spheres with a non-degenerate active set (checked below).
    inst = _instances(5)[4]
    return inst


@pytest.mark.parametrize(
    "method, diff",
    [("sqp", "implicit"), ("sqp", "unrolled"), ("interior", "implicit"), ("interior", "unrolled")],
)
def test_gradients_match_finite_differences(x64, method, diff):
    inst = _grad_case()
    actions, p0, obstacles, _, predictor = _problem(inst, jnp.float64)
    weights = jnp.asarray(np.random.default_rng(7).normal(size=actions.shape))

    def solve(actions, gamma, d_safe, centers, radii):
        config = jaxsafe.SafetyConfig(semi_axes=ref.SEMI_AXES, d_safe=d_safe, gamma=gamma)
        return jaxsafe.correct(
            actions,
            p0,
            jaxsafe.Spheres(centers, radii),
            config,
            predictor,
            method=method,
            diff=diff,
            max_iters=40,
            polish=False,  # the method's own derivative
        )

    def loss(*args):
        return jnp.sum(weights * solve(*args).actions)

    args = (actions, jnp.asarray(0.9), jnp.asarray(0.01), obstacles.centers, obstacles.radii)
    solved = jax.jit(solve)
    base = solved(*args)
    assert int(base.status) == Status.SUCCESS and float(jnp.sum(base.delta**2)) > 0
    grads = jax.jit(jax.grad(loss, argnums=range(5)))(*args)

    def f(*a):  # the loss from the forward program alone, in float64 numpy
        return float(np.sum(np.asarray(weights) * np.asarray(solved(*a).actions)))

    eps = 1e-5
    rng = np.random.default_rng(11)
    for i, (arg, grad) in enumerate(zip(args, grads, strict=True)):
        # A random direction per argument: the directional derivative vs a central
        # difference. FD error ~ eps^2 |f'''| + (KKT residual ~1e-11) / eps: ~1e-6 absolute.
        v = jnp.asarray(rng.normal(size=np.shape(arg)))

        def shifted(s, i=i, v=v):
            return [a + s * v if j == i else a for j, a in enumerate(args)]

        fd = (f(*shifted(eps)) - f(*shifted(-eps))) / (2 * eps)
        ad = jnp.sum(grad * v)
        np.testing.assert_allclose(ad, fd, rtol=2e-4, atol=2e-6, err_msg=f"argument {i}")


def test_compiles_once():
    instances = _same_k(3, 2)
    traced = chex.assert_max_traces(n=1)(
        lambda *a: jaxsafe.correct(*a[:5])  # default options
    )
    solve = jax.jit(traced)
    for inst in instances[:2]:
        jax.block_until_ready(solve(*_problem(inst, jnp.float32)))
    # New gamma and d_safe values too: array leaves, so no retrace.
    args = _problem(instances[2], jnp.float32, gamma=0.5, d_safe=0.02)
    jax.block_until_ready(solve(*args))
    chex.clear_trace_counter()


def test_eager_calls_compile_once():
    """Outside jit, `correct` runs as one compiled program per signature (jaxsafe/_jit.py):
    new values of the chunk, the start, the obstacles, gamma and d_safe reuse it, where op
    by op dispatch would compile its loops again on every call."""
    base = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)
    traces = []

    def predictor(a, p):  # a user's own function: static, the cache keys on it
        traces.append(1)
        return base(a, p)

    for i, inst in enumerate(_same_k(3, 2)):
        a, p, obstacles, config = _problem(inst, jnp.float32, gamma=0.9 - 0.2 * i)[:4]
        out = jaxsafe.correct(a, p, obstacles, config, predictor)
        assert float(out.max_violation) <= 1e-5  # the float32 feasibility tolerance, metres
        if i == 0:
            first = len(traces)
    assert len(traces) == first


def _interior_lanes(n, seed):
    """n random paper instances padded to K = 4 (float64), as vmap arguments (actions, p0,
    centers, radii), and `one(a, p, c, r, feas_tol=None, **options)`: `correct` by the
    interior point alone on one of them (the fallbacks are tested on their own)."""
    stack = ref._stack(ref.make_instances(n, "paper", seed), jnp.float64)
    config = jaxsafe.SafetyConfig(
        semi_axes=jnp.asarray(ref.SEMI_AXES), d_safe=jnp.asarray(0.01), gamma=jnp.asarray(0.9)
    )
    predictor = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)

    def one(a, p, c, r, feas_tol=None, **options):
        return jaxsafe.correct(
            a,
            p,
            jaxsafe.Spheres(c, r),
            config,
            predictor,
            method="interior",
            polish=False,
            feas_tol=feas_tol,
            **options,
        )

    return (stack["actions"], stack["p0"], stack["centers"], stack["radii"]), one


def test_interior_batch_equals_single_calls(x64, monkeypatch):
    # Under vmap the interior point solves the whole batch in one kernel call, lanes
    # trailing, on the CPU padded to an odd multiple of 16 lanes with copies of the first
    # chunk, and from 128 lanes on, whenever at most a quarter of a batch's lanes still run,
    # gathers those into a batch of about a quarter of the size, rounded up to such a count
    # (600 -> 624 lanes, then 176 -> 48; jaxsafe.solvers.interior's compaction) and scatters
    # the answers back. Batches above _TILE_LANES run in tiles, one kernel call each: here
    # 256, so 3 tiles of 208 lanes (24 of them padding) compacted to 80. Each lane's
    # iterates are its own,
    # so a batch must give every instance the answer of its own single call. The lanes'
    # arithmetic is the same elementwise arithmetic, but XLA may contract or order it
    # differently when vectorised; a lane then stops on the other side of the KKT tolerance
    # (1e-7 in float64) and its delta moves by about that, so 1e-6 action units, far below
    # what mixing up lanes would give (deltas of O(0.1-1)).
    from jaxsafe.solvers import interior as _interior

    args, one = _interior_lanes(600, 11)
    # What this test relies on, not the tuning values: one padded tile, then several.
    tiles, lanes = _interior._tiling(600)
    assert tiles == 1 and lanes > 600
    whole = jax.jit(jax.vmap(one))(*args)
    # Each variant's program must be traced anew with its layout: `correct` is one cached
    # program per static signature, so each gets its own feasibility tolerance (static),
    # the default's value to within 1e-9 of it, and records the layout it is traced with.
    layouts = []
    tiling = _interior._tiling
    monkeypatch.setattr(
        _interior, "_tiling", lambda num: layouts.append(tiling(num)) or tiling(num)
    )
    monkeypatch.setattr(_interior, "_TILE_LANES", 256)
    tiled = jax.jit(jax.vmap(functools.partial(one, feas_tol=1e-7)))(*args)
    assert layouts and all(t > 1 and t * n > 600 for t, n in layouts)
    # The accelerators' layout: one kernel on the whole batch, no compaction stages.
    stages = []
    monkeypatch.setattr(_interior, "_compaction_sizes", lambda num: stages.append(num) or ())
    monkeypatch.setattr(_interior, "_tiling", lambda num: (1, num))
    plain = jax.jit(jax.vmap(functools.partial(one, feas_tol=1e-7 * (1 + 1e-9))))(*args)
    assert 600 in stages  # (0: the unbatched form, traced for its shapes)
    # The single calls one after another in one program (lax.map: no vmap, so no batching
    # rule; each instance runs the unbatched solver).
    single = jax.jit(lambda *a: jax.lax.map(lambda xs: one(*xs), a))(*args)
    for batched in (whole, tiled, plain):
        assert (np.asarray(batched.iterations) > 10).sum() >= 10  # the last stages ran
        np.testing.assert_allclose(batched.delta, single.delta, atol=1e-6, rtol=0)
        np.testing.assert_allclose(batched.max_violation, single.max_violation, atol=1e-9)
        assert np.abs(np.asarray(batched.iterations) - np.asarray(single.iterations)).max() <= 1


def test_interior_layout_by_backend(monkeypatch):
    # On the CPU a batch is padded, tiled and compacted (an iteration costs in proportion
    # to its lanes there); on an accelerator it is one kernel of the lanes given, with no
    # compaction stages (an iteration costs its launches; each stage is another compiled
    # copy of the iteration).
    from jaxsafe.solvers import interior as _interior

    assert _interior._compaction_sizes(1024)
    assert _interior._tiling(8192)[0] > 1
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert _interior._compaction_sizes(1024) == ()
    assert _interior._compaction_sizes(65536) == ()
    assert _interior._tiling(8192) == (1, 8192)


def _batch(instances, dtype):
    k = instances[0]["radii"].shape[0]
    assert all(i["radii"].shape[0] == k for i in instances)
    stack = ref._stack(instances, dtype)
    return stack


def _same_k(n, k, setting="paper"):
    out = [i for i in ref.make_instances(60, setting, 5) if i["radii"].shape[0] == k]
    return out[:n]


@pytest.fixture(scope="module")
def batched_sqp():
    config = jaxsafe.SafetyConfig()
    predictor = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)

    def one(a, p, c, r):
        return jaxsafe.correct(a, p, jaxsafe.Spheres(c, r), config, predictor)

    return jax.jit(jax.vmap(one)), jax.jit(one)


def test_vmap_equals_per_sample(batched_sqp):
    batched, single = batched_sqp
    b = _batch(_same_k(4, 2), jnp.float32)
    out = batched(b["actions"], b["p0"], b["centers"], b["radii"])
    for i in range(4):
        one = single(b["actions"][i], b["p0"][i], b["centers"][i], b["radii"][i])
        # Batched and unbatched programs may fuse differently: float32 rounding only.
        np.testing.assert_allclose(out.actions[i], one.actions, rtol=1e-4, atol=1e-5)
        assert int(out.status[i]) == int(one.status)


def test_nonfinite_and_unsafe_start_are_flagged(batched_sqp):
    batched, _ = batched_sqp
    insts = _same_k(5, 2)
    clean = _batch(insts[:4], jnp.float32)
    # Sample 1 gets a NaN action; sample 2 starts inside obstacle 0 (B_0 < 0).
    dirty = dict(clean)
    dirty["actions"] = clean["actions"].at[1, 3, 0].set(jnp.nan)
    dirty["p0"] = clean["p0"].at[2].set(clean["centers"][2, 0])
    out = batched(dirty["actions"], dirty["p0"], dirty["centers"], dirty["radii"])
    # Reference run: the bad samples replaced by a fifth, fine instance.
    other = _batch([insts[0], insts[4], insts[4], insts[3]], jnp.float32)
    ref_out = batched(other["actions"], other["p0"], other["centers"], other["radii"])
    assert int(out.status[1]) == Status.NONFINITE_INPUT and not bool(out.converged[1])
    assert int(out.status[2]) == Status.START_UNSAFE
    for field in ("actions", "delta", "multipliers"):
        assert np.all(np.isfinite(np.asarray(getattr(out, field))))
    assert float(out.max_violation[1]) == np.inf  # documented: unknown
    np.testing.assert_array_equal(np.asarray(out.delta[1]), 0.0)
    for i in (0, 3):  # neighbours are bit-identical
        for field in out._fields:
            np.testing.assert_array_equal(
                np.asarray(getattr(out, field)[i]), np.asarray(getattr(ref_out, field)[i])
            )

    # Gradients with respect to a shared parameter stay finite despite the NaN sample.
    def total(gamma):
        config = jaxsafe.SafetyConfig(gamma=gamma)
        pred = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)

        def one(a, p, c, r):
            return jaxsafe.correct(a, p, jaxsafe.Spheres(c, r), config, pred).actions

        return jnp.sum(
            jax.vmap(one)(dirty["actions"], dirty["p0"], dirty["centers"], dirty["radii"])
        )

    assert np.isfinite(float(jax.jit(jax.grad(total))(jnp.float32(0.9))))


@pytest.mark.parametrize("method", METHODS)
def test_warm_start_from_solution(x64, method):
    inst = _same_k(2, 2)[1]
    args = _problem(inst, jnp.float64)
    first = _jit(method=method)(*args)
    assert int(first.status) == Status.SUCCESS
    again = jaxsafe.correct(*args, method=method, init=first, polish=False)
    assert int(again.iterations) <= 1
    np.testing.assert_allclose(again.delta, first.delta, atol=1e-8)


def test_validation_names_the_argument():
    inst = _instances(1)[0]
    actions, p0, obstacles, config, predictor = _problem(inst, jnp.float32)
    cases = [
        (dict(actions=actions[:, :2]), "actions"),
        (dict(p0=p0[:2]), "p0"),
        (dict(max_iters=0), "max_iters"),
        (dict(method="newton"), "method"),
        (dict(mode="sideways"), "mode"),
        (dict(action_bound=-1.0), "action_bound"),
        (dict(diff="magic"), "diff"),
        (dict(polish=jnp.ones(2, bool)), "polish"),
        (dict(method=jaxsafe.solvers.Linearized(inner=jaxsafe.solvers.Interior())), "inner"),
        (dict(method=jaxsafe.solvers.Linearized(inner_fallbacks="yes")), "inner_fallbacks"),
        (dict(polish="yes"), "polish"),
        (dict(max_iters=jnp.asarray(0)), "max_iters"),
    ]
    for change, name in cases:
        call = dict(actions=actions, p0=p0, obstacles=obstacles, config=config, predictor=predictor)
        options = {k: v for k, v in change.items() if k not in call}
        call.update({k: v for k, v in change.items() if k in call})
        with pytest.raises(ValueError, match=name):
            jaxsafe.correct(**call, **options)


@pytest.mark.parametrize("method", ["sqp", "auglag", "interior", "linearized"])
def test_every_solver_follows_the_one_chain_definition(x64, method, monkeypatch):
    # barriers.chain_weights is the chain's one definition. Replace it by a stricter rate,
    # B_j >= (1 - gamma / 2) B_{j-1}: every solver must then solve exactly the problem that
    # eq. 9 poses at gamma / 2 (0.9 / 2 is exact in binary, so the weights are the same
    # numbers and the answers agree to rounding), and not the problem at gamma.
    from jaxsafe import barriers

    instances = _same_k(4, 2)
    b = _batch(instances, jnp.float64)
    predictor = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)

    def solve_at(gamma, a, p, c, r):
        config = jaxsafe.SafetyConfig(
            semi_axes=jnp.asarray(ref.SEMI_AXES), d_safe=jnp.asarray(0.01), gamma=gamma
        )
        # The method's own answer (no fallbacks, which would solve the patched chain too).
        return jaxsafe.correct(
            a, p, jaxsafe.Spheres(c, r), config, predictor, method=method, polish=False
        )

    def program():
        # gamma is an argument: one program serves both gammas.
        return jax.jit(jax.vmap(solve_at, in_axes=(None, 0, 0, 0, 0)))

    original = program()

    def solve(gamma, prog=original):
        return prog(gamma, b["actions"], b["p0"], b["centers"], b["radii"])

    at_half = solve(jnp.asarray(0.45))
    at_full = solve(jnp.asarray(0.9))
    weights = barriers.chain_weights
    monkeypatch.setattr(barriers, "chain_weights", lambda g: weights(g / 2.0))
    # `correct` keeps its traced programs (jaxsafe/_jit.py): drop them, so that the patched
    # chain is traced anew.
    jax.clear_caches()
    patched = solve(jnp.asarray(0.9), program())
    np.testing.assert_allclose(patched.delta, at_half.delta, atol=1e-9, rtol=0)
    assert np.asarray(patched.status).tolist() == np.asarray(at_half.status).tolist()
    # The stricter chain asks for more: the two problems' answers differ.
    assert float(np.max(np.abs(np.asarray(at_full.delta) - np.asarray(at_half.delta)))) > 1e-3
    for i, inst in enumerate(instances):
        delta = np.asarray(patched.delta[i]).reshape(-1)
        assert ref.violation_np(delta, inst, 0.45, 0.01) <= 1e-6


class _Shifted:
    """A user's own integrator: p_{j+1} = p_j + c * a_j[:3] + b, declared affine."""

    def __init__(self, gains, drift):
        self.gains, self.drift = jnp.asarray(gains), jnp.asarray(drift)

    def __call__(self, actions, p0):
        steps = self.gains[None] * actions[:, :3] + self.drift
        return p0[None] + jnp.concatenate([jnp.zeros((1, 3)), jnp.cumsum(steps, axis=0)])

    def step_gains(self, actions):
        return self.gains


def test_auto_picks_by_structure():
    from jaxsafe.scenes.point_robot import PlanarIntegrator

    affine = [jaxsafe.SingleIntegrator(), PlanarIntegrator(), _Shifted([0.01, 0.02, 0.0], 1e-3)]
    for predictor in affine:
        assert isinstance(predictor, jaxsafe.dynamics.AffinePredictor)
        assert jaxsafe.solvers.resolve_method("auto", predictor).name == "interior"
    generic = lambda a, p: jaxsafe.SingleIntegrator()(a, p)  # noqa: E731
    assert jaxsafe.solvers.resolve_method("auto", generic).name == "auglag"

    class Costly(_TwoLinkArm):
        costly = True

    assert jaxsafe.solvers.resolve_method("auto", Costly()).name == "linearized"
    from jaxsafe.dynamics.mjx import MJXPredictor

    assert jaxsafe.dynamics.protocol.is_costly(MJXPredictor)  # declared by the class
    assert jaxsafe.solvers.resolve_method("sqp", affine[0]).name == "sqp"
    options = jaxsafe.solvers.SQP(max_iters=7)
    assert jaxsafe.solvers.resolve_method(options, generic) is options


def test_declared_step_gains_are_the_predictors():
    # The contract the interior point relies on: the points move by step_gains * a_j[:3]
    # per step (checked by a jvp of the predictor itself, with a normaliser whose slopes
    # differ per axis, and for the planar and a user's integrator).
    from jaxsafe.scenes.point_robot import PlanarIntegrator

    rng = np.random.default_rng(0)
    quantile = jaxsafe.QuantileNormalizer(rng.uniform(-2, -1, 7), rng.uniform(1, 3, 7))
    for predictor in (
        jaxsafe.SingleIntegrator(normalizer=quantile),
        PlanarIntegrator(),
        _Shifted([0.01, 0.02, 0.0], 1e-3),
    ):
        a = jnp.asarray(rng.normal(size=(H_TEST, 7)), jnp.float32)
        da = jnp.asarray(rng.normal(size=(H_TEST, 7)), jnp.float32)
        _, dp = jax.jvp(lambda x, pr=predictor: pr(x, jnp.zeros(3)), (a,), (da,))
        gains = predictor.step_gains(a)
        steps = gains[None] * da[:, :3]
        expect = jnp.concatenate([jnp.zeros((1, 3)), jnp.cumsum(steps, axis=0)])
        np.testing.assert_allclose(dp, expect, rtol=1e-5, atol=1e-7)


H_TEST = 10


def test_interior_serves_a_users_affine_predictor(x64):
    # The banded method on a predictor that is not the SingleIntegrator: its answer is the
    # dense SQP's (the same problem), feasible, and converged.
    predictor = _Shifted([0.01, 0.012, 0.008], 2e-4)
    config = jaxsafe.SafetyConfig()
    b = _batch(_same_k(6, 2), jnp.float64)

    def solve(method):
        def one(a, p, c, r):
            return jaxsafe.correct(
                a, p, jaxsafe.Spheres(c, r), config, predictor, method=method, polish=False
            )

        return jax.jit(jax.vmap(one))(b["actions"], b["p0"], b["centers"], b["radii"])

    banded, dense = solve("auto"), solve("sqp")
    checked = 0
    for i in range(b["actions"].shape[0]):
        if int(dense.status[i]) != Status.SUCCESS or not np.any(np.asarray(dense.delta[i])):
            continue
        assert int(banded.status[i]) == Status.SUCCESS
        assert float(banded.max_violation[i]) <= 1e-7
        objective = float(jnp.sum(banded.delta[i] ** 2))
        assert objective <= 1.01 * float(jnp.sum(dense.delta[i] ** 2)) + 1e-12
        checked += 1
    assert checked >= 3


def test_fallbacks_converge_what_the_method_leaves(x64):
    # With a budget of 2 iterations the interior point leaves most chunks unconverged; the
    # fallbacks (SQP from its answer, then the zero-motion blend) must turn every one of
    # them into a converged or at least feasible answer, batched as single, and never
    # INFEASIBLE: every instance starts outside all margins, so zero motion is feasible.
    # One program per K with the fallbacks' traced switch (the sampler's): all off, all
    # on, and every other lane, which must give each lane the answer its switch names.
    instances = _same_k(8, 2) + _same_k(8, 3)
    config = jaxsafe.SafetyConfig(semi_axes=jnp.asarray(ref.SEMI_AXES))
    predictor = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)
    method = jaxsafe.solvers.Interior(max_iters=2)

    @jax.jit
    @jax.vmap
    def solve(a, p, c, r, on):
        return jaxsafe.correct(
            a, p, jaxsafe.Spheres(c, r), config, predictor, method=method, polish=on
        )

    @jax.jit
    @jax.vmap
    def later(bare, a, p, c, r):
        # The fallbacks on their own, on the method's answer (the sampler's order).
        obstacles = jaxsafe.Spheres(c, r)
        return jaxsafe.solvers.polish(bare, a, p, obstacles, config, predictor, method=method)

    for k in (2, 3):
        b = _batch([i for i in instances if i["radii"].shape[0] == k], jnp.float64)
        n = b["actions"].shape[0]
        args = (b["actions"], b["p0"], b["centers"], b["radii"])
        bare, polished = solve(*args, jnp.zeros(n, bool)), solve(*args, jnp.ones(n, bool))
        bare_status = np.asarray(bare.status)
        assert np.sum(bare_status != Status.SUCCESS) >= 3  # the budget does leave work
        status = np.asarray(polished.status)
        assert np.all(status != Status.INFEASIBLE)
        assert np.mean(status == Status.SUCCESS) >= 0.75
        assert float(np.max(polished.max_violation)) <= 1e-7
        if k == 2:  # one K: the check compiles the whole chain again
            for got, want in zip(later(bare, *args), polished, strict=True):
                np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        # Converged lanes are untouched by the fallbacks.
        done = bare_status == Status.SUCCESS
        np.testing.assert_array_equal(
            np.asarray(polished.delta)[done], np.asarray(bare.delta)[done]
        )
        on = np.arange(n) % 2 == 0
        assert np.any(~done & on) and np.any(~done & ~on)
        switched = solve(*args, jnp.asarray(on))
        for field in ("delta", "status", "iterations", "max_violation"):
            got, want_on, want_off = (
                np.asarray(getattr(c, field)) for c in (switched, polished, bare)
            )
            lanes = on.reshape((-1,) + (1,) * (got.ndim - 1))
            np.testing.assert_array_equal(got, np.where(lanes, want_on, want_off))


def test_any_lane_is_one_predicate_for_the_batch():
    # The fallbacks' gate: under vmap one bool for the whole batch, so that a cond on it
    # stays a branch (skipped where no chunk needs it) instead of running both sides.
    from jaxsafe.solvers import problem

    def bump_if_any(m, x):
        return jax.lax.cond(problem.any_lane(m), lambda v: v + 1.0, lambda v: v, x)

    x = jnp.arange(4.0)
    some, none = jnp.asarray([False, True, False, False]), jnp.zeros(4, bool)
    np.testing.assert_array_equal(jax.vmap(bump_if_any)(some, x), x + 1.0)
    np.testing.assert_array_equal(jax.vmap(bump_if_any)(none, x), x)
    assert bool(problem.any_lane(True)) and not bool(problem.any_lane(False))
    prims = {e.primitive.name for e in jax.make_jaxpr(jax.vmap(bump_if_any))(some, x).eqns}
    assert "cond" in prims and "select_n" not in prims
    # Nested batches (a sweep over settings of a batch of draws): one predicate too.
    grid = jnp.zeros((3, 4), bool).at[2, 1].set(True)
    nested = jax.vmap(jax.vmap(bump_if_any))
    np.testing.assert_array_equal(nested(grid, jnp.zeros((3, 4))), jnp.ones((3, 4)))
    np.testing.assert_array_equal(nested(grid & False, jnp.zeros((3, 4))), jnp.zeros((3, 4)))
    prims = {e.primitive.name for e in jax.make_jaxpr(nested)(grid, jnp.zeros((3, 4))).eqns}
    assert "cond" in prims and "select_n" not in prims


def test_restore_blends_towards_zero_motion(x64):
    # The last fallback on its own: from a wildly infeasible correction it returns one that
    # satisfies the chain, along the segment towards zero motion.
    from jaxsafe.solvers import problem

    inst = _same_k(1, 2)[0]
    actions, p0, obstacles, config, predictor = _problem(inst, jnp.float64)
    prob = problem.Problem(actions, p0, obstacles, config, [], None)
    bad = jnp.asarray(ref.STEP * 0 + 3.0) * jnp.ones((ref.H, 3))
    g_bad = problem.residuals(prob, predictor, "trajectory", bad)
    assert float(jnp.min(g_bad)) < 0
    delta, found = problem.restore(prob, predictor, "trajectory", bad, 1e-7)
    assert bool(found)
    assert float(jnp.min(problem.residuals(prob, predictor, "trajectory", delta))) >= -1e-7
    scale = (actions[:, :3] + delta) / (actions[:, :3] + bad)
    np.testing.assert_allclose(scale, scale[0, 0], rtol=1e-9)  # one blend factor t
    assert 0.0 <= float(scale[0, 0]) < 1.0


def test_every_status_explains_itself():
    for status in Status:
        assert len(status.message) > 40
    assert "max_iters" in Status.MAX_ITERS.message


class _TwoLinkArm:
    """A predictor that returns an `ArmTrajectory` (no MJX): the single integrator's
    end effector and one capsule from 0.15 m behind it to 0.05 m behind it (along -x)."""

    def __init__(self):
        self.inner = jaxsafe.SingleIntegrator()

    def __call__(self, actions, p0):
        ee = self.inner(actions, p0)
        back = jnp.asarray([-0.15, 0.0, 0.0], ee.dtype)
        near = jnp.asarray([-0.05, 0.0, 0.0], ee.dtype)
        return jaxsafe.ArmTrajectory(
            ee=ee,
            seg_a=(ee + back[None, :])[:, None, :],
            seg_b=(ee + near[None, :])[:, None, :],
            radii=jnp.asarray([0.02], ee.dtype),
        )


@pytest.mark.parametrize(
    ("method", "mode"),
    [("auglag", "trajectory"), ("sqp", "single_step"), ("linearized", "trajectory")],
)
def test_dense_methods_serve_an_arm_predictor(x64, method, mode):
    # The link, not the end effector, runs into the obstacle (a chunk moving in -x): the
    # whole-arm chain must hold after the correction, inside the action bound.
    pred = _TwoLinkArm()
    config = jaxsafe.SafetyConfig()
    obstacles = jaxsafe.Spheres(centers=[[-0.218, 0.0, 0.0]], radii=[0.03])  # link B_0 = 8 mm
    chunk = jnp.zeros((10, 7)).at[:, 0].set(-0.9)
    p0 = jnp.zeros(3)
    before = jaxsafe.cbf_residuals(chunk, p0, obstacles, config, pred, mode)
    assert before.shape == (10 if mode == "trajectory" else 1, 2)
    assert float(before[:, 1].min()) < 0 <= float(before[:, 0].min())  # only the link
    fixed = jax.jit(
        lambda c, p: jaxsafe.correct(
            c, p, obstacles, config, pred, mode=mode, method=method, action_bound=1.0
        )
    )(chunk, p0)
    after = jaxsafe.cbf_residuals(fixed.actions, p0, obstacles, config, pred, mode)
    assert int(fixed.status) == Status.SUCCESS
    assert float(after.min()) >= -1e-7
    assert float(jnp.abs(fixed.actions[:, :3]).max()) <= 1.0 + 1e-9
    assert float(jnp.linalg.norm(fixed.delta)) > 0


def test_interior_keeps_stepping_where_the_newton_matrix_nears_float32_limits():
    # Found on the solver benchmark's 1,000 paper instances (seed 0): near the end of these
    # solves the active rows' lam / s passed 1e6, the float32 block Cholesky failed, and
    # every later step failed the same way, so the lane kept its iterate a little above
    # the KKT tolerance to the end of any budget (200 iterations included). With the CBF
    # rows' slacks floored at lam / 1e5 each converges by itself, without the fallbacks.
    stuck = [ref.make_instances(1000, "paper", 0)[i] for i in (190, 541, 712)]
    solve = _jit(method=jaxsafe.solvers.Interior(max_iters=200))
    for inst in stuck:
        out = solve(*_problem(inst, jnp.float32))
        assert int(out.status) == Status.SUCCESS, (int(out.status), float(out.kkt_residual))
        assert int(out.iterations) < 200


def test_fallbacks_finish_the_lanes_the_interior_point_leaves_near_the_optimum():
    # Found on the solver benchmark's 1,000 paper instances (seed 0, float32): these four
    # are the ones the interior point leaves unconverged after 20 iterations in the
    # benchmark's batch (single calls differ in the last bits; on 139 the Newton steps
    # with the Lagrangian's curvature cycle without converging, even with 200). The
    # default's fallbacks (Gauss-Newton interior steps from that answer, then SQP) must
    # converge every one, near the optimum: within 1 % of SLSQP's objective in float64 from
    # zero (the benchmark's quality bar), where a farther local optimum of the nonconvex
    # chain would be several percent off (7 % for 897 from a cold Gauss-Newton start).
    instances = ref.make_instances(1000, "paper", 0)
    bare, default = _jit(), _jit(polish=True)
    for i in (139, 633, 640, 897):
        args = _problem(instances[i], jnp.float32)
        if i == 139:
            assert int(bare(*args).status) == Status.MAX_ITERS
        out = default(*args)
        assert int(out.status) == Status.SUCCESS, (i, int(out.status))
        x, ok, _ = ref.slsqp(instances[i], 0.9, 0.01, maxiter=200)
        assert ok, i
        got = float(np.sum(np.asarray(out.delta, np.float64) ** 2))
        assert got <= 1.01 * float(x @ x), (i, got, float(x @ x))


def test_chunks_aimed_at_an_obstacle_centre_converge():
    # A straight chunk aimed at a sphere's centre is the chain's symmetric case: passing
    # left and right are equally good, and a method can stop at a poor stationary point
    # between them. The default solve (method and fallbacks) must still converge on every
    # such chunk, in float32. Random directions, distances, radii and gamma.
    rng = np.random.default_rng(11)
    n = 32
    ang = rng.uniform(-np.pi, np.pi, n)
    u = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], 1)
    speed = rng.uniform(2.0, 4.0, n)  # units per step: the chunk travels 0.2-0.4 m
    actions = np.zeros((n, ref.H, ref.D))
    actions[:, :, :3] = (speed[:, None] * u)[:, None, :]
    p0 = rng.uniform(-0.2, 0.2, (n, 3))
    reach = rng.uniform(0.2, 0.3, n)  # metres to the centre, beyond the start's margin
    centres = (p0 + reach[:, None] * u)[:, None, :]
    radii = rng.uniform(0.02, 0.05, (n, 1))
    gamma = rng.uniform(0.2, 0.95, n)
    predictor = jaxsafe.SingleIntegrator(**PREDICTOR_ARGS)

    def one(a, p, c, r, g):
        config = jaxsafe.SafetyConfig(semi_axes=jnp.asarray(ref.SEMI_AXES), gamma=g)
        return jaxsafe.correct(a, p, jaxsafe.Spheres(c, r), config, predictor)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    out = jax.jit(jax.vmap(one))(*map(f32, (actions, p0, centres, radii, gamma)))
    status = np.asarray(out.status)
    assert np.all(status == Status.SUCCESS), (np.bincount(status), gamma[status != 0])


class _PlanarTwoJointArm:
    """A nonlinear predictor: a planar arm of two links (0.3, 0.25 m) whose joints turn
    `rate` rad per action unit per step (a[:, 0], a[:, 1]), its end effector lifted 0.01 m
    per unit of a[:, 2]; p0 = (q1, q2, z). At 0.05 a 10-step chunk at speed 1 turns a joint
    by 0.5 rad, more than an arm's joints turn within one chunk."""

    def __init__(self, rate=0.05):
        self.rate = rate

    def __call__(self, actions, p0):
        zero = jnp.zeros((1, 3), actions.dtype)
        steps = jnp.concatenate([zero, jnp.cumsum(actions[:, :3], axis=0)])
        q = p0[None, :2] + self.rate * steps[:, :2]
        z = p0[2] + 0.01 * steps[:, 2]
        x = 0.3 * jnp.cos(q[:, 0]) + 0.25 * jnp.cos(q[:, 0] + q[:, 1])
        y = 0.3 * jnp.sin(q[:, 0]) + 0.25 * jnp.sin(q[:, 0] + q[:, 1])
        return jnp.stack([x, y, z], axis=1)


def _planar_arm_chunks(pred, seed, n=16):
    """n random chunks of the planar arm with a sphere centre on each one's own path (at
    step 6, jittered by 1 cm, in the plane): (actions, p0, centers) as numpy arrays."""
    rng = np.random.default_rng(seed)
    p0 = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(0.5, 1.5, n), np.zeros(n)], 1)
    actions = rng.normal(0.0, 0.7, (n, 10, 7))
    actions[:, :, 0] += 1.0
    path = np.asarray(jax.vmap(pred)(jnp.asarray(actions), jnp.asarray(p0)))
    centers = (path[:, 6] + rng.normal(0.0, 0.01, (n, 3))) * np.asarray([1.0, 1.0, 0.0])
    return actions, p0, centers, path


def test_linearized_solves_a_nonlinear_predictor_as_slsqp_does(x64):
    # Random chunks of the planar arm, each aimed through a sphere placed on its own path:
    # every chunk the sequential linearisation reports SUCCESS is feasible on the true
    # predictor and within 1.01 x the objective of SLSQP (from zero, on the true problem)
    # unless it found the other side of the obstacle; it converges where SLSQP does. (Its
    # rounds converge linearly, at a rate set by the predictor's curvature times the
    # multipliers: at twice this arm's rate, 16 of 57 chunks needed more than 20 rounds,
    # and say MAX_ITERS; docs/solvers.md.)
    from scipy.optimize import minimize

    pred = _PlanarTwoJointArm()
    config = jaxsafe.SafetyConfig(gamma=0.5, d_safe=0.01)
    n = 16
    actions, p0, centers, _ = _planar_arm_chunks(pred, 0, n)
    radii = np.full((n, 1), 0.02)

    def one(a, p, c, r):
        return jaxsafe.correct(a, p, jaxsafe.Spheres(c[None], r), config, pred, method="linearized")

    out = jax.jit(jax.vmap(one))(*map(jnp.asarray, (actions, p0, centers, radii)))
    residuals = jax.jit(
        lambda x, a, p, c, r: jaxsafe.cbf_residuals(
            a.at[:, :3].add(x.reshape(10, 3)), p, jaxsafe.Spheres(c[None], r), config, pred
        ).reshape(-1)
    )
    jac = jax.jit(jax.jacfwd(residuals))
    status = np.asarray(out.status)
    solved = farther = 0
    for i in range(n):
        if status[i] == Status.START_UNSAFE:
            continue
        data = tuple(jnp.asarray(v[i]) for v in (actions, p0, centers, radii))
        ref_x = minimize(
            lambda x: x @ x,
            np.zeros(30),
            jac=lambda x: 2.0 * x,
            method="SLSQP",
            constraints=[
                dict(
                    type="ineq",
                    fun=lambda x, data=data: np.asarray(residuals(jnp.asarray(x), *data)),
                    jac=lambda x, data=data: np.asarray(jac(jnp.asarray(x), *data)),
                )
            ],
            options=dict(maxiter=100, ftol=1e-10),
        )
        ref_ok = ref_x.success and np.min(residuals(jnp.asarray(ref_x.x), *data)) >= -1e-7
        delta = np.asarray(out.delta[i]).reshape(-1)
        if status[i] == Status.SUCCESS:
            assert float(np.min(residuals(jnp.asarray(delta), *data))) >= -1e-7
            if ref_ok:
                solved += 1
                farther += int(delta @ delta > 1.01 * (ref_x.x @ ref_x.x) + 1e-12)
        else:
            assert not ref_ok, (i, int(status[i]))
    assert solved >= 8 and farther <= 1


def test_linearized_rounds_take_the_fallbacks_switch(x64):
    # With `inner_fallbacks`, the sequential linearisation runs its fallbacks inside its
    # rounds, on its model, so `polish` must reach those inner solves: off (the
    # sampler's guidance steps), no fallback runs anywhere; per lane, a traced switch
    # gives each lane the answer its switch names. A chunk whose start is inside a
    # margin runs its rounds without them whatever the switch (no fallback can make its
    # chain hold). The inner augmented Lagrangian gets 1 outer iteration, so that its
    # fallbacks have work to do.
    pred = _PlanarTwoJointArm()
    config = jaxsafe.SafetyConfig(gamma=0.5, d_safe=0.01)
    method = jaxsafe.solvers.Linearized(
        inner=jaxsafe.solvers.AugLag(max_iters=1), inner_fallbacks=True
    )
    n = 16
    actions, p0, centers, path = _planar_arm_chunks(pred, 3, n)
    centers[:3] = path[:3, 0] * np.asarray([1.0, 1.0, 0.0])  # three starts inside a margin
    radii = np.full((n, 1), 0.02)

    @jax.jit
    @jax.vmap
    def solve(a, p, c, r, on):
        return jaxsafe.correct(
            a, p, jaxsafe.Spheres(c[None], r), config, pred, method=method, polish=on
        )

    args = tuple(map(jnp.asarray, (actions, p0, centers, radii)))
    bare, polished = solve(*args, jnp.zeros(n, bool)), solve(*args, jnp.ones(n, bool))
    bare_status, status = np.asarray(bare.status), np.asarray(polished.status)
    assert np.all(bare_status[:3] == Status.START_UNSAFE)
    assert np.all(status[:3] == Status.START_UNSAFE)
    np.testing.assert_array_equal(np.asarray(polished.delta)[:3], np.asarray(bare.delta)[:3])
    # The switch reaches the rounds: their fallbacks converge chunks the bare rounds leave.
    assert np.sum(bare_status[3:] != Status.SUCCESS) >= 3
    assert np.sum(status[3:] == Status.SUCCESS) > np.sum(bare_status[3:] == Status.SUCCESS)
    on = np.arange(n) % 2 == 0
    switched = solve(*args, jnp.asarray(on))
    for field in ("delta", "status", "iterations", "max_violation"):
        got, want_on, want_off = (np.asarray(getattr(c, field)) for c in (switched, polished, bare))
        lanes = on.reshape((-1,) + (1,) * (got.ndim - 1))
        np.testing.assert_array_equal(got, np.where(lanes, want_on, want_off))


@pytest.mark.parametrize("name", ["sqp", "auglag", "linearized"])
def test_a_traced_budget_is_the_static_one(x64, name):
    # A budget given as an int array is data (one program for every budget, as the
    # sampler's guidance and last corrections share one): per lane of a vmap, each
    # lane's answer is the answer of a static `max_iters` of its own budget. Random
    # chunks of the planar arm aimed through spheres, budgets 1 and 3 (most lanes stop
    # on the budget), without the fallbacks (which have budgets of their own). float64,
    # so that the two compilations agree to rounding (1e-9 on O(0.1) corrections after a
    # few iterations).
    pred = _PlanarTwoJointArm()
    config = jaxsafe.SafetyConfig(gamma=0.5, d_safe=0.01)
    n = 12
    actions, p0, centers, _ = _planar_arm_chunks(pred, 5, n)
    radii = np.full((n, 1), 0.02)
    args = tuple(map(jnp.asarray, (actions, p0, centers, radii)))
    budgets = np.where(np.arange(n) % 2 == 0, 1, 3)

    def one(a, p, c, r, budget):
        spheres = jaxsafe.Spheres(c[None], r)
        return jaxsafe.correct(
            a, p, spheres, config, pred, method=name, max_iters=budget, polish=False
        )

    traced = _traced_against_static_budgets(one, args, budgets)
    assert np.any(np.asarray(traced.status) != Status.SUCCESS)  # some lanes ran out


def _traced_against_static_budgets(one, args, budgets):
    """`one(*lane, budget)` vmapped with the per-lane int array `budgets` against one static
    budget per distinct value: equal statuses and iterations, delta to 1e-9 (float64),
    no lane past its budget. Returns the traced call's `Correction`."""
    traced = jax.jit(jax.vmap(one))(*args, jnp.asarray(budgets, jnp.int32))
    for b in np.unique(budgets).tolist():
        static = jax.jit(jax.vmap(lambda a, p, c, r, b=b: one(a, p, c, r, b)))(*args)
        lanes = budgets == b
        for field in ("status", "iterations"):
            np.testing.assert_array_equal(
                np.asarray(getattr(traced, field))[lanes],
                np.asarray(getattr(static, field))[lanes],
                err_msg=f"{field}, budget {b}",
            )
        np.testing.assert_allclose(
            np.asarray(traced.delta)[lanes], np.asarray(static.delta)[lanes], atol=1e-9
        )
    assert np.all(np.asarray(traced.iterations) <= budgets)
    return traced


def test_the_interior_points_traced_budget_is_the_static_one(x64):
    # The interior point's batched kernel takes a traced budget per lane: in one vmapped
    # call of random paper instances with per-lane budgets 2 and 5, each lane's answer is
    # that of a static `max_iters` of its own budget, in the CPU's layout (200 chunks in
    # 208 padded lanes and a compaction stage of 80, which gathers the lanes still running
    # under their own bounds; the accelerators' single loop is `problem.iterate`'s, as for
    # the other methods). Without the fallbacks, which have budgets of their own.
    # float64: the compilations agree to rounding (1e-9 on O(0.1-1) corrections after a
    # few iterations); a lane stopping on the other side of the KKT tolerance would move
    # far more.
    from jaxsafe.solvers import interior as _interior

    args, solve = _interior_lanes(200, 7)
    budgets = np.asarray([2, 5])[np.arange(200) % 2]
    assert _interior._compaction_sizes(_interior._lane_count(200))

    def one(a, p, c, r, budget):
        return solve(a, p, c, r, max_iters=budget)

    traced = _traced_against_static_budgets(one, args, budgets)
    for b in (2, 5):  # the bound bites: some lanes of each budget stop on it
        assert np.any(np.asarray(traced.status)[budgets == b] != Status.SUCCESS), b


@pytest.mark.parametrize(
    ("method", "budget", "match"),
    [
        ("sqp", jnp.asarray(2.0), "int scalar array"),
        ("interior", jnp.asarray([2, 3]), "int scalar array"),
        ("interior", jnp.asarray(0), "positive"),
    ],
)
def test_a_traced_budget_is_checked(method, budget, match):
    args = (jnp.zeros((10, 7)), jnp.zeros(3), jaxsafe.Spheres([[0.05, 0.0, 0.0]], [0.02]))
    with pytest.raises(ValueError, match=match):
        jaxsafe.correct(
            *args,
            jaxsafe.SafetyConfig(),
            jaxsafe.SingleIntegrator(),
            method=method,
            max_iters=budget,
        )


class _BentArmWithBox:
    """An `ArmTrajectory` predictor nonlinear in the actions (no MJX): the end effector
    integrates tanh of the actions, three capsules hang off it along directions that turn
    with the path, their radii and a carried box's half-sizes depend on the chunk's mean
    action, and the box turns about z with the accumulated motion. Every leaf moves with
    the actions, so each term of the chained Jacobian is exercised."""

    def __call__(self, actions, p0):
        step = 0.05 * jnp.tanh(actions[:, :3])
        ee = jnp.concatenate([p0[None], p0[None] + jnp.cumsum(step, axis=0)])
        angle = jnp.concatenate([jnp.zeros(1, ee.dtype), jnp.cumsum(3.0 * step[:, 0])])
        direction = jnp.stack([jnp.cos(angle), jnp.sin(angle), 0.3 * jnp.ones_like(angle)], -1)
        lengths = jnp.asarray([0.05, 0.1, 0.2], ee.dtype)
        seg_a = ee[:, None] + lengths[None, :, None] * direction[:, None]
        seg_b = ee[:, None] + 2.0 * lengths[None, :, None] * direction[:, None]
        mean = jnp.mean(actions[:, :3])
        c, s = jnp.cos(angle), jnp.sin(angle)
        zero, one = jnp.zeros_like(angle), jnp.ones_like(angle)
        rot = jnp.stack(
            [
                jnp.stack([c, -s, zero], -1),
                jnp.stack([s, c, zero], -1),
                jnp.stack([zero, zero, one], -1),
            ],
            -2,
        )
        return jaxsafe.ArmTrajectory(
            ee=ee,
            seg_a=seg_a,
            seg_b=seg_b,
            radii=jnp.asarray([0.02, 0.03, 0.015], ee.dtype) * (1.0 + 0.1 * jnp.tanh(mean)),
            box_center=(ee - jnp.asarray([[0.0, 0.0, 0.06]], ee.dtype))[:, None],
            box_rot=rot[:, None],
            box_half=(jnp.asarray([0.04, 0.03, 0.02], ee.dtype) * (1.0 + 0.2 * jnp.tanh(mean)))[
                None
            ],
        )


def test_arm_linearisation_is_forward_mode_through_the_residuals(x64):
    # `problem.linearize` chains the predictor's Jacobian with each barrier's derivatives
    # in its own capsule or box (`barriers.arm_barrier_jacobian`); it must equal forward
    # mode through the residuals in all 3H directions, for random chunks and obstacles
    # near the arm (inside the margins too), both modes, both distance models. float64:
    # the two differ in the order of the same products' sums (1e-12 on O(1) entries).
    from jaxsafe.solvers import problem

    pred = _BentArmWithBox()
    rng = np.random.default_rng(4)
    for trial in range(6):
        actions = jnp.asarray(rng.normal(0.0, 1.0, (10, 7)))
        p0 = jnp.asarray(rng.uniform(-0.2, 0.2, 3))
        path = pred(actions, p0)
        near = np.asarray(path.seg_b[rng.integers(0, 11, 3), rng.integers(0, 3, 3)])
        spheres = jaxsafe.Spheres(near + rng.normal(0.0, 0.03, (3, 3)), rng.uniform(0.01, 0.05, 3))
        config = jaxsafe.SafetyConfig(
            gamma=0.7, d_safe=0.01, distance="exact" if trial % 2 else "approximate"
        )
        prob = problem.Problem(actions, p0, spheres, config, [], None)
        delta = jnp.asarray(rng.normal(0.0, 0.1, (10, 3)))
        for mode in ("trajectory", "single_step"):
            g, jac = jax.jit(
                lambda d, mode=mode, prob=prob: problem.linearize(prob, pred, mode, d)
            )(delta)
            want = jax.jacfwd(
                lambda d, mode=mode, prob=prob: problem.residuals(prob, pred, mode, d)
            )(delta)
            np.testing.assert_allclose(
                np.asarray(g), np.asarray(problem.residuals(prob, pred, mode, delta)), atol=1e-12
            )
            np.testing.assert_allclose(
                np.asarray(jac), np.asarray(want).reshape(jac.shape), atol=1e-10
            )
            assert float(np.max(np.abs(np.asarray(jac)))) > 0.01  # steps of 0.05 m per unit
