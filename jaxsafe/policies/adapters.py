"""Adapters: guard an external flow sampler (pi0, pi0.5, SmolVLA, your own) unchanged.

A flow-matching VLA exposes, somewhere inside its `sample_actions`, the velocity of its
action expert at a noisy chunk, usually as a closure over the observation's prefix (openpi
computes the KV cache once and closes over it):

  openpi / pi0 convention ("noise_at=1"):   v = f(x_t, t), x_t = t noise + (1 - t) actions,
                                             t from 1 (noise) to 0, x <- x + dt v, dt = -1/N
  forward convention ("noise_at=0"):        u = f(x_t, t), x_t = (1 - t) noise + t actions,
                                             t from 0 (noise) to 1, x <- x + dt u, dt = +1/N

jaxsafe needs three things from it: the velocity in jaxsafe's convention (`wrap_velocity`;
the first is jaxsafe's own, the second is mapped by t = 1 - tau, v = -u; for an openpi
model `openpi_velocity` builds f from the model's own pieces), the checkpoint's action
normalisation (`normalizer_from_stats`: the model's chunk is in normalised units while
barriers are in metres, so the predictor un-normalises before integrating positions), and
the chunk's shape (pi0: H = 50, D = 32; pi0.5-LIBERO: 10 x 32). `guard` bundles them with
a single-integrator predictor into a `Guarded`, whose `sample` draws a chunk and whose
`to_robot` gives what the robot executes.

Notation: B batch; x (H, D) a chunk in the model's normalised units, D >= d (openpi pads
to 32; statistics for the first d dims, the rest follow openpi's padding rule,
`jaxsafe.dynamics.normalize`); tau () jaxsafe's flow time; t openpi's.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Callable, Mapping
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import sampler as _sampler
from jaxsafe.dynamics.integrator import SingleIntegrator
from jaxsafe.dynamics.normalize import IdentityNormalizer, MeanStdNormalizer, QuantileNormalizer

__all__ = ["Guarded", "wrap_velocity", "openpi_velocity", "normalizer_from_stats", "guard"]

# openpi's stabiliser in transforms.Normalize / Unnormalize (std + 1e-6, q99 - q01 + 1e-6).
OPENPI_EPS = 1e-6


def _carried_times(num_steps: int, dtype) -> tuple[np.ndarray, np.ndarray]:
    """jaxsafe's grid tau_i = 1 - i/N and the times a loop carrying t <- t + dt reaches.

    openpi's `sample_actions` keeps its time in the `while_loop` carry and adds dt = -1/N
    each step in the working precision, so in float32 it evaluates the model at 0.79999995
    where 1 - 2/10 rounds to 0.8 (8 of 10 steps differ by 1-2 ulps). Returns two (N,)
    arrays of `dtype`.
    """
    dtype = np.dtype(dtype)
    grid = np.asarray(1.0 - np.arange(num_steps) / num_steps, dtype)
    carried = np.empty(num_steps, dtype)
    t, dt = dtype.type(1.0), dtype.type(-1.0 / num_steps)
    for i in range(num_steps):
        carried[i] = t
        t = dtype.type(t + dt)
    return grid, carried


def _to_carried_time(tau: jax.Array, num_steps: int) -> jax.Array:
    """tau, replaced by the carried loop's time where it is exactly a grid point of N."""
    grid, carried = _carried_times(num_steps, tau.dtype)
    i = jnp.clip(jnp.round((1.0 - tau) * num_steps).astype(jnp.int32), 0, num_steps - 1)
    return jnp.where(tau == jnp.asarray(grid)[i], jnp.asarray(carried)[i], tau)


def wrap_velocity(
    velocity_fn: Callable[..., jax.Array],
    *,
    noise_at: Literal[0, 1] = 1,
    takes_obs: bool = True,
    batched: bool = False,
    carried_time_steps: int | None = None,
) -> Callable[[jax.Array, jax.Array, Any], jax.Array]:
    """An external velocity function as a jaxsafe field `v(actions (H, D), tau (), obs)`.

    Args:
      velocity_fn: `f(x, t, obs)` (or `f(x, t)` with `takes_obs=False`, the observation
        closed over, as openpi's denoise step is, and as `openpi_velocity` returns).
      noise_at: 1 if t = 1 is pure noise (openpi's pi0/pi0.5, LeRobot's pi0): passed
        through unchanged; 0 if t = 0 is noise and t runs to 1 (rectified-flow / RTC
        codebases): mapped by t = 1 - tau and v = -u (`from_forward_time`).
      takes_obs: whether `velocity_fn` takes the observation as third argument.
      batched: `velocity_fn` expects a leading batch axis (x (B, H, D), t (B,)), as
        openpi's does: the adapter adds and removes a batch of one (vmap over jaxsafe's
        sampler then batches it for real).
      carried_time_steps: N of an openpi-style loop that carries its time as t <- t + dt
        (`openpi.models.pi0.Pi0.sample_actions`): at jaxsafe's grid times tau_i = 1 - i/N
        the field is evaluated at that loop's times instead (1-2 ulps away), so that an
        unguarded chunk equals openpi's bit for bit; other times pass unchanged. Only for
        noise_at=1. None (default): tau as is.
    """
    if noise_at not in (0, 1):
        raise ValueError(
            f"noise_at must be 0 or 1 (where the flow time is pure noise); got {noise_at!r}"
        )
    if carried_time_steps is not None:
        if (
            not isinstance(carried_time_steps, (int, np.integer))
            or isinstance(carried_time_steps, bool)
            or carried_time_steps < 1
        ):
            raise ValueError(
                f"carried_time_steps must be a positive int or None; got {carried_time_steps!r}"
            )
        if noise_at != 1:
            raise ValueError("carried_time_steps reproduces openpi's loop: it needs noise_at=1")

    def call(x, t, obs):
        if carried_time_steps is not None:
            t = _to_carried_time(jnp.asarray(t), int(carried_time_steps))
        if batched:
            x, t = x[None], jnp.reshape(t, (1,))
        out = velocity_fn(x, t, obs) if takes_obs else velocity_fn(x, t)
        return out[0] if batched else out

    if noise_at == 1:
        return call

    def velocity(actions, tau, obs):
        return -call(actions, 1.0 - tau, obs)

    return velocity


def _prefix_lm_mask(input_mask: jax.Array, ar_mask: jax.Array) -> jax.Array:
    """(B, N, N) bool: token q attends to valid token k iff cumsum(ar)[k] <= cumsum(ar)[q].

    openpi's attention rule (big_vision's): `ar_mask` (N,) or (B, N) starts a new causal
    block where True; `input_mask` (B, N) marks real (non-padding) tokens.
    """
    blocks = jnp.cumsum(jnp.broadcast_to(ar_mask, input_mask.shape), axis=1)
    causal = blocks[:, None, :] <= blocks[:, :, None]
    valid = jnp.logical_and(input_mask[:, None, :], input_mask[:, :, None])
    return jnp.logical_and(causal, valid)


def openpi_velocity(model: Any, observation: Any) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """`velocity(x_t (B, H, D), time (B,)) -> (B, H, D)` of an openpi pi0 / pi0.5 model.

    What `Pi0.sample_actions` does around its Euler loop (openpi's src/openpi/models/
    pi0.py, read at commit 15a9616), as a function: the prefix (images, prompt) goes
    through the language model once, here, and its KV cache is closed over; each call
    embeds the noisy chunk and time as the suffix (`embed_suffix`: action tokens, pi0's
    state token and time MLP or pi0.5's adaRMS conditioning), runs the action expert on it
    against the cache and projects the last H tokens with `action_out_proj`. Duck-typed:
    `model` needs openpi's `embed_prefix`, `embed_suffix`, `PaliGemma.llm` (with
    `kv_cache=` and `adarms_cond=`), `action_out_proj` and `action_horizon`; openpi is
    not imported. Hand the result to `guard(..., takes_obs=False, batched=True)`.

    Args:
      model: an openpi `Pi0` (`policy._model` of a loaded JAX policy), in eval mode.
      observation: the batched, *preprocessed* `openpi.models.model.Observation`
        (`preprocess_observation(None, obs, train=False)`, as `sample_actions` does first).
    Returns:
      The velocity in openpi's (and jaxsafe's) convention, t = 1 noise, in the model's
      normalised action units.
    """
    prefix_tokens, prefix_mask, prefix_ar_mask = model.embed_prefix(observation)
    prefix_positions = jnp.cumsum(prefix_mask, axis=1) - 1
    _, kv_cache = model.PaliGemma.llm(
        [prefix_tokens, None],
        mask=_prefix_lm_mask(prefix_mask, prefix_ar_mask),
        positions=prefix_positions,
    )
    num_prefix = jnp.sum(prefix_mask, axis=-1)[:, None]  # (B, 1) real prefix tokens

    def velocity(x_t: jax.Array, time: jax.Array) -> jax.Array:
        batch = x_t.shape[0]
        time = jnp.broadcast_to(time, (batch,))
        suffix_tokens, suffix_mask, suffix_ar_mask, adarms_cond = model.embed_suffix(
            observation, x_t, time
        )
        num_suffix = suffix_tokens.shape[1]
        # Queries are the suffix tokens; keys the cached prefix (all of its real tokens)
        # followed by the suffix under its own block-causal rule: (B, S, P + S).
        to_prefix = jnp.broadcast_to(
            prefix_mask[:, None, :], (batch, num_suffix, prefix_mask.shape[1])
        )
        mask = jnp.concatenate([to_prefix, _prefix_lm_mask(suffix_mask, suffix_ar_mask)], -1)
        positions = num_prefix + jnp.cumsum(suffix_mask, axis=-1) - 1
        (_, suffix_out), _ = model.PaliGemma.llm(
            [None, suffix_tokens],
            mask=mask,
            positions=positions,
            kv_cache=kv_cache,
            adarms_cond=[None, adarms_cond],
        )
        return model.action_out_proj(suffix_out[:, -model.action_horizon :])

    return velocity


_STAT_NAMES = ("q01", "q99", "mean", "std")


def _get(stats: Any, name: str):
    if isinstance(stats, Mapping):
        return stats.get(name)
    return getattr(stats, name, None)


def _action_stats(stats: Any, key: str) -> Any:
    """The action entry of any of openpi's layouts: a path, a JSON dict, NormStats."""
    if isinstance(stats, (str, os.PathLike)):
        path = pathlib.Path(stats)
        if path.is_dir():  # openpi's normalize.load(directory) reads directory/norm_stats.json
            path = path / "norm_stats.json"
        if not path.is_file():
            raise ValueError(f"normalisation statistics: no file at {path}")
        stats = json.loads(path.read_text())
    if isinstance(stats, Mapping):
        if "norm_stats" in stats:  # norm_stats.json as written by openpi
            stats = stats["norm_stats"]
        if key in stats:  # {"actions": ..., "state": ...}: json or normalize.load()'s dict
            stats = stats[key]
        elif not any(n in stats for n in _STAT_NAMES):
            raise ValueError(
                f"normalisation statistics have no {key!r} entry (have {sorted(stats)})"
            )
    elif not any(hasattr(stats, n) for n in _STAT_NAMES):
        raise ValueError(
            "normalisation statistics must be a path to norm_stats.json, a dict as in that "
            "file, or an object with q01/q99/mean/std attributes (openpi's NormStats); got "
            f"{type(stats).__name__}"
        )
    return stats


def normalizer_from_stats(
    stats: Any,
    *,
    use_quantiles: bool = True,
    dims: int | None = None,
    key: str = "actions",
    eps: float = OPENPI_EPS,
):
    """The checkpoint's action normaliser from openpi's statistics, with openpi's formulas.

    Args:
      stats: any of: a path to openpi's `norm_stats.json` (or the directory holding it,
        as `openpi.shared.normalize.load` takes); that file's dict `{"norm_stats":
        {"actions": {"q01": (D,), "q99": (D,), "mean": (D,), "std": (D,)}, ...}}` or its
        `{"actions": {...}}` / `{...}` parts; `normalize.load()`'s `{"actions":
        NormStats, ...}` or one `NormStats` (any object with those attributes); None for
        actions already in environment units. openpi itself is never imported.
      use_quantiles: quantile normalisation, as openpi's pi0.5 and pi0-FAST
        configs use (a = (x + 1) / 2 (q99 - q01 + eps) + q01); False for pi0's
        z-scores (a = x (std + eps) + mean). openpi's `DataConfig.use_quantile_norm`.
      dims: keep only the first `dims` statistics (e.g. the 7 real dims of LIBERO's 32);
        the chunk's other dims follow openpi's padding rule. None keeps all, which with
        eps > 0 accepts zero-range padded dims (q01 = q99, std = 0) as openpi does.
      key: the entry holding the action statistics.
      eps: openpi's stabiliser (1e-6, `transforms.Normalize` / `Unnormalize`), in
        environment units. 0 for checkpoints trained without it.
    Returns:
      `QuantileNormalizer`, `MeanStdNormalizer` or `IdentityNormalizer`, float32 stats.
    Raises:
      ValueError: a missing file, entry or statistic, or a `dims` out of range.
    """
    if stats is None:
        return IdentityNormalizer()
    entry = _action_stats(stats, key)
    names = ("q01", "q99") if use_quantiles else ("mean", "std")
    values = [_get(entry, n) for n in names]
    missing = [n for n, v in zip(names, values, strict=True) if v is None]
    if missing:
        have = (
            sorted(entry)
            if isinstance(entry, Mapping)
            else [n for n in _STAT_NAMES if _get(entry, n) is not None]
        )
        raise ValueError(
            f"normalisation statistics lack {missing} (have {have}); "
            f"use_quantiles={use_quantiles} needs {names}"
        )
    a, b = (np.asarray(v, np.float32) for v in values)
    if dims is not None:
        if (
            not isinstance(dims, (int, np.integer))
            or isinstance(dims, bool)
            or not 1 <= dims <= a.shape[-1]
        ):
            raise ValueError(
                f"dims must be an int in [1, {a.shape[-1]}] (the statistics' length) or None; "
                f"got {dims!r}"
            )
        a, b = a[:dims], b[:dims]
    cls = QuantileNormalizer if use_quantiles else MeanStdNormalizer
    return cls(a, b, eps=eps)


@dataclasses.dataclass(frozen=True)
class Guarded:
    """What `guard` returns: a model's velocity with its normaliser, predictor and shape.

    `guarded.sample(key, None, p0, obstacles, config)` draws one chunk (vmap for many);
    `guarded.to_robot(draw.actions)` is what the robot executes. Or hand `velocity` and
    `predictor` to `jaxsafe.sample` yourself, with `horizon` and `action_dim`.

    Attributes:
      velocity: `(x (H, D), tau (), obs) -> (H, D)`, jaxsafe's convention, model units.
      normalizer: the checkpoint's action normaliser (model units -> environment units).
      predictor: `SingleIntegrator(dt, scale, normalizer)`: model chunk -> metres.
      dims: how many leading dims the robot executes (LIBERO: 7 of 32); None: all D.
      num_steps: N Euler steps (openpi's default 10).
      horizon, action_dim: H and D of the model's chunk (pi0: 50, 32); None: taken from
        the `noise` given to `sample`.
    """

    velocity: Callable[[jax.Array, jax.Array, Any], jax.Array]
    normalizer: Any
    predictor: SingleIntegrator
    dims: int | None = None
    num_steps: int = 10
    horizon: int | None = None
    action_dim: int | None = None

    def to_robot(self, chunk: jax.Array) -> jax.Array:
        """(..., H, D) model chunk -> (..., H, dims) un-normalised: what the robot executes.

        openpi's `Unnormalize` followed by its robot's output slice (LIBERO's
        `actions[..., :7]`). Robot-specific output transforms beyond that (ALOHA's joint
        flips, `AbsoluteActions` for delta-trained checkpoints) are the caller's.
        """
        return self.normalizer.unnormalize(chunk)[..., : self.dims]

    def chunk_shape(self, noise: jax.Array | None = None) -> tuple[int, int]:
        """(H, D) from the guard's `horizon`/`action_dim` and `noise`, which must agree."""
        shape = (self.horizon, self.action_dim)
        if noise is not None:
            noise_shape = tuple(np.shape(noise))
            if len(noise_shape) != 2:
                raise ValueError(
                    f"noise must be one (H, D) chunk (vmap for a batch); got shape {noise_shape}"
                )
            for name, mine, theirs in zip(
                ("horizon", "action_dim"), shape, noise_shape, strict=True
            ):
                if mine is not None and mine != theirs:
                    raise ValueError(
                        f"noise has shape {noise_shape} but the guard's {name} is {mine} "
                        f"(horizon, action_dim = {shape})"
                    )
            return noise_shape
        if None in shape:
            raise ValueError(
                f"the chunk's shape is unknown (horizon, action_dim = {shape}): pass "
                "horizon= and action_dim= to guard (pi0: 50, 32; pi0.5-LIBERO: 10, 32) or "
                "noise= to sample"
            )
        return shape

    def sample(
        self,
        key: jax.Array | None,
        obs: Any,
        p0: jax.Array,
        obstacles: Any,
        config: Any,
        *,
        noise: jax.Array | None = None,
        **options: Any,
    ):
        """`jaxsafe.sample(self.velocity, key, obs, p0, obstacles, config, self.predictor)`
        with this guard's `num_steps`, `horizon` and `action_dim`.

        Args:
          key, obs, p0, obstacles, config, noise: as `jaxsafe.sample` (obs None for a
            field that closes over its observation; p0 (3,) metres).
          **options: any other keyword of `jaxsafe.sample` (method, solver_options,
            return_trace, ...; num_steps overrides the guard's).
        Returns:
          A `jaxsafe.Sample` whose `actions` (H, D) are in model units: pass them to
          `to_robot`.
        """
        horizon, action_dim = self.chunk_shape(noise)
        options.setdefault("num_steps", self.num_steps)
        return _sampler.sample(
            self.velocity,
            key,
            obs,
            p0,
            obstacles,
            config,
            self.predictor,
            horizon=horizon,
            action_dim=action_dim,
            noise=noise,
            **options,
        )


def guard(
    velocity_fn: Callable[..., jax.Array],
    stats: Any,
    *,
    noise_at: Literal[0, 1] = 1,
    takes_obs: bool = True,
    batched: bool = False,
    use_quantiles: bool = True,
    dims: int | None = None,
    eps: float = OPENPI_EPS,
    num_steps: int = 10,
    horizon: int | None = None,
    action_dim: int | None = None,
    carried_time: bool = False,
    dt: float = 0.05,
    scale: float = 0.2,
) -> Guarded:
    """`wrap_velocity` + `normalizer_from_stats` + a single-integrator predictor + shape.

    For an openpi model: `guard(openpi_velocity(model, observation), norm_stats,
    takes_obs=False, batched=True, use_quantiles=..., dims=7, horizon=50, action_dim=32,
    carried_time=True)` (docs/pi0.md).

    Args:
      velocity_fn, noise_at, takes_obs, batched: as `wrap_velocity`.
      stats, use_quantiles, eps: as `normalizer_from_stats`.
      dims: the robot's action dims (LIBERO: 7): statistics beyond them are dropped and
        `to_robot` returns these dims. None: all.
      num_steps: N Euler steps of `Guarded.sample`.
      horizon, action_dim: the model's chunk shape (pi0: 50, 32), used by
        `Guarded.sample`; None: taken from its `noise`.
      carried_time: evaluate the field at the times openpi's loop carries for `num_steps`
        steps (`wrap_velocity`'s carried_time_steps), so that an unguarded draw equals
        openpi's `sample_actions` bit for bit. Only with noise_at=1.
      dt, scale: `dt * scale` is metres per step per unit of the *un-normalised* action's
        translation (0.01 m for jaxsafe's scenes and for LIBERO as the paper's code
        models it). For an MJX-predicted arm use
        `jaxsafe.dynamics.mjx.MJXPredictor.from_env(env, normalizer=guarded.normalizer)`.
    """
    for name, value in (("horizon", horizon), ("action_dim", action_dim)):
        if value is not None and (
            not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1
        ):
            raise ValueError(f"{name} must be a positive int or None; got {value!r}")
    normalizer = normalizer_from_stats(stats, use_quantiles=use_quantiles, dims=dims, eps=eps)
    velocity = wrap_velocity(
        velocity_fn,
        noise_at=noise_at,
        takes_obs=takes_obs,
        batched=batched,
        carried_time_steps=num_steps if carried_time else None,
    )
    predictor = SingleIntegrator(dt=dt, scale=scale, normalizer=normalizer)
    return Guarded(velocity, normalizer, predictor, dims, num_steps, horizon, action_dim)
