"""Adapters: guard an external flow sampler (pi0, pi0.5, SmolVLA, your own) unchanged.

A flow-matching VLA exposes, somewhere inside its `sample_actions`, the velocity of its
action expert at a noisy chunk, usually as a closure over the observation's prefix (openpi
computes the KV cache once and closes over it):

  openpi / pi0 convention ("noise_at=1"):   v = f(x_t, t), x_t = t noise + (1 - t) actions,
                                             t from 1 (noise) to 0, x <- x + dt v, dt = -1/N
  forward convention ("noise_at=0"):        u = f(x_t, t), x_t = (1 - t) noise + t actions,
                                             t from 0 (noise) to 1, x <- x + dt u, dt = +1/N

jaxsafe needs two things from it: the velocity in jaxsafe's convention (`wrap_velocity`;
the first is jaxsafe's own, the second is mapped by t = 1 - tau, v = -u), and the
checkpoint's action normalisation (`normalizer_from_stats`), because the model's chunk is
in normalised units while barriers are in metres: the predictor un-normalises before
integrating positions. `guard` returns both plus a single-integrator predictor.

Notation: x (H, D) a chunk in the model's normalised units, D >= d (openpi pads to 32;
statistics for the first d dims, the rest pass through); tau () jaxsafe's flow time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe.dynamics.integrator import SingleIntegrator
from jaxsafe.dynamics.normalize import IdentityNormalizer, MeanStdNormalizer, QuantileNormalizer

__all__ = ["Guarded", "wrap_velocity", "normalizer_from_stats", "guard"]


def wrap_velocity(
    velocity_fn: Callable[..., jax.Array],
    *,
    noise_at: Literal[0, 1] = 1,
    takes_obs: bool = True,
    batched: bool = False,
) -> Callable[[jax.Array, jax.Array, Any], jax.Array]:
    """An external velocity function as a jaxsafe field `v(actions (H, D), tau (), obs)`.

    Args:
      velocity_fn: `f(x, t, obs)` (or `f(x, t)` with `takes_obs=False`, the observation
        closed over, as openpi's denoise step is).
      noise_at: 1 if t = 1 is pure noise (openpi's pi0/pi0.5, LeRobot's pi0): passed
        through unchanged; 0 if t = 0 is noise and t runs to 1 (rectified-flow / RTC
        codebases): mapped by t = 1 - tau and v = -u (`from_forward_time`).
      takes_obs: whether `velocity_fn` takes the observation as third argument.
      batched: `velocity_fn` expects a leading batch axis (x (B, H, D), t (B,)), as
        openpi's does: the adapter adds and removes a batch of one (vmap over jaxsafe's
        sampler then batches it for real).
    """
    if noise_at not in (0, 1):
        raise ValueError(
            f"noise_at must be 0 or 1 (where the flow time is pure noise); got {noise_at!r}"
        )

    def call(x, t, obs):
        if batched:
            x, t = x[None], jnp.reshape(t, (1,))
        out = velocity_fn(x, t, obs) if takes_obs else velocity_fn(x, t)
        return out[0] if batched else out

    if noise_at == 1:
        return call

    def velocity(actions, tau, obs):
        return -call(actions, 1.0 - tau, obs)

    return velocity


def normalizer_from_stats(
    stats: Mapping[str, Any] | None,
    *,
    use_quantiles: bool = True,
    dims: int | None = None,
    key: str = "actions",
):
    """The checkpoint's action normaliser from openpi-style statistics.

    Args:
      stats: `{"q01": (D,), "q99": (D,), "mean": (D,), "std": (D,)}` (any subset that the
        chosen mode needs), or openpi's `norm_stats.json` layout `{"norm_stats":
        {"actions": {...}}}` / `{"actions": {...}}`; None for actions already in
        environment units.
      use_quantiles: openpi's pi0.5 uses quantiles (a = (x + 1) / 2 (q99 - q01) + q01),
        pi0 mean/std (a = x std + mean).
      dims: keep only the first `dims` statistics (e.g. 7 of openpi's 32 padded dims, whose
        padding statistics are meaningless); the chunk's other dims pass through.
      key: the entry holding the action statistics.
    Returns:
      `QuantileNormalizer`, `MeanStdNormalizer` or `IdentityNormalizer`.
    """
    if stats is None:
        return IdentityNormalizer()
    if "norm_stats" in stats:
        stats = stats["norm_stats"]
    if key in stats:
        stats = stats[key]
    names = ("q01", "q99") if use_quantiles else ("mean", "std")
    missing = [n for n in names if n not in stats]
    if missing:
        raise ValueError(
            f"normalisation statistics lack {missing} (have {sorted(stats)}); "
            f"use_quantiles={use_quantiles} needs {names}"
        )
    a, b = (np.asarray(stats[n], np.float32)[:dims] for n in names)
    return QuantileNormalizer(a, b) if use_quantiles else MeanStdNormalizer(a, b)


@dataclasses.dataclass(frozen=True)
class Guarded:
    """What `guard` returns: hand `velocity` and `predictor` to `jaxsafe.sample`, then
    `normalizer.unnormalize(sample.actions)` gives the environment's actions.

    Attributes:
      velocity: the field in jaxsafe's convention, model units.
      normalizer: the checkpoint's action normaliser.
      predictor: `SingleIntegrator(dt, scale, normalizer)`: model chunk -> metres.
    """

    velocity: Callable[[jax.Array, jax.Array, Any], jax.Array]
    normalizer: Any
    predictor: SingleIntegrator


def guard(
    velocity_fn: Callable[..., jax.Array],
    stats: Mapping[str, Any] | None,
    *,
    noise_at: Literal[0, 1] = 1,
    takes_obs: bool = True,
    batched: bool = False,
    use_quantiles: bool = True,
    dims: int | None = None,
    dt: float = 0.05,
    scale: float = 0.2,
) -> Guarded:
    """`wrap_velocity` + `normalizer_from_stats` + a single-integrator predictor.

    `dt * scale` is metres per step per unit of the *un-normalised* action's translation
    (0.01 m for jaxsafe's scenes and for LIBERO as the paper's code models it). For an
    MJX-predicted arm use `jaxsafe.dynamics.mjx.MJXPredictor.from_env(env,
    normalizer=guarded.normalizer)` instead of `guarded.predictor`.
    """
    normalizer = normalizer_from_stats(stats, use_quantiles=use_quantiles, dims=dims)
    velocity = wrap_velocity(velocity_fn, noise_at=noise_at, takes_obs=takes_obs, batched=batched)
    return Guarded(
        velocity, normalizer, SingleIntegrator(dt=dt, scale=scale, normalizer=normalizer)
    )
