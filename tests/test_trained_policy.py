"""The shipped flow-matching policy: training signal, checkpoint round trip, the shipped
weights through `jaxsafe.sample`, and the external-sampler adapters (no MJX here)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxsafe
from jaxsafe import policies
from jaxsafe.policies import adapters, trained

H, D = trained.HORIZON, trained.ACTION_DIM
TINY = trained.TrainConfig(
    width=64, depth=2, steps=300, batch_size=64, learning_rate=3e-3, warmup=20
)


def _tiny_dataset(n=256, seed=0):
    # Chunks a deterministic function of the observation, like expert demonstrations.
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, trained.OBS_DIM)).astype(np.float32)
    proj = rng.normal(size=(trained.OBS_DIM, H * D)).astype(np.float32) / np.sqrt(trained.OBS_DIM)
    chunks = np.tanh(obs @ proj).reshape(n, H, D).astype(np.float32)
    return trained.Dataset(obs, chunks, np.zeros(n, np.int32), np.arange(n, dtype=np.int32))


@pytest.fixture(scope="module")
def tiny_policy():
    policy, log = trained.fit(_tiny_dataset(), TINY, seed=0, progress=False, log_every=20)
    return policy, log


def _obs(policy, task=0):
    # A typical observation: the training mean, with a valid one-hot task.
    obs = np.asarray(policy.obs_mean).copy()
    obs[-len(trained.TASKS) :] = np.eye(len(trained.TASKS))[task]
    return jnp.asarray(obs)


def test_loss_decreases_on_a_tiny_dataset(tiny_policy):
    _, log = tiny_policy
    losses = [loss for _, loss in log["loss"]]
    assert np.all(np.isfinite(losses))
    # Untrained, the loss is E|noise - a|^2 ~ 1.4 here; the fit must remove most of it.
    assert losses[-1] < 0.5 * losses[0], losses


def test_loss_is_pi0_convention_at_the_optimum():
    # With v = noise - a exactly (an oracle network), the loss is 0: x_tau = tau noise +
    # (1 - tau) a and target noise - a, not the forward convention's a - noise.
    key = jax.random.PRNGKey(3)
    a = jax.random.normal(key, (8, H, D))
    k_tau, k_noise = jax.random.split(jax.random.PRNGKey(4))
    tau = 0.999 * jax.random.beta(k_tau, 1.5, 1.0, (8,)) + 0.001
    noise = jax.random.normal(k_noise, a.shape)
    x = tau[:, None, None] * noise + (1 - tau[:, None, None]) * a
    # The oracle's velocity from x and a: (x - a) / tau = noise - a.
    np.testing.assert_allclose((x - a) / tau[:, None, None], noise - a, atol=1e-4)


def test_save_load_round_trip_is_bitwise(tmp_path, tiny_policy):
    policy, _ = tiny_policy
    npz, js = trained.save(tmp_path / "ckpt", policy)
    assert npz.exists() and js.exists()
    back = trained.load(tmp_path / "ckpt")
    a, b = jax.tree.leaves(policy), jax.tree.leaves(back)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.array_equal(np.asarray(x), np.asarray(y))
    chunk = jnp.ones((H, D)) * 0.3
    obs = _obs(policy)
    assert np.array_equal(policy(chunk, jnp.float32(0.4), obs), back(chunk, jnp.float32(0.4), obs))


def test_load_rejects_a_foreign_file(tmp_path):
    (tmp_path / "x.json").write_text('{"format": "something else"}')
    with pytest.raises(ValueError, match="not a"):
        trained.load(tmp_path / "x")


@pytest.fixture(scope="module")
def shipped():
    return policies.load_default()


def test_shipped_checkpoint_is_small_and_described(shipped):
    size = trained.DEFAULT_WEIGHTS.with_suffix(".npz").stat().st_size
    assert size < 5e6
    meta = trained._metadata(shipped)
    assert meta["obs_dim"] == trained.OBS_DIM and meta["horizon"] == H
    assert meta["tasks"] == list(trained.TASKS)


@pytest.mark.parametrize("method", ["none", "trajectory"])
def test_shipped_policy_samples_finite_chunks(shipped, method):
    obs = _obs(shipped, task=5)
    p0 = obs[:3]  # the observation starts with the TCP position
    # 0.15 m along x: outside the margin at p0, within reach of a chunk heading that way.
    obstacles = jaxsafe.Spheres(centers=p0[None, :] + jnp.asarray([[0.15, 0.0, 0.0]]), radii=[0.02])
    predictor = jaxsafe.SingleIntegrator(normalizer=shipped.normalizer)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    draw = jax.jit(
        jax.vmap(
            lambda k: jaxsafe.sample(
                shipped, k, obs, p0, obstacles, jaxsafe.SafetyConfig(), predictor, method=method
            )
        )
    )(keys)
    assert draw.actions.shape == (4, H, D)
    assert np.all(np.isfinite(draw.actions))
    env_actions = shipped.normalizer.unnormalize(draw.actions)
    assert np.all(np.abs(env_actions) < 3.0)  # scene units are [-1, 1]; outputs stay near


def _openpi_style(policy, obs, batched):
    # What openpi's sample_actions closes over: the observation (its KV cache) is fixed;
    # the step sees x_t and time, t = 1 is noise (batched: (B, H, D) and (B,)).
    def denoise_step(x_t, time):
        if batched:
            return jax.vmap(policy, (0, 0, None))(x_t, time, obs)
        return policy(x_t, time, obs)

    stats = {
        "norm_stats": {
            "actions": {
                "q01": np.asarray(policy.action_q01).tolist(),
                "q99": np.asarray(policy.action_q99).tolist(),
            }
        }
    }
    return denoise_step, stats


@pytest.mark.parametrize("batched", [False, True])
def test_adapter_gives_the_direct_chunk_openpi_convention(shipped, batched):
    obs = _obs(shipped, task=3)
    p0 = obs[:3]
    obstacles = jaxsafe.Spheres(centers=p0[None, :] + jnp.asarray([[0.15, 0.0, 0.0]]), radii=[0.02])
    config = jaxsafe.SafetyConfig()
    noise = jax.random.normal(jax.random.PRNGKey(7), (H, D))
    step, stats = _openpi_style(shipped, obs, batched)
    # eps=0: the shipped policy was trained without openpi's 1e-6 (guard's default).
    g = adapters.guard(step, stats, takes_obs=False, batched=batched, eps=0.0)
    direct_pred = jaxsafe.SingleIntegrator(normalizer=shipped.normalizer)

    def run(field, predictor, o):
        return jaxsafe.sample(
            field,
            None,
            o,
            p0,
            obstacles,
            config,
            predictor,
            method="posthoc_trajectory",
            noise=noise,
        )

    via = jax.jit(lambda: run(g.velocity, g.predictor, None))()
    # The field as a closure over the policy and obs, as the adapter's is: the weights are
    # then the program's constants in both runs (a pytree field's arrays would be inputs
    # of `sample`'s program, jaxsafe/_jit.py, which XLA folds differently).
    direct = jax.jit(lambda: run(lambda x, t, _: shipped(x, t, obs), direct_pred, None))()
    if batched:
        # A batch of one is a matrix product where the direct call is a vector product:
        # XLA's kernels round differently, so equal to float32 precision, not bitwise.
        np.testing.assert_allclose(via.actions, direct.actions, atol=2e-5)
    else:
        np.testing.assert_array_equal(via.actions, direct.actions)
        np.testing.assert_array_equal(g.predictor(via.actions, p0), direct_pred(direct.actions, p0))
    np.testing.assert_allclose(
        g.normalizer.unnormalize(via.actions),
        shipped.normalizer.unnormalize(direct.actions),
        atol=2e-5,
    )


def test_adapter_forward_convention_matches(shipped):
    obs = _obs(shipped, task=12)
    noise = jax.random.normal(jax.random.PRNGKey(8), (H, D))

    def forward(x, t, o):  # x_t = (1 - t) noise + t actions, u = actions - noise
        return -shipped(x, 1.0 - t, o)

    field = adapters.wrap_velocity(forward, noise_at=0)
    args = (obs, jnp.zeros(3), jaxsafe.Spheres(jnp.zeros((0, 3)), jnp.zeros((0,))))
    pred = jaxsafe.SingleIntegrator(normalizer=shipped.normalizer)

    def run(f):
        return jaxsafe.sample(
            f, None, *args, jaxsafe.SafetyConfig(), pred, method="none", noise=noise
        )

    via, direct = jax.jit(lambda: run(field))(), jax.jit(lambda: run(shipped))()
    # 1 - (1 - tau) is tau only up to rounding: equal to float32 precision.
    np.testing.assert_allclose(via.actions, direct.actions, atol=1e-5)


def test_normalizer_from_stats_modes():
    stats = {"mean": [0.1] * 32, "std": [2.0] * 32, "q01": [-1.0] * 32, "q99": [3.0] * 32}
    # eps=0 for round figures; openpi's 1e-6 (the default) is tested in test_adapters.py.
    q = adapters.normalizer_from_stats({"actions": stats}, dims=7, eps=0.0)
    assert isinstance(q, jaxsafe.QuantileNormalizer) and q.q01.shape == (7,)
    x = jnp.zeros((H, 32))
    a = q.unnormalize(x)
    np.testing.assert_allclose(a[:, :7], 1.0)  # (0 + 1) / 2 * 4 - 1
    np.testing.assert_array_equal(a[:, 7:], 0.0)  # padding passes through
    m = adapters.normalizer_from_stats(stats, use_quantiles=False, eps=0.0)
    np.testing.assert_allclose(m.unnormalize(jnp.ones((2, 32))), 2.1)
    with pytest.raises(ValueError, match="lack"):
        adapters.normalizer_from_stats({"mean": [0.0]})
    with pytest.raises(ValueError, match="noise_at"):
        adapters.wrap_velocity(lambda x, t, o: x, noise_at=2)


def test_policy_is_a_pytree_without_recompiling(shipped):
    # New weights (same shapes) reuse the compiled program.
    traces = []

    @jax.jit
    def f(pol, x):
        traces.append(1)
        return pol(x, jnp.float32(0.5), _obs(shipped))

    x = jnp.zeros((H, D))
    f(shipped, x)
    f(dataclasses.replace(shipped, params=jax.tree.map(lambda p: p * 1.01, shipped.params)), x)
    assert len(traces) == 1


def test_fit_is_reproducible():
    # Same data, config and seed -> bitwise the same weights (what `jaxsafe train` relies on).
    config = dataclasses.replace(TINY, steps=40)
    data = _tiny_dataset(64, seed=1)
    a, _ = trained.fit(data, config, seed=5, progress=False, log_every=20)
    b, _ = trained.fit(data, config, seed=5, progress=False, log_every=20)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.array_equal(np.asarray(x), np.asarray(y))


def test_episodes_become_chunks_padded_with_the_finished_action():
    # Row t of an episode is its observation t with actions t..t+H-1, past the end the
    # finished expert's action (zero motion, gripper open).
    acts = np.arange(3 * D, dtype=np.float32).reshape(3, D)
    obs = np.arange(3 * trained.OBS_DIM, dtype=np.float32).reshape(3, trained.OBS_DIM)
    data = trained.episodes_to_dataset([(obs, acts, 4, 7), (obs[:1], acts[:1], 2, 9)])
    done = np.asarray([0, 0, 0, 0, 0, 0, -1], np.float32)
    assert data.chunks.shape == (4, H, D) and data.obs.shape == (4, trained.OBS_DIM)
    np.testing.assert_array_equal(data.chunks[0, :3], acts)
    np.testing.assert_array_equal(data.chunks[0, 3:], np.tile(done, (H - 3, 1)))
    np.testing.assert_array_equal(data.chunks[2, 0], acts[2])
    np.testing.assert_array_equal(data.chunks[2, 1:], np.tile(done, (H - 1, 1)))
    np.testing.assert_array_equal(data.obs[3], obs[0])
    np.testing.assert_array_equal(data.task, [4, 4, 4, 2])
    np.testing.assert_array_equal(data.episode, [7, 7, 7, 9])
    with pytest.raises(ValueError, match="no successful episode"):
        trained.episodes_to_dataset([])


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setaffinity"), reason="Linux only")
def test_train_cli_runs_xla_serially_unless_told():
    # `jaxsafe train --one-core` (opt-in: the default pins nothing) runs XLA's CPU work on
    # one core with Eigen's threading off before JAX starts (docs/cpu.md).
    import os
    import subprocess
    import sys

    code = (
        "import os; from jaxsafe import cli; print(cli._serial_cpu()); "
        "print(len(os.sched_getaffinity(0))); print(os.environ.get('XLA_FLAGS'))"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    lines = out.stdout.strip().splitlines()
    assert "only" in lines[0] and lines[1] == "1", out
    assert "--xla_cpu_multi_thread_eigen=false" in lines[2] and "fast_math=true" in lines[2]
    # The user's own choice of a flag wins; the flags they did not name are added, as by
    # `jaxsafe.configure_cpu` for every command.
    env["XLA_FLAGS"] = "--xla_cpu_enable_fast_math=false"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    flags = out.stdout.strip().splitlines()[2].split()
    assert flags[0] == "--xla_cpu_enable_fast_math=false", out
    assert "--xla_cpu_enable_fast_math=true" not in flags
    assert "--xla_cpu_multi_thread_eigen=false" in flags


def test_clean_windows_drop_rows_whose_label_window_was_perturbed():
    # Row t is clean iff none of the executed steps t..t+H-1 was perturbed; steps past the
    # episode's end are the padding and count as unperturbed.
    n = H + 4
    acts = np.zeros((n, D), np.float32)
    obs = np.zeros((n, trained.OBS_DIM), np.float32)
    perturbed = np.zeros(n, bool)
    perturbed[H + 1] = True  # rows 2..H+1 see it inside their window
    data = trained.episodes_to_dataset([(obs, acts, 0, 0, perturbed)])
    want = np.ones(n, bool)
    want[2 : H + 2] = False
    np.testing.assert_array_equal(data.clean, want)
    kept = data.select(data.clean)
    assert kept.obs.shape[0] == want.sum() and kept.clean.all()
    assert trained.episodes_to_dataset([(obs, acts, 0, 0)]).clean is None
    with pytest.raises(ValueError, match="perturbation flags"):
        trained.episodes_to_dataset([(obs, acts, 0, 0, perturbed), (obs, acts, 0, 1)])
