"""The trained tabletop flow-matching policy: its network, weights and checkpoint files.

Notation (single sample; batch with `jax.vmap`):
  H, d     chunk horizon 10 and action dimension 7 (the scenes' normalised actions)
  O        `OBS_DIM` observation features (the tabletop's
           `jaxsafe.scenes.tabletop.observation`; this module knows no scene)
  x        (H, d) a noisy chunk in the policy's normalised action space
  tau      () flow time, 1 = noise -> 0 = actions (pi0's convention)

Training (`jaxsafe.bench.train`, what `jaxsafe train` runs) follows openpi's pi0 loss
(`flow_matching_loss`): x_tau = tau * noise + (1 - tau) * actions with
tau = 0.999 * Beta(1.5, 1) + 0.001 (more weight near the noise end, as openpi samples it),
target noise - actions, mean squared error. Actions are quantile-normalised per dimension
(openpi's a = (x + 1) / 2 * (q99 - q01) + q01, from the training chunks), observations
mean/std-normalised; both sets of statistics are stored with the weights.

Like pi0.5 the policy never sees obstacles: its demonstrations are the obstacle-UNAWARE
scripted expert's in obstacle-free versions of the 16 tasks, and the observation has no
obstacle features.

Names that moved keep working here (PEP 562, loaded on first use): `observation`,
`task_index`, `TASKS` (now `jaxsafe.scenes.tabletop.observation`) and `Dataset`,
`collect`, `episodes_to_dataset`, `fit`, `train`, `rollout` (now `jaxsafe.bench.train`).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.dynamics.normalize import QuantileNormalizer

__all__ = [
    "OBS_DIM",
    "HORIZON",
    "ACTION_DIM",
    "TrainConfig",
    "TrainedPolicy",
    "init_params",
    "network",
    "flow_matching_loss",
    "save",
    "load",
    "load_default",
    "DEFAULT_WEIGHTS",
]

HORIZON, ACTION_DIM = 10, 7
# The network's observation size: the features of jaxsafe.scenes.tabletop.observation
# (tests/test_trained_policy.py asserts that they agree).
OBS_DIM = 74
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "tabletop_flow"
_FORMAT = "jaxsafe.trained_policy/1"

# Moved names, resolved on first use so that this layer imports no scene or experiment.
_MOVED = {
    "TASKS": "jaxsafe.scenes.tabletop.observation",
    "task_index": "jaxsafe.scenes.tabletop.observation",
    "observation": "jaxsafe.scenes.tabletop.observation",
    "Dataset": "jaxsafe.bench.train",
    "collect": "jaxsafe.bench.train",
    "episodes_to_dataset": "jaxsafe.bench.train",
    "fit": "jaxsafe.bench.train",
    "train": "jaxsafe.bench.train",
    "rollout": "jaxsafe.bench.train",
    "_SLOTS_PER_TASK": "jaxsafe.bench.train",
}


def __getattr__(name: str) -> Any:
    if name in _MOVED:
        return getattr(importlib.import_module(_MOVED[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ----------------------------------------------------------------------------- network


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of `train` (static: hashable).

    Attributes:
      episodes_per_task: demonstrations collected per task (successful ones are kept).
      action_noise: max std of the Gaussian noise added to the expert's executed
        translation actions (per episode uniform in [0, action_noise]; labels stay clean),
        so the data shows recoveries from small drifts (DART-style).
      grip_glitch: per-step rate of a spurious 3-8 step gripper close away from the
        objects (see `collect`), so the data shows the expert reopening it.
      width, depth: the residual MLP (depth blocks of width units).
      steps, batch_size, learning_rate, warmup: optax AdamW with warmup + cosine decay.
      weight_decay: AdamW's.
      time_features: sin/cos pairs of the flow-time embedding.
      drift_rate, drift_scale: per-step rate of a 3-8 step drift burst, during which a
        constant random translation offset of up to drift_scale units per axis is added
        to the executed action (larger excursions than the per-step noise, to recover from).
      clean_windows: keep only the training rows whose H-step label window was executed
        unperturbed (no noise, drift or glitch inside it). With perturbed steps inside the
        window the later labels react to perturbations the policy cannot foresee, so a
        sampled chunk would replay corrections for drifts that do not happen.
    """

    episodes_per_task: int = 64
    action_noise: float = 0.0
    grip_glitch: float = 0.02
    width: int = 384
    depth: int = 4
    steps: int = 20000
    batch_size: int = 256
    learning_rate: float = 1e-3
    warmup: int = 500
    weight_decay: float = 1e-4
    time_features: int = 16
    drift_rate: float = 0.03
    drift_scale: float = 0.5
    clean_windows: bool = True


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
