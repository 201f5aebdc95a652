"""A plain-JAX MLP velocity field over action chunks.

Input: the flattened noisy chunk (H * d), the flow time, and a flat observation vector
(obs_dim,); output: the velocity (H, d). Parameters are a list of (W, b) pairs, a pytree.
Used as a realistic-cost stand-in for a policy network in benchmarks (random weights),
and as the architecture of trained policies.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["init_mlp", "mlp_velocity"]


def init_mlp(
    key: jax.Array, horizon: int, action_dim: int, obs_dim: int, width: int = 512, depth: int = 4
) -> list[tuple[jax.Array, jax.Array]]:
    """He-initialised weights for `depth` hidden layers of `width` units."""
    sizes = [horizon * action_dim + 1 + obs_dim] + [width] * depth + [horizon * action_dim]
    keys = jax.random.split(key, len(sizes) - 1)
    params = []
    for k, n_in, n_out in zip(keys, sizes[:-1], sizes[1:], strict=True):
        w = jax.random.normal(k, (n_in, n_out)) * jnp.sqrt(2.0 / n_in)
        params.append((w, jnp.zeros((n_out,))))
    return params


def mlp_velocity(params, x: jax.Array, tau: jax.Array, obs: jax.Array) -> jax.Array:
    """Velocity (H, d) for the chunk x (H, d), flow time tau () and obs (obs_dim,)."""
    h = jnp.concatenate([x.reshape(-1), jnp.reshape(tau, (1,)).astype(x.dtype), obs])
    for w, b in params[:-1]:
        h = jax.nn.gelu(h @ w + b)
    w, b = params[-1]
    return (h @ w + b).reshape(x.shape)
