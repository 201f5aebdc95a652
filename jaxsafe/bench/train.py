"""Training and evaluating the tabletop flow-matching policy: expert data, fitting, rollouts.

What `jaxsafe train` runs (`train`): collect demonstrations of the obstacle-UNAWARE
scripted expert (`jaxsafe.scenes.tabletop.experts`, aware=False) in obstacle-free versions
of the 16 tasks (`reset_from_key(..., obstacle_free=True)`) in an episode pool
(`jaxsafe.bench.pool`: one MJX program for every task), then fit the network
of `jaxsafe.policies.trained` by pi0's flow-matching loss (`flow_matching_loss`) and save
the checkpoint. `rollout` runs the policy closed-loop through `jaxsafe.sample`.

Notation: H, d, O, tau as in `jaxsafe.policies.trained`; observations are
`jaxsafe.scenes.tabletop.observation`'s.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxsafe.dynamics.normalize import QuantileNormalizer
from jaxsafe.policies.trained import (
    _FORMAT,
    ACTION_DIM,
    HORIZON,
    OBS_DIM,
    TrainConfig,
    TrainedPolicy,
    _Meta,
    flow_matching_loss,
    init_params,
    save,
)
from jaxsafe.scenes.tabletop.observation import TASKS, observation, task_index

__all__ = [
    "Dataset",
    "collect",
    "episodes_to_dataset",
    "fit",
    "train",
    "rollout",
]

_MIN_HALF_RANGE = 0.01  # floor of (q99 - q01) / 2: rotation dims are constant in the data
# Worlds per task in the pool (each compiled call takes `pool.default_block` of them per
# device, so the data does not depend on this). On this shared 2-core CPU (jax 0.10.2)
# vmapped MJX programs of 32 to 320 worlds hung inside XLA's runtime with its default
# threading (every thread idle, the result never ready); with
# --xla_cpu_multi_thread_eigen=false and the process pinned to one core they ran (README).
_SLOTS_PER_TASK = 2
_BLOCK_STEPS = 50  # control steps between restarts of the worlds whose episode ended
_GLITCH_CLEAR = 0.05  # metres from every grasp point (attach radius 0.025) for a glitch
_DONE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # the finished expert's action


# ----------------------------------------------------------------------------- data


class Dataset(NamedTuple):
    """Demonstrations: obs (M, O) raw observations; chunks (M, H, d) the expert's next H
    actions (scene units; padded with the finished action past the episode's end);
    task (M,) int; episode (M,) int (global episode number); clean (M,) bool, True where
    no executed step of the row's label window was perturbed (None: not recorded)."""

    obs: np.ndarray
    chunks: np.ndarray
    task: np.ndarray
    episode: np.ndarray
    clean: np.ndarray | None = None

    def select(self, rows: np.ndarray) -> Dataset:
        """The dataset restricted to `rows` (a boolean mask or indices)."""
        return Dataset(*(None if f is None else f[rows] for f in self))


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _task_envs(tasks: Sequence[str], level: str = "I"):
    import jaxsafe.scenes as scenes

    return [scenes.make(f"{t}_level_{level}") for t in tasks]


def collect(
    seed: int,
    episodes_per_task: int,
    action_noise: float = 0.0,
    tasks: Sequence[str] = TASKS,
    progress: bool = True,
    *,
    grip_glitch: float = 0.0,
    drift_rate: float = 0.0,
    drift_scale: float = 0.0,
    slots_per_task: int = _SLOTS_PER_TASK,
    block: int = _BLOCK_STEPS,
) -> tuple[Dataset, dict]:
    """Rolls the obstacle-unaware expert out in obstacle-free episodes of `tasks`.

    A pool (`jaxsafe.bench.pool`) of `slots_per_task` worlds per task runs episodes back
    to back, `block` control steps per compiled call (one MJX program for every task, on
    fixed-width groups of worlds), so no world idles until the slowest episode of a batch
    ends (that cost 4x the simulated steps when every episode of a batch ran to the
    longest). Initial states come from keys derived from `seed` (not the benchmark's
    seeded episodes 0..49). Only successful episodes are kept.

    Perturbations (DART-style: the labels are always the clean expert action): per episode
    a translation noise std uniform in [0, action_noise], and with `grip_glitch` > 0 the
    gripper is closed for 3-8 steps at a rate of grip_glitch per step while the expert
    wants it open, holds nothing and is 5 cm or more from every grasp point, so the data
    shows the expert reopening a closed, empty gripper (the shipped policy's commonest
    failure before: closing short of the object, a state no clean demonstration has).
    Returns the dataset and a summary (episodes, success, simulated steps, seconds).
    """
    from jaxsafe.bench import pool
    from jaxsafe.scenes.tabletop import env as tt
    from jaxsafe.scenes.tabletop import experts

    start = time.perf_counter()
    envs = _task_envs(tasks)
    task_ids = jnp.asarray([TASKS.index(t) for t in tasks], jnp.int32)
    # Not the benchmark's episodes (those are keyed by fold_in(PRNGKey(params.seed), e)).
    root = jax.random.fold_in(jax.random.PRNGKey(seed), 0x7A11)

    def begin(env, task, episode):
        key = jax.random.fold_in(jax.random.fold_in(root, env.params.seed), episode)
        state = env.reset_from_key(key, True)
        dtype = state.data.qpos.dtype
        sigma = jax.random.uniform(jax.random.fold_in(key, 1), (), dtype, 0.0, action_noise)
        zero = jnp.int32(0)
        return state, experts.init(env, state, False), key, sigma, zero, zero, jnp.zeros(3, dtype)

    def burst(k_start, k_len, counter, rate):
        """Counts down a running burst, or starts one of 3-8 steps at `rate` per step."""
        start = (counter <= 0) & (jax.random.uniform(k_start) < rate)
        return jnp.where(start, jax.random.randint(k_len, (), 3, 9), counter - 1), start

    def segment(env, task, carry, episode):
        def body(c, _):
            s, x, key, sigma, glitch, drifting, offset = c
            a, x_new = experts.act(env, s, x)
            k_n, k_g, k_l, k_d, k_dl, k_do = jax.random.split(
                jax.random.fold_in(key, s.steps + 2), 6
            )
            noise = sigma * jax.random.normal(k_n, (3,), a.dtype)
            glitch, _ = burst(k_g, k_l, glitch, grip_glitch)
            drifting, started = burst(k_d, k_dl, drifting, drift_rate)
            offset = jnp.where(
                started, jax.random.uniform(k_do, (3,), a.dtype, -drift_scale, drift_scale), offset
            )
            noise = noise + jnp.where(drifting > 0, offset, 0.0)
            # Only a close while the expert wants open, clear of every object: a grasp or
            # a drop by the glitch would move the objects off the expert's fixed plan.
            grasp = tt.grasp_points(env.params, env.index, s)
            far = jnp.min(jnp.linalg.norm(grasp - env.tcp(s), axis=1)) > _GLITCH_CLEAR
            flip = (glitch > 0) & (a[6] < 0) & (s.attached < 0) & far
            executed = a.at[:3].add(noise).at[6].set(jnp.where(flip, 1.0, a[6]))
            live = ~s.done
            perturbed = flip | jnp.any(noise != 0)
            row = {
                "obs": observation(env, s, task),
                "action": a,
                "perturbed": perturbed,
                "live": live,
            }
            x_new = jax.tree.map(lambda n, o: jnp.where(live, n, o), x_new, x)
            carry = (env.step(s, executed), x_new, key, sigma, glitch, drifting, offset)
            return carry, row

        return jax.lax.scan(body, carry, None, length=block)

    outcomes, rows = pool.run(
        envs,
        episodes_per_task,
        begin,
        segment,
        context=task_ids,
        slots=slots_per_task,
        keep_rows=True,
        progress=progress,
        desc="expert demonstrations (MJX)",
    )
    success = outcomes["success"]
    episodes = [
        (
            rows[(i, e)]["obs"],
            rows[(i, e)]["action"],
            int(task_ids[i]),
            i * episodes_per_task + e,
            rows[(i, e)]["perturbed"],
        )
        for i in range(len(tasks))
        for e in range(episodes_per_task)
        if success[i, e]
    ]
    data = episodes_to_dataset(episodes)
    perturbed = np.concatenate([ep[4] for ep in episodes]) if episodes else np.zeros(0, bool)
    summary = {
        "episodes": int(success.size),
        "successful_episodes": int(success.sum()),
        "expert_success_per_task": {t: float(success[i].mean()) for i, t in enumerate(tasks)},
        "samples": int(data.obs.shape[0]),
        "perturbed_step_share": float(perturbed.mean()) if perturbed.size else 0.0,
        "control_steps_simulated": int(outcomes["steps"].sum()),
        "seconds": time.perf_counter() - start,
    }
    return data, summary


def episodes_to_dataset(episodes) -> Dataset:
    """Training rows from whole episodes: each step's observation with the expert's next H
    actions, padded past the episode's end with the finished expert's action.

    Args:
      episodes: iterable of (obs (n, O), actions (n, d), task id, episode id) or of
        (obs, actions, task id, episode id, perturbed (n,) bool): with the flags, row t is
        `clean` when none of the executed steps t..t+H-1 was perturbed (steps past the
        end count as unperturbed).
    """
    done_pad = np.broadcast_to(np.asarray(_DONE_ACTION, np.float32), (HORIZON - 1, ACTION_DIM))
    rows_obs, rows_chunk, rows_task, rows_ep, rows_clean = [], [], [], [], []
    flagged = None
    for episode in episodes:
        obs, acts, task, ep = episode[:4]
        has_flags = len(episode) > 4
        if flagged is None:
            flagged = has_flags
        elif flagged != has_flags:
            raise ValueError("either every episode has perturbation flags or none has")
        n = obs.shape[0]
        padded = np.concatenate([np.asarray(acts, np.float32), done_pad])
        windows = np.lib.stride_tricks.sliding_window_view(padded, (HORIZON, ACTION_DIM))
        rows_chunk.append(windows[:n, 0])
        rows_obs.append(obs)
        rows_task.append(np.full(n, task, np.int32))
        rows_ep.append(np.full(n, ep, np.int32))
        if has_flags:
            bad = np.concatenate([np.asarray(episode[4], bool), np.zeros(HORIZON - 1, bool)])
            rows_clean.append(~np.lib.stride_tricks.sliding_window_view(bad, HORIZON).any(1)[:n])
    if not rows_obs:
        raise ValueError("no successful episode to train on")
    return Dataset(
        obs=np.concatenate(rows_obs).astype(np.float32),
        chunks=np.concatenate(rows_chunk).astype(np.float32),
        task=np.concatenate(rows_task),
        episode=np.concatenate(rows_ep),
        clean=np.concatenate(rows_clean) if flagged else None,
    )


# ----------------------------------------------------------------------------- training


def _statistics(data: Dataset) -> dict:
    obs_mean = data.obs.mean(0)
    obs_std = data.obs.std(0)
    obs_std = np.where(obs_std < 1e-6, 1.0, obs_std)  # constant features pass unscaled
    flat = data.chunks.reshape(-1, ACTION_DIM)
    q01, q99 = np.quantile(flat, 0.01, axis=0), np.quantile(flat, 0.99, axis=0)
    mid, half = 0.5 * (q01 + q99), np.maximum(0.5 * (q99 - q01), _MIN_HALF_RANGE)
    return {
        "obs_mean": obs_mean.astype(np.float32),
        "obs_std": obs_std.astype(np.float32),
        "action_q01": (mid - half).astype(np.float32),
        "action_q99": (mid + half).astype(np.float32),
    }


def fit(
    data: Dataset,
    config: TrainConfig,
    seed: int,
    progress: bool = True,
    log_every: int = 100,
) -> tuple[TrainedPolicy, dict]:
    """Trains the velocity field on `data` by the flow-matching loss (module docstring).

    Deterministic given (data, config, seed) on one machine. Returns the policy and a log:
    {"loss": [(step, mean loss over the last log_every steps)], "seconds": ...}.
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    stats = _statistics(data)
    norm = QuantileNormalizer(stats["action_q01"], stats["action_q99"])
    obs_n = jnp.asarray((data.obs - stats["obs_mean"]) / stats["obs_std"])
    chunks_n = jnp.asarray(norm.normalize(jnp.asarray(data.chunks)))
    key = jax.random.PRNGKey(seed)
    k_init, k_train = jax.random.split(key)
    params = init_params(k_init, config)
    schedule = optax.warmup_cosine_decay_schedule(
        0.0, config.learning_rate, config.warmup, max(config.steps, config.warmup + 1), 1e-2
    )
    opt = optax.chain(
        optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=config.weight_decay)
    )
    opt_state = opt.init(params)
    m = obs_n.shape[0]
    batch = min(config.batch_size, m)

    def one_step(carry, step):
        params, opt_state = carry
        k = jax.random.fold_in(k_train, step)
        k_idx, k_loss = jax.random.split(k)
        idx = jax.random.randint(k_idx, (batch,), 0, m)
        loss, grads = jax.value_and_grad(flow_matching_loss)(
            params, obs_n[idx], chunks_n[idx], k_loss
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    @jax.jit
    def run_block(params, opt_state, first):
        steps = first + jnp.arange(log_every)
        (params, opt_state), losses = jax.lax.scan(one_step, (params, opt_state), steps)
        return params, opt_state, jnp.mean(losses)

    log = []
    blocks = max(1, math.ceil(config.steps / log_every))
    bar = tqdm(range(blocks), desc="flow-matching training", disable=not progress)
    for blk in bar:
        params, opt_state, loss = run_block(params, opt_state, jnp.int32(blk * log_every))
        log.append(((blk + 1) * log_every, float(loss)))
        bar.set_postfix(loss=f"{float(loss):.4f}")
    bar.close()
    policy = TrainedPolicy(
        params=params,
        obs_mean=jnp.asarray(stats["obs_mean"]),
        obs_std=jnp.asarray(stats["obs_std"]),
        action_q01=jnp.asarray(stats["action_q01"]),
        action_q99=jnp.asarray(stats["action_q99"]),
    )
    return policy, {
        "loss": log,
        "seconds": time.perf_counter() - start,
        "steps": blocks * log_every,
    }


def train(
    seed: int = 0,
    config: TrainConfig | None = None,
    out: str | Path | None = None,
    progress: bool = True,
    slots_per_task: int = _SLOTS_PER_TASK,
) -> tuple[TrainedPolicy, dict]:
    """Collects demonstrations, trains, and (with `out`) saves: what `jaxsafe train` runs.

    `slots_per_task` is how many worlds per task the collection simulates at once (more
    on a GPU); which episodes are collected does not depend on it.

    Returns the policy and its metadata (the config, data summary, loss log and timings,
    also written next to the weights).
    """
    import mujoco

    config = config or TrainConfig()
    start = time.perf_counter()
    data, summary = collect(
        seed,
        config.episodes_per_task,
        config.action_noise,
        progress=progress,
        grip_glitch=config.grip_glitch,
        drift_rate=config.drift_rate,
        drift_scale=config.drift_scale,
        slots_per_task=slots_per_task,
    )
    if config.clean_windows:
        data = data.select(data.clean)
        summary["samples_trained"] = int(data.obs.shape[0])
        if data.obs.shape[0] == 0:
            raise ValueError("clean_windows left no row: every label window was perturbed")
    policy, log = fit(data, config, seed, progress=progress)
    meta = {
        "format": _FORMAT,
        "seed": seed,
        "config": dataclasses.asdict(config),
        "horizon": HORIZON,
        "action_dim": ACTION_DIM,
        "obs_dim": OBS_DIM,
        "tasks": list(TASKS),
        "tau_sampling": "0.999 * Beta(1.5, 1) + 0.001 (openpi pi0)",
        "data": summary,
        "training": {"final_loss": log["loss"][-1][1], "seconds": log["seconds"]},
        "loss_log": log["loss"],
        "total_seconds": time.perf_counter() - start,
        "versions": {
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "optax": optax.__version__,
        },
        "backend": jax.default_backend(),
    }
    policy = dataclasses.replace(policy, metadata=_Meta(meta))
    if out is not None:
        save(out, policy)
    return policy, meta


# ----------------------------------------------------------------------------- rollouts


def rollout(
    policy: TrainedPolicy,
    scenario_names: Sequence[str],
    episodes: int,
    obstacle_free: bool | Sequence[bool],
    key: jax.Array,
    *,
    execute: int = 8,
    num_steps: int = 10,
    method: str = "none",
    config: Any = None,
    slots: int = _SLOTS_PER_TASK,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Closed-loop episodes of the policy through `jaxsafe.sample` (the benchmark's seeded
    episodes 0..episodes-1 of every scenario), in an episode pool (`jaxsafe.bench.pool`:
    `slots` worlds per scenario, one compiled program for all scenarios).

    `obstacle_free` is one flag or one per scenario (so obstacle-free and obstacle runs
    share one compiled program and one call).

    Every `execute` control steps a chunk is drawn (num_steps Euler steps, `method`;
    obstacles from the scene, single-integrator predictor through the policy's
    normaliser), un-normalised and its first `execute` actions run. The sampler's noise for
    chunk r of episode e of a scenario is keyed by (key, scenario seed, e, r). Returns per
    (scenario, episode) arrays: success, collided, robot_contact, steps.
    """
    import jaxsafe
    import jaxsafe.scenes as scenes
    from jaxsafe.bench import pool

    if not 1 <= execute <= HORIZON:
        raise ValueError(f"execute must be in 1..{HORIZON}; got {execute}")
    envs = [scenes.make(n) for n in scenario_names]
    tasks = jnp.asarray([task_index(n) for n in scenario_names], jnp.int32)
    free = jnp.asarray(np.broadcast_to(np.asarray(obstacle_free, bool), (len(envs),)))
    config = config or jaxsafe.SafetyConfig()
    predictor = jaxsafe.SingleIntegrator(normalizer=policy.normalizer)
    chunks_per_segment = max(1, _BLOCK_STEPS // execute)

    def begin(env, ctx, episode):
        _, is_free = ctx
        noise_key = jax.random.fold_in(jax.random.fold_in(key, env.params.seed), episode)
        return env.reset(episode, is_free), noise_key, jnp.int32(0)

    def segment(env, ctx, carry, episode):
        task, _ = ctx

        def one_chunk(c, _):
            state, noise_key, r = c
            draw = jaxsafe.sample(
                policy,
                jax.random.fold_in(noise_key, r),
                observation(env, state, task),
                env.tcp(state),
                env.obstacle_spheres(state),
                config,
                predictor,
                method=method,
                num_steps=num_steps,
                horizon=HORIZON,
                action_dim=ACTION_DIM,
            )
            actions = policy.normalizer.unnormalize(draw.actions)
            live = ~state.done
            state, _ = jax.lax.scan(lambda s, a: (env.step(s, a), None), state, actions[:execute])
            return (state, noise_key, r + 1), {"live": live}

        return jax.lax.scan(one_chunk, carry, None, length=chunks_per_segment)

    outcomes, _ = pool.run(
        envs,
        episodes,
        begin,
        segment,
        context=(tasks, free),
        slots=slots,
        progress=progress,
        desc="policy episodes",
    )
    return outcomes
