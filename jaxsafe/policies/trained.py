"""A small flow-matching policy for the tabletop suites: data, training, weights, rollouts.

Notation (single sample; batch with `jax.vmap`):
  H, d     chunk horizon 10 and action dimension 7 (the scenes' normalised actions)
  O        `OBS_DIM` observation features, built by `observation(env, state, task)`
  x        (H, d) a noisy chunk in the policy's normalised action space
  tau      () flow time, 1 = noise -> 0 = actions (pi0's convention)

Training follows openpi's pi0 loss: x_tau = tau * noise + (1 - tau) * actions with
tau = 0.999 * Beta(1.5, 1) + 0.001 (more weight near the noise end, as openpi samples it),
target noise - actions, mean squared error. Actions are quantile-normalised per dimension
(openpi's a = (x + 1) / 2 * (q99 - q01) + q01, from the training chunks), observations
mean/std-normalised; both sets of statistics are stored with the weights.

Like pi0.5 the policy never sees obstacles: its demonstrations are the obstacle-UNAWARE
scripted expert's (`jaxsafe.scenes.experts`, aware=False) in obstacle-free versions of the
16 tasks (`reset_from_key(..., obstacle_free=True)`), and the observation has no obstacle
features. Data collection is one vmapped MJX program over tasks x episodes.

The observation (world frame, metres; all from the simulator state, as LIBERO's
state-based policies see it):
  tcp (3), hand x and y axes (6), finger opening (1), holding an object (1),
  holding the drawer (1), object grasp points (N_OBJ x 3) and the same relative to the TCP
  (N_OBJ x 3), goal targets of the object centres (N_GOAL x 3) relative to the TCP
  (N_GOAL x 3) and relative to their objects (N_GOAL x 3), drawer handle relative to the
  TCP (3), drawer opening (1), goals in use (N_GOAL), a one-hot task (16).
"""

from __future__ import annotations

import dataclasses
import json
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

__all__ = [
    "TASKS",
    "OBS_DIM",
    "HORIZON",
    "ACTION_DIM",
    "TrainConfig",
    "TrainedPolicy",
    "Dataset",
    "task_index",
    "observation",
    "init_params",
    "network",
    "flow_matching_loss",
    "collect",
    "fit",
    "train",
    "save",
    "load",
    "load_default",
    "rollout",
    "DEFAULT_WEIGHTS",
]

HORIZON, ACTION_DIM = 10, 7
N_OBJ, N_GOAL = 2, 2  # the scenes' slots (jaxsafe.scenes.tabletop)
TASKS = tuple(
    f"{suite}_{i}" for suite in ("spatial", "object", "goal", "long") for i in range(1, 5)
)
OBS_DIM = 3 + 6 + 1 + 1 + 1 + 2 * N_OBJ * 3 + 3 * N_GOAL * 3 + 3 + 1 + N_GOAL + len(TASKS)
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "tabletop_flow"
_FORMAT = "jaxsafe.trained_policy/1"
_MIN_HALF_RANGE = 0.01  # floor of (q99 - q01) / 2: rotation dims are constant in the data
# Episodes per task in one compiled call (a progress-bar tick). On this shared 2-core CPU
# (jax 0.10.2) vmapped MJX programs of 32 to 320 worlds hung inside XLA's runtime with its
# default threading (every thread idle, the result never ready); with
# --xla_cpu_multi_thread_eigen=false and the process pinned to one core they ran (README).
_EPISODES_PER_CALL = 2
_DONE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # the finished expert's action


def task_index(name: str) -> int:
    """Index 0..15 of the task a scenario name belongs to ("goal_3_level_II" -> 10)."""
    task = name.rsplit("_level_", 1)[0]
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r} (from {name!r}); tasks: {', '.join(TASKS)}")
    return TASKS.index(task)


# ----------------------------------------------------------------------------- observation


def observation(env: Any, state: Any, task: jax.Array) -> jax.Array:
    """(OBS_DIM,) the policy's observation of a tabletop state (module docstring).

    Args:
      env: a `jaxsafe.scenes.Tabletop` (its params may be traced, as in vmapped rollouts).
      state: its `State`. task: () int, `task_index` of the scenario.
    Returns:
      float features in metres (world frame) plus flags and the one-hot task; no obstacle.
    """
    from jaxsafe.scenes import tabletop as tt

    p, idx = env.params, env.index
    d = state.data
    dtype = d.qpos.dtype
    tcp = d.site_xpos[idx.arm.tcp_site]
    rot = d.site_xmat[idx.arm.tcp_site]
    objs = d.xpos[jnp.asarray(idx.object_body)]
    grasp = objs + jnp.concatenate([jnp.zeros((N_OBJ, 2), dtype), p.obj_grasp_dz[:, None]], 1)
    targets, target_rel_obj = [], []
    for g in range(N_GOAL):
        o = p.goal_obj[g]
        xy = tt.goal_xy(p, state.layout, g)
        z = tt.goal_z(p, g) + p.obj_half[o, 2]
        target = jnp.concatenate([xy, z[None]])
        targets.append(target)
        target_rel_obj.append(target - objs[o])
    targets = jnp.stack(targets)
    handle = tt.drawer_handle(p, idx, state)
    has_drawer = p.drawer_fix >= 0
    handle_rel = jnp.where(has_drawer, handle - tcp, 0.0)
    holding = (state.attached >= 0) & (state.attached < N_OBJ)
    feats = [
        tcp,
        rot[:, 0],
        rot[:, 1],
        state.fingers[None],
        holding.astype(dtype)[None],
        (state.attached == N_OBJ).astype(dtype)[None],
        grasp.reshape(-1),
        (grasp - tcp[None, :]).reshape(-1),
        (targets - tcp[None, :]).reshape(-1),
        jnp.stack(target_rel_obj).reshape(-1),
        targets.reshape(-1),
        handle_rel,
        state.drawer[None],
        p.goal_used.astype(dtype),
        jax.nn.one_hot(task, len(TASKS), dtype=dtype),
    ]
    return jnp.concatenate(feats)


# ----------------------------------------------------------------------------- network


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of `train` (static: hashable).

    Attributes:
      episodes_per_task: demonstrations collected per task (successful ones are kept).
      action_noise: max std of the Gaussian noise added to the expert's executed
        translation actions (per episode uniform in [0, action_noise]; labels stay clean),
        so the data shows recoveries from small drifts (DART-style).
      width, depth: the residual MLP (depth blocks of width units).
      steps, batch_size, learning_rate, warmup: optax AdamW with warmup + cosine decay.
      weight_decay: AdamW's.
    """

    episodes_per_task: int = 8
    action_noise: float = 0.15
    width: int = 384
    depth: int = 4
    steps: int = 6000
    batch_size: int = 256
    learning_rate: float = 1e-3
    warmup: int = 500
    weight_decay: float = 1e-4
    time_features: int = 16


def _dense(key, n_in, n_out, scale=1.0):
    w = jax.random.normal(key, (n_in, n_out), jnp.float32) * (scale * math.sqrt(2.0 / n_in))
    return {"w": w, "b": jnp.zeros((n_out,), jnp.float32)}


def init_params(key: jax.Array, config: TrainConfig) -> dict:
    """Weights of the residual MLP: input layer, `depth` pre-LayerNorm blocks, output layer."""
    n_in = HORIZON * ACTION_DIM + 2 * config.time_features + OBS_DIM
    keys = jax.random.split(key, config.depth + 2)
    blocks = [
        {
            "ln": {"scale": jnp.ones((config.width,)), "bias": jnp.zeros((config.width,))},
            **_dense(keys[1 + i], config.width, config.width, 0.5),
        }
        for i in range(config.depth)
    ]
    out = _dense(keys[-1], config.width, HORIZON * ACTION_DIM, 0.1)
    return {
        "input": _dense(keys[0], n_in, config.width),
        "blocks": blocks,
        "out_ln": {"scale": jnp.ones((config.width,)), "bias": jnp.zeros((config.width,))},
        "output": out,
    }


def _layer_norm(h, ln):
    mu = jnp.mean(h, axis=-1, keepdims=True)
    var = jnp.var(h, axis=-1, keepdims=True)
    return (h - mu) * jax.lax.rsqrt(var + 1e-5) * ln["scale"] + ln["bias"]


def _time_embedding(tau: jax.Array, n: int) -> jax.Array:
    """(2n,) sin/cos features with periods log-spaced from 4e-3 to 4 (as pi0's)."""
    period = 4e-3 * (4.0 / 4e-3) ** (jnp.arange(n, dtype=jnp.float32) / max(n - 1, 1))
    phase = 2 * jnp.pi * tau / period
    return jnp.concatenate([jnp.sin(phase), jnp.cos(phase)])


def network(params: dict, x: jax.Array, tau: jax.Array, obs_n: jax.Array) -> jax.Array:
    """Velocity (H, d) at the normalised chunk x (H, d), tau () and normalised obs (O,)."""
    n_time = params["input"]["w"].shape[0] - HORIZON * ACTION_DIM - OBS_DIM
    temb = _time_embedding(jnp.asarray(tau, jnp.float32), n_time // 2)
    h = jnp.concatenate([x.reshape(-1).astype(jnp.float32), temb, obs_n.astype(jnp.float32)])
    h = h @ params["input"]["w"] + params["input"]["b"]
    for blk in params["blocks"]:
        h = h + jax.nn.gelu(_layer_norm(h, blk["ln"])) @ blk["w"] + blk["b"]
    h = jax.nn.gelu(_layer_norm(h, params["out_ln"]))
    out = h @ params["output"]["w"] + params["output"]["b"]
    return out.reshape(x.shape).astype(x.dtype)


@dataclasses.dataclass(frozen=True)
class TrainedPolicy:
    """The trained velocity field with its normalisation statistics (a pytree).

    Call it as a jaxsafe velocity field: `policy(actions (H, d), tau (), obs (O,))`, with
    `actions` in the policy's quantile-normalised space and `obs` the raw `observation`
    (it is normalised inside). `policy.normalizer.unnormalize(chunk)` gives the scenes'
    (7,) actions; `SingleIntegrator(normalizer=policy.normalizer)` predicts metres.

    Attributes:
      params: network weights (float32). obs_mean, obs_std: (O,). action_q01, action_q99:
      (d,) in the scenes' action units. metadata: JSON-able dict (static).
    """

    params: dict
    obs_mean: jax.Array
    obs_std: jax.Array
    action_q01: jax.Array
    action_q99: jax.Array
    metadata: Any = None

    @property
    def normalizer(self) -> QuantileNormalizer:
        return QuantileNormalizer(self.action_q01, self.action_q99)

    def normalize_obs(self, obs: jax.Array) -> jax.Array:
        return (obs - self.obs_mean) / self.obs_std

    def __call__(self, actions: jax.Array, tau: jax.Array, obs: jax.Array) -> jax.Array:
        return network(self.params, actions, tau, self.normalize_obs(obs))


class _Meta:
    """A metadata dict as a static pytree field: hashed and compared by its JSON text."""

    def __init__(self, value):
        self.value = value
        self._key = json.dumps(value, sort_keys=True, default=str)

    def __eq__(self, other):
        return isinstance(other, _Meta) and other._key == self._key

    def __hash__(self):
        return hash(self._key)


jax.tree_util.register_dataclass(
    TrainedPolicy,
    data_fields=["params", "obs_mean", "obs_std", "action_q01", "action_q99"],
    meta_fields=["metadata"],
)


def flow_matching_loss(
    params: dict, obs_n: jax.Array, chunks_n: jax.Array, key: jax.Array
) -> jax.Array:
    """pi0's loss on a batch: obs_n (B, O) and chunks_n (B, H, d), both normalised.

    tau ~ 0.999 Beta(1.5, 1) + 0.001, noise ~ N(0, I); mean of |v(x_tau) - (noise - a)|^2.
    """
    k_tau, k_noise = jax.random.split(key)
    b = chunks_n.shape[0]
    tau = 0.999 * jax.random.beta(k_tau, 1.5, 1.0, (b,)) + 0.001
    noise = jax.random.normal(k_noise, chunks_n.shape, chunks_n.dtype)
    x = tau[:, None, None] * noise + (1.0 - tau[:, None, None]) * chunks_n
    v = jax.vmap(network, (None, 0, 0, 0))(params, x, tau, obs_n)
    return jnp.mean((v - (noise - chunks_n)) ** 2)


# ----------------------------------------------------------------------------- data


class Dataset(NamedTuple):
    """Demonstrations: obs (M, O) raw observations; chunks (M, H, d) the expert's next H
    actions (scene units; padded with the finished action past the episode's end);
    task (M,) int; episode (M,) int (global episode number)."""

    obs: np.ndarray
    chunks: np.ndarray
    task: np.ndarray
    episode: np.ndarray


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
) -> tuple[Dataset, dict]:
    """Rolls the obstacle-unaware expert out in obstacle-free episodes of `tasks`.

    One compiled program, vmapped over tasks x episodes, stepped from Python (one call per
    control step, so the loop ends when every episode has). Initial states come from keys
    derived from `seed` (not the benchmark's seeded episodes 0..49). Only successful
    episodes are kept. Returns the dataset and a summary (episodes, success, seconds).
    """
    from tqdm.auto import tqdm

    from jaxsafe.scenes import experts

    start = time.perf_counter()
    envs = _task_envs(tasks)
    base = envs[0]
    arrays = _stack([e.model_arrays for e in envs])
    params = _stack([e.params for e in envs])
    task_ids = jnp.asarray([TASKS.index(t) for t in tasks], jnp.int32)
    n_t, n_e = len(tasks), episodes_per_task
    root = jax.random.fold_in(jax.random.PRNGKey(seed), 0x7A11)
    ep_keys = jax.random.split(root, n_t * n_e).reshape(n_t, n_e, -1)
    sigmas = jax.random.uniform(jax.random.fold_in(root, 1), (n_t, n_e), maxval=action_noise)

    def env_of(arr, par):
        return dataclasses.replace(base, model_arrays=arr, params=par)

    limit = max(e.step_limit for e in envs)

    def episode(arr, par, task, key, sigma):
        env = env_of(arr, par)
        state = env.reset_from_key(key, True)
        expert = experts.init(env, state, False)
        dtype = state.data.qpos.dtype
        bufs = (jnp.zeros((limit, OBS_DIM), dtype), jnp.zeros((limit, ACTION_DIM), dtype))

        def body(carry):
            s, x, (obs_buf, act_buf) = carry
            a, x = experts.act(env, s, x)
            obs_buf = obs_buf.at[s.steps].set(observation(env, s, task))
            act_buf = act_buf.at[s.steps].set(a)
            noise = sigma * jax.random.normal(jax.random.fold_in(key, s.steps), (3,), a.dtype)
            return env.step(s, a.at[:3].add(noise)), x, (obs_buf, act_buf)

        state, _, (obs_buf, act_buf) = jax.lax.while_loop(
            lambda c: ~c[0].done, body, (state, expert, bufs)
        )
        return obs_buf, act_buf, state.steps, state.success

    inner = jax.vmap(episode, (None, None, None, 0, 0))
    run_block = jax.jit(jax.vmap(inner, (0, 0, 0, 0, 0)))
    per_block = min(n_e, _EPISODES_PER_CALL)
    outs = []
    bar = tqdm(
        range(0, n_e, per_block),
        desc="expert demonstrations (MJX)",
        unit="block",
        disable=not progress,
    )
    for first in bar:
        sl = slice(first, first + per_block)
        keys, sig = ep_keys[:, sl], sigmas[:, sl]
        pad = per_block - keys.shape[1]  # the last block keeps the compiled shape
        if pad:
            keys = jnp.concatenate([keys, keys[:, :pad]], axis=1)
            sig = jnp.concatenate([sig, sig[:, :pad]], axis=1)
        out = run_block(arrays, params, task_ids, keys, sig)
        outs.append([np.asarray(o)[:, : per_block - pad] for o in out])
    bar.close()
    obs_arr, act_arr, steps, success = (np.concatenate(o, axis=1) for o in zip(*outs, strict=True))
    done_pad = np.broadcast_to(np.asarray(_DONE_ACTION, act_arr.dtype), (HORIZON - 1, ACTION_DIM))
    rows_obs, rows_chunk, rows_task, rows_ep = [], [], [], []
    for i in range(n_t):
        for e in range(n_e):
            if not success[i, e]:
                continue
            n = int(steps[i, e])
            acts = np.concatenate([act_arr[i, e, :n], done_pad])
            windows = np.lib.stride_tricks.sliding_window_view(acts, (HORIZON, ACTION_DIM))
            rows_chunk.append(windows[:n, 0])
            rows_obs.append(obs_arr[i, e, :n])
            rows_task.append(np.full(n, TASKS.index(tasks[i]), np.int32))
            rows_ep.append(np.full(n, i * n_e + e, np.int32))
    data = Dataset(
        obs=np.concatenate(rows_obs).astype(np.float32),
        chunks=np.concatenate(rows_chunk).astype(np.float32),
        task=np.concatenate(rows_task),
        episode=np.concatenate(rows_ep),
    )
    summary = {
        "episodes": n_t * n_e,
        "successful_episodes": int(success.sum()),
        "expert_success_per_task": {t: float(success[i].mean()) for i, t in enumerate(tasks)},
        "samples": int(data.obs.shape[0]),
        "control_steps_simulated": int(steps.sum()),
        "seconds": time.perf_counter() - start,
    }
    return data, summary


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
) -> tuple[TrainedPolicy, dict]:
    """Collects demonstrations, trains, and (with `out`) saves: what `jaxsafe train` runs.

    Returns the policy and its metadata (the config, data summary, loss log and timings,
    also written next to the weights).
    """
    import mujoco

    config = config or TrainConfig()
    start = time.perf_counter()
    data, summary = collect(seed, config.episodes_per_task, config.action_noise, progress=progress)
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


# ----------------------------------------------------------------------------- weights


def _leaves(policy: TrainedPolicy) -> dict[str, np.ndarray]:
    arrays = {
        "obs_mean": policy.obs_mean,
        "obs_std": policy.obs_std,
        "action_q01": policy.action_q01,
        "action_q99": policy.action_q99,
    }
    for path, leaf in jax.tree_util.tree_flatten_with_path(policy.params)[0]:
        arrays["params" + jax.tree_util.keystr(path)] = leaf
    return {k: np.asarray(v) for k, v in arrays.items()}


def save(path: str | Path, policy: TrainedPolicy) -> tuple[Path, Path]:
    """Writes `<path>.npz` (arrays, no pickle) and `<path>.json` (config and metadata)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(_metadata(policy) or {})
    params = policy.params
    meta.setdefault("format", _FORMAT)
    meta["network"] = {
        "width": int(params["input"]["w"].shape[1]),
        "depth": len(params["blocks"]),
        "time_features": int((params["input"]["w"].shape[0] - HORIZON * ACTION_DIM - OBS_DIM) // 2),
    }
    npz, js = path.with_suffix(".npz"), path.with_suffix(".json")
    with open(npz, "wb") as f:
        np.savez(f, **_leaves(policy))
    js.write_text(json.dumps(meta, indent=1) + "\n")
    return npz, js


def _metadata(policy: TrainedPolicy) -> dict | None:
    m = policy.metadata
    return m.value if isinstance(m, _Meta) else m


def load(path: str | Path) -> TrainedPolicy:
    """Reads a policy written by `save` (bitwise the same arrays)."""
    path = Path(path)
    meta = json.loads(path.with_suffix(".json").read_text())
    if meta.get("format") != _FORMAT:
        raise ValueError(f"{path}: not a {_FORMAT} checkpoint (format {meta.get('format')!r})")
    net = meta["network"]
    config = TrainConfig(width=net["width"], depth=net["depth"], time_features=net["time_features"])
    template = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), config))
    with np.load(path.with_suffix(".npz"), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    leaves = []
    for p, spec in flat:
        a = arrays["params" + jax.tree_util.keystr(p)]
        if a.shape != spec.shape:
            raise ValueError(
                f"{path}: {jax.tree_util.keystr(p)} has shape {a.shape}, not {spec.shape}"
            )
        leaves.append(jnp.asarray(a))
    return TrainedPolicy(
        params=jax.tree_util.tree_unflatten(treedef, leaves),
        obs_mean=jnp.asarray(arrays["obs_mean"]),
        obs_std=jnp.asarray(arrays["obs_std"]),
        action_q01=jnp.asarray(arrays["action_q01"]),
        action_q99=jnp.asarray(arrays["action_q99"]),
        metadata=_Meta(meta),
    )


def load_default() -> TrainedPolicy:
    """The checkpoint shipped in the package (`DEFAULT_WEIGHTS`): see `TrainedPolicy`."""
    return load(DEFAULT_WEIGHTS)


# ----------------------------------------------------------------------------- rollouts


def rollout(
    policy: TrainedPolicy,
    scenario_names: Sequence[str],
    episodes: int,
    obstacle_free: bool | Sequence[bool],
    key: jax.Array,
    *,
    execute: int = 5,
    num_steps: int = 10,
    method: str = "none",
    config: Any = None,
    episodes_per_call: int = 1,
    progress: bool = True,
) -> dict[str, np.ndarray]:
    """Closed-loop episodes of the policy through `jaxsafe.sample`, vmapped over scenarios
    x episodes (the benchmark's seeded episodes 0..episodes-1).

    `obstacle_free` is one flag or one per scenario (so obstacle-free and obstacle runs
    share one compiled program and one call).

    Every `execute` control steps a chunk is drawn (num_steps Euler steps, `method`;
    obstacles from the scene, single-integrator predictor through the policy's
    normaliser), un-normalised and its first `execute` actions run. Returns per
    (scenario, episode) arrays: success, collided, robot_contact, steps.
    `episodes_per_call` episodes of every scenario run in one batch (one compiled program;
    see `_EPISODES_PER_CALL` on why batches stay small on the CPU).
    """
    from tqdm.auto import tqdm

    import jaxsafe
    import jaxsafe.scenes as scenes

    envs = [scenes.make(n) for n in scenario_names]
    base = envs[0]
    arrays = _stack([e.model_arrays for e in envs])
    params = _stack([e.params for e in envs])
    tasks = jnp.asarray([task_index(n) for n in scenario_names], jnp.int32)
    config = config or jaxsafe.SafetyConfig()
    predictor = jaxsafe.SingleIntegrator(normalizer=policy.normalizer)

    def env_of(arr, par):
        return dataclasses.replace(base, model_arrays=arr, params=par)

    def reset_one(arr, par, free, episode):
        key = jax.random.fold_in(jax.random.PRNGKey(par.seed), episode)  # as Tabletop.reset
        return env_of(arr, par).reset_from_key(key, free)

    def chunk_one(pol, arr, par, task, state, key):
        env = env_of(arr, par)
        obs = observation(env, state, task)
        draw = jaxsafe.sample(
            pol,
            key,
            obs,
            env.tcp(state),
            env.obstacle_spheres(state),
            config,
            predictor,
            method=method,
            num_steps=num_steps,
            horizon=HORIZON,
            action_dim=ACTION_DIM,
        )
        actions = pol.normalizer.unnormalize(draw.actions)

        def body(s, a):
            nxt = env.step(s, a)
            return jax.tree.map(lambda n, o: jnp.where(s.done, o, n), nxt, s), None

        state, _ = jax.lax.scan(body, state, actions[:execute])
        return state

    reset_fn = jax.jit(jax.vmap(jax.vmap(reset_one, (None, None, None, 0)), (0, 0, 0, None)))
    inner = jax.vmap(chunk_one, (None, None, None, None, 0, 0))
    chunk_fn = jax.jit(jax.vmap(inner, (None, 0, 0, 0, 0, 0)))
    free = jnp.asarray(np.broadcast_to(np.asarray(obstacle_free, bool), (len(scenario_names),)))
    limit = max(e.step_limit for e in envs)
    n_s = len(scenario_names)
    per_call = max(1, min(episodes, episodes_per_call))
    results = []
    bar = tqdm(total=episodes, desc="policy episodes per scenario", disable=not progress)
    for first in range(0, episodes, per_call):
        eps = jnp.arange(first, first + per_call)  # the last call may run a few extra
        state = reset_fn(arrays, params, free, eps)
        for r in range(math.ceil(limit / execute)):
            keys = jax.random.split(jax.random.fold_in(key, first * 100_003 + r), n_s * per_call)
            state = chunk_fn(policy, arrays, params, tasks, state, keys.reshape(n_s, per_call, -1))
            if not np.asarray(~state.done).any():
                break
        results.append(
            {
                "success": np.asarray(state.success),
                "collided": np.asarray(state.collided),
                "robot_contact": np.asarray(state.robot_contact),
                "steps": np.asarray(state.steps),
            }
        )
        bar.update(min(per_call, episodes - first))
    bar.close()
    return {k: np.concatenate([r[k] for r in results], 1)[:, :episodes] for k in results[0]}
