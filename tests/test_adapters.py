"""External-sampler adapters (jaxsafe.policies.adapters) on a pi0-shaped stand-in.

`ToyPi0` has openpi's Pi0 interface (src/openpi/models/pi0.py): `embed_prefix`,
`embed_suffix`, `PaliGemma.llm` filling and then reading a KV cache, `action_out_proj`,
on a one-layer attention "action expert" with random weights. `openpi_sample_actions`
re-implements openpi's `sample_actions` loop from its structure (prefix cache once, a
`while_loop` carrying (x_t, time), x <- x + dt v, time <- time + dt while time >= -dt/2),
independently of the adapter's code, so the guarded draw is checked against it.
"""

import dataclasses
import json
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe.policies import adapters

H, D, DIMS = 50, 32, 7  # pi0's chunk; LIBERO executes the first 7 dims
B, P, F = 4, 12, 16  # batch, prefix tokens (image patches), patch features


class ToyObservation(NamedTuple):
    """What the stand-in reads of openpi's `Observation`: images (B, P, F) patch features,
    image_masks (B, P) bool (False: padding tokens), state (B, D)."""

    images: jax.Array
    image_masks: jax.Array
    state: jax.Array


def _sincos(pos, width, min_period, max_period):
    """(..., width) sine-cosine embedding of positions or times (...)."""
    period = min_period * (max_period / min_period) ** jnp.linspace(0.0, 1.0, width // 2)
    arg = pos[..., None] * (2 * jnp.pi / period).reshape((1,) * pos.ndim + (-1,))
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def _attend(q, k, v, mask):
    """Single-head attention: q (B, S, W), k and v (B, T, W), mask (B, S, T) bool."""
    scores = jnp.einsum("bsw,btw->bst", q, k) / np.sqrt(q.shape[-1])
    weights = jax.nn.softmax(jnp.where(mask, scores, -1e30), axis=-1)
    return jnp.einsum("bst,btw->bsw", weights, v)


class ToyPi0:
    """openpi's Pi0 interface (pi0 variant: a state token and a time MLP) on one layer.

    The prefix (image tokens) is encoded once into a (keys, values) cache; the suffix
    (state token, then H action tokens mixed with the flow time's embedding) attends to
    that cache and to itself under openpi's block-causal rule.
    """

    def __init__(self, key, *, action_horizon=H, action_dim=D, width=64, features=F):
        self.action_horizon, self.action_dim, self.width = action_horizon, action_dim, width
        shapes = {
            "img": (features, width),
            "prefix_q": (width, width),
            "prefix_k": (width, width),
            "prefix_v": (width, width),
            "expert_q": (width, width),
            "expert_k": (width, width),
            "expert_v": (width, width),
            "expert_mlp": (width, width),
            "state_proj": (action_dim, width),
            "action_in_proj": (action_dim, width),
            "time_mlp_in": (2 * width, width),
            "time_mlp_out": (width, width),
            "action_out_proj": (width, action_dim),
        }
        keys = jax.random.split(key, len(shapes))
        self.w = {
            n: jax.random.normal(k, s) / np.sqrt(s[0])
            for k, (n, s) in zip(keys, shapes.items(), strict=True)
        }
        self.PaliGemma = types.SimpleNamespace(llm=self._llm)

    def embed_prefix(self, obs):
        tokens = jnp.tanh(obs.images @ self.w["img"])
        return tokens, obs.image_masks, jnp.zeros(tokens.shape[1], bool)

    def embed_suffix(self, obs, noisy_actions, timestep):
        batch, horizon = noisy_actions.shape[:2]
        state = (obs.state @ self.w["state_proj"])[:, None, :]
        actions = noisy_actions @ self.w["action_in_proj"]
        time = _sincos(timestep, self.width, 4e-3, 4.0)  # openpi's periods
        time = jnp.broadcast_to(time[:, None, :], (batch, horizon, self.width))
        mixed = jax.nn.swish(jnp.concatenate([actions, time], -1) @ self.w["time_mlp_in"])
        tokens = jnp.concatenate([state, mixed @ self.w["time_mlp_out"]], axis=1)
        ar_mask = jnp.asarray([True, True] + [False] * (horizon - 1))
        return tokens, jnp.ones(tokens.shape[:2], bool), ar_mask, None

    def _llm(self, tokens, *, mask, positions, kv_cache=None, adarms_cond=None):
        prefix, suffix = tokens
        pos = _sincos(positions.astype(jnp.float32), self.width, 1.0, 1e4)
        if suffix is None:  # fill the cache
            x = prefix + pos
            k, v = x @ self.w["prefix_k"], x @ self.w["prefix_v"]
            return (x + _attend(x @ self.w["prefix_q"], k, v, mask), None), (k, v)
        x = suffix + pos
        k = jnp.concatenate([kv_cache[0], x @ self.w["expert_k"]], axis=1)
        v = jnp.concatenate([kv_cache[1], x @ self.w["expert_v"]], axis=1)
        out = x + _attend(x @ self.w["expert_q"], k, v, mask)
        return (None, out + jax.nn.gelu(out @ self.w["expert_mlp"])), None

    def action_out_proj(self, x):
        return x @ self.w["action_out_proj"]


def _attn_mask(input_mask, mask_ar):
    # openpi's documented rule: attend to valid tokens whose cumulative mask_ar <= yours.
    cum = jnp.cumsum(jnp.broadcast_to(mask_ar, input_mask.shape), axis=1)
    return (cum[:, None, :] <= cum[:, :, None]) & (input_mask[:, None, :] & input_mask[:, :, None])


def openpi_sample_actions(model, observation, noise, num_steps=10):
    """openpi's `Pi0.sample_actions` loop: (B, H, D) noise -> (B, H, D) chunk."""
    dt = -1.0 / num_steps
    batch = observation.state.shape[0]
    prefix_tokens, prefix_mask, prefix_ar = model.embed_prefix(observation)
    _, kv_cache = model.PaliGemma.llm(
        [prefix_tokens, None],
        mask=_attn_mask(prefix_mask, prefix_ar),
        positions=jnp.cumsum(prefix_mask, axis=1) - 1,
    )

    def step(carry):
        x_t, time = carry
        tokens, mask, ar, cond = model.embed_suffix(observation, x_t, jnp.broadcast_to(time, batch))
        to_prefix = jnp.broadcast_to(
            prefix_mask[:, None, :], (batch,) + (tokens.shape[1],) + prefix_mask.shape[1:]
        )
        full = jnp.concatenate([to_prefix, _attn_mask(mask, ar)], axis=-1)
        positions = jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(mask, axis=-1) - 1
        (_, out), _ = model.PaliGemma.llm(
            [None, tokens],
            mask=full,
            positions=positions,
            kv_cache=kv_cache,
            adarms_cond=[None, cond],
        )
        v_t = model.action_out_proj(out[:, -model.action_horizon :])
        return x_t + dt * v_t, time + dt

    x_0, _ = jax.lax.while_loop(lambda c: c[1] >= -dt / 2, step, (noise, 1.0))
    return x_0


# pi0's z-score statistics as openpi pads them: 7 real dims, then zero-range padding
# (mean 0, std 0) that openpi's +1e-6 makes usable. Mean 1 on x: the chunk heads along +x.
MEAN = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5] + [0.0] * (D - DIMS), np.float32)
STD = np.array([0.3] * DIMS + [0.0] * (D - DIMS), np.float32)
Q01 = np.array([-0.5, -0.75, -1.0, -0.25, -0.125, -0.5, 0.0] + [0.0] * (D - DIMS), np.float32)
Q99 = np.array([1.5, 0.75, 0.5, 0.25, 0.375, 0.5, 1.0] + [0.0] * (D - DIMS), np.float32)
NORM_STATS = {
    "norm_stats": {
        "actions": {
            "mean": MEAN.tolist(),
            "std": STD.tolist(),
            "q01": Q01.tolist(),
            "q99": Q99.tolist(),
        },
        "state": {"mean": [0.0] * D, "std": [1.0] * D},
    }
}


@dataclasses.dataclass
class NormStatsLike:
    """What openpi.shared.normalize.load() returns per key (a pydantic dataclass)."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray | None = None
    q99: np.ndarray | None = None


@pytest.fixture(scope="module")
def scene():
    model = ToyPi0(jax.random.key(0))
    k_img, k_state, k_noise = jax.random.split(jax.random.key(1), 3)
    valid = jnp.asarray([P, 9, P, 5])  # padded prefixes: image_masks False past these
    obs = ToyObservation(
        jax.random.normal(k_img, (B, P, F)),
        jnp.arange(P)[None, :] < valid[:, None],
        jax.random.normal(k_state, (B, D)),
    )
    return model, obs, jax.random.normal(k_noise, (B, H, D))


def _guarded_draws(model, obs, noise, obstacles, method, **guard_options):
    """Each batch element guarded on its own (vmap), as a user runs jaxsafe."""
    p0 = jnp.zeros(3)

    def one(o, n):
        velocity = adapters.openpi_velocity(model, jax.tree.map(lambda a: a[None], o))
        g = adapters.guard(
            velocity,
            NORM_STATS,
            takes_obs=False,
            batched=True,
            use_quantiles=False,
            dims=DIMS,
            horizon=H,
            action_dim=D,
            **guard_options,
        )
        draw = g.sample(None, None, p0, obstacles, jaxsafe.SafetyConfig(), method=method, noise=n)
        return draw, g.to_robot(draw.actions), g.predictor(draw.actions, p0)

    return jax.jit(jax.vmap(one))(obs, noise)


NO_OBSTACLES = jaxsafe.Spheres(jnp.zeros((0, 3)), jnp.zeros((0,)))


def test_unguarded_draw_is_openpi_loop_bitwise(scene):
    model, obs, noise = scene
    ref = jax.jit(lambda o, n: openpi_sample_actions(model, o, n))(obs, noise)
    draw, robot, _ = _guarded_draws(model, obs, noise, NO_OBSTACLES, "none", carried_time=True)
    np.testing.assert_array_equal(draw.actions, ref)
    assert robot.shape == (B, H, DIMS)
    # Without the carried times the field sees 1 - i/N, 1-2 ulps from openpi's times; the
    # time embedding's shortest period (4e-3) turns that into visible differences.
    plain, _, _ = _guarded_draws(model, obs, noise, NO_OBSTACLES, "none")
    diff = float(jnp.max(jnp.abs(plain.actions - ref)))
    assert 0.0 < diff < 1e-3


def test_guarded_draw_keeps_d_safe_where_the_unguarded_one_collides(scene):
    model, obs, noise = scene
    config = jaxsafe.SafetyConfig()
    free, free_robot, _ = _guarded_draws(model, obs, noise, NO_OBSTACLES, "none", carried_time=True)
    # An obstacle on the first draw's unguarded path, half way along it.
    centre = 0.01 * np.cumsum(np.asarray(free_robot[0, :, :3], np.float64), axis=0)[H // 2]
    obstacles = jaxsafe.Spheres(jnp.asarray(centre[None], jnp.float32), jnp.asarray([0.04]))
    draw, robot, predicted = _guarded_draws(
        model, obs, noise, obstacles, "trajectory", carried_time=True
    )

    def executed_barrier(chunk):
        # The robot integrates what it executes (0.01 m per unit per step), in float64.
        steps = 0.01 * np.asarray(chunk[:, :3], np.float64)
        positions = np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
        return jaxsafe.barrier_values(jnp.asarray(positions, jnp.float32), obstacles, config)

    before = np.stack([np.min(executed_barrier(c)) for c in free_robot])
    after = np.stack([np.min(executed_barrier(c)) for c in robot])
    assert np.all(before < -0.05)  # every unguarded draw runs into it
    # The solver's float32 feasibility tolerance is 1e-5 m per CBF residual; with
    # B_0 > 0 the chain's B_j >= -1e-5 / gamma = -1.1e-5 m, plus float32 rounding of the
    # positions (< 1e-6 m): 2e-5 m.
    assert np.all(after >= -2e-5), after
    np.testing.assert_array_equal(draw.status, jaxsafe.Status.SUCCESS)
    # The predictor's positions are the executed ones, to float32 cumulative-sum rounding
    # (50 sums of O(0.01) steps).
    executed = 0.01 * np.cumsum(np.asarray(robot[..., :3], np.float64), axis=1)
    np.testing.assert_allclose(predicted[:, 1:], executed, atol=1e-6)


def test_openpi_velocity_caches_the_prefix_once(scene):
    model, obs, noise = scene
    calls = []
    llm = model.PaliGemma.llm

    def counting(tokens, **kw):
        calls.append("prefix" if tokens[1] is None else "suffix")
        return llm(tokens, **kw)

    spy = types.SimpleNamespace(**{**vars(model), "PaliGemma": types.SimpleNamespace(llm=counting)})
    for name in ("embed_prefix", "embed_suffix", "action_out_proj"):
        setattr(spy, name, getattr(model, name))
    velocity = adapters.openpi_velocity(spy, obs)
    assert calls == ["prefix"]
    v = velocity(noise, jnp.full((B,), 0.5))
    v_scalar_time = velocity(noise, jnp.float32(0.5))  # broadcast to (B,) as openpi does
    assert calls == ["prefix", "suffix", "suffix"] and v.shape == (B, H, D)
    np.testing.assert_array_equal(v, v_scalar_time)


def _openpi_unnormalize(x, use_quantiles, eps=1e-6):
    """openpi's transforms.Unnormalize on (H, D), in float64 as openpi runs it (numpy)."""
    x = np.asarray(x, np.float64)
    if use_quantiles:
        q01, q99 = Q01.astype(np.float64), Q99.astype(np.float64)
        return (x + 1.0) / 2.0 * (q99 - q01 + eps) + q01
    return x * (STD.astype(np.float64) + eps) + MEAN.astype(np.float64)


@pytest.mark.parametrize("use_quantiles", [False, True])
def test_to_robot_is_openpi_unnormalize_then_the_first_dims(use_quantiles):
    x = np.random.default_rng(0).uniform(-1.0, 1.0, size=(H, D)).astype(np.float32)
    g = adapters.guard(
        lambda a, t: a, NORM_STATS, takes_obs=False, use_quantiles=use_quantiles, dims=DIMS
    )
    got = np.asarray(g.to_robot(jnp.asarray(x)))
    assert got.shape == (H, DIMS)
    # |a| < 2: four float32 roundings (range + eps, offset, product, sum) of values below
    # 2, half an ulp (2^-24 * 2) each: 2^-22 = 2.4e-7. Leaving out openpi's eps moves
    # entries by up to 1e-6, four times that.
    tol = 2.0**-22
    np.testing.assert_allclose(
        got, _openpi_unnormalize(x, use_quantiles)[:, :DIMS], atol=tol, rtol=0
    )
    without_eps = _openpi_unnormalize(x, use_quantiles, eps=0.0)[:, :DIMS]
    assert np.max(np.abs(got - without_eps)) > 3 * tol
    everything = adapters.guard(
        lambda a, t: a, NORM_STATS, takes_obs=False, use_quantiles=use_quantiles
    )
    assert everything.to_robot(jnp.asarray(x)).shape == (H, D)  # dims=None: all 32


def test_sample_takes_the_chunk_shape_from_the_guard_or_the_noise():
    def field(x, t):
        return 0.1 * x

    args = (jnp.zeros(3), NO_OBSTACLES, jaxsafe.SafetyConfig())
    shaped = adapters.guard(field, None, takes_obs=False, horizon=H, action_dim=D)
    draw = shaped.sample(jax.random.key(0), None, *args, method="none")
    assert draw.actions.shape == (H, D)
    unshaped = adapters.guard(field, None, takes_obs=False)
    noise = jnp.ones((H, D))
    np.testing.assert_allclose(
        unshaped.sample(None, None, *args, method="none", noise=noise).actions,
        noise * (1.0 - 0.1 / 10) ** 10,  # ten Euler steps x <- x - 0.1 * 0.1 x
        rtol=1e-6,
    )
    with pytest.raises(ValueError, match="shape is unknown"):
        unshaped.sample(jax.random.key(0), None, *args, method="none")
    with pytest.raises(ValueError, match="guard's horizon is 50"):
        shaped.sample(None, None, *args, method="none", noise=jnp.ones((10, D)))
    with pytest.raises(ValueError, match="one \\(H, D\\) chunk"):
        shaped.sample(None, None, *args, method="none", noise=jnp.ones((2, H, D)))
    with pytest.raises(ValueError, match="horizon must be a positive int"):
        adapters.guard(field, None, takes_obs=False, horizon=0)


@pytest.mark.parametrize("layout", ["json_file", "directory", "dict", "normstats", "entry"])
def test_normalizer_from_stats_reads_openpi_layouts(tmp_path, layout):
    (tmp_path / "norm_stats.json").write_text(json.dumps(NORM_STATS))
    as_objects = {
        k: NormStatsLike(**{n: np.asarray(v) for n, v in entry.items()})
        for k, entry in NORM_STATS["norm_stats"].items()
    }
    stats = {
        "json_file": tmp_path / "norm_stats.json",
        "directory": str(tmp_path),  # as openpi.shared.normalize.load(directory)
        "dict": NORM_STATS,
        "normstats": as_objects,  # what normalize.load() returns
        "entry": as_objects["actions"],
    }[layout]
    q = adapters.normalizer_from_stats(stats)
    m = adapters.normalizer_from_stats(stats, use_quantiles=False, dims=DIMS)
    assert isinstance(q, jaxsafe.QuantileNormalizer) and q.eps == 1e-6 and q.q01.shape == (D,)
    assert isinstance(m, jaxsafe.MeanStdNormalizer) and m.std.shape == (DIMS,)
    np.testing.assert_array_equal(q.q99, Q99)
    np.testing.assert_array_equal(m.mean, MEAN[:DIMS])


def test_normalizer_from_stats_errors(tmp_path):
    with pytest.raises(ValueError, match="no file"):
        adapters.normalizer_from_stats(tmp_path)  # a directory without norm_stats.json
    with pytest.raises(ValueError, match="lack \\['q01', 'q99'\\]"):
        adapters.normalizer_from_stats(NormStatsLike(mean=MEAN, std=STD))  # pi0: no quantiles
    with pytest.raises(ValueError, match="no 'actions' entry"):
        adapters.normalizer_from_stats({"state": {"mean": [0.0], "std": [1.0]}})
    with pytest.raises(ValueError, match="q01/q99/mean/std attributes"):
        adapters.normalizer_from_stats(3.0)
    with pytest.raises(ValueError, match="dims must be an int in \\[1, 32\\]"):
        adapters.normalizer_from_stats(NORM_STATS, dims=33)
    with pytest.raises(ValueError, match="q99 - q01 \\+ eps must lie in"):
        adapters.normalizer_from_stats(NORM_STATS, eps=0.0)  # padded zero-range dims


def test_carried_time_is_what_openpis_loop_reaches():
    grid, carried = adapters._carried_times(10, np.float32)
    t, reached = np.float32(1.0), []
    for _ in range(10):  # openpi: time + dt in the loop's float32 carry
        reached.append(t)
        t = np.float32(t + np.float32(-0.1))
    np.testing.assert_array_equal(carried, reached)
    np.testing.assert_array_equal(grid, np.float32(1.0 - np.arange(10) / 10))
    assert np.sum(carried != grid) == 8 and carried[2] == np.float32(0.79999995)
    seen = []
    field = adapters.wrap_velocity(
        lambda x, t: seen.append(t) or x, takes_obs=False, carried_time_steps=10
    )
    for tau in (*grid, np.float32(0.55), np.float32(0.0)):  # off the grid: unchanged
        field(jnp.zeros((2, 3)), jnp.asarray(tau), None)
    np.testing.assert_array_equal(np.asarray(seen), [*carried, np.float32(0.55), np.float32(0.0)])
    with pytest.raises(ValueError, match="carried_time_steps must be a positive int"):
        adapters.wrap_velocity(lambda x, t: x, carried_time_steps=0)
    with pytest.raises(ValueError, match="needs noise_at=1"):
        adapters.wrap_velocity(lambda x, t: x, noise_at=0, carried_time_steps=10)
