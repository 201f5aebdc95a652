"""The velocity-field protocol and time-convention adapters.

Notation: x (H, d) a noisy action chunk; tau () flow time; obs any pytree (the policy's
conditioning: images, language, state). jaxsafe follows openpi's pi0/pi0.5 convention:

  x_tau = tau * noise + (1 - tau) * actions,  tau from 1 (noise) to 0 (actions),
  v(x, tau, obs) ~ E[noise - actions | x_tau = x],  Euler step x <- x + dtau * v, dtau = -1/N.

Real-time-chunking and many diffusion-policy codebases run the other way,
x_t = (1 - t) * noise + t * actions with t from 0 to 1 and u = actions - noise; the two
are related by t = 1 - tau and v = -u, which `from_forward_time` applies.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import jax

__all__ = ["VelocityField", "from_forward_time", "to_forward_time"]


class VelocityField(Protocol):
    """`(actions (H, d), tau (), obs) -> velocity (H, d)`, pi0 time convention."""

    def __call__(self, actions: jax.Array, tau: jax.Array, obs: Any) -> jax.Array: ...


def from_forward_time(
    velocity_fn: Callable[[jax.Array, jax.Array, Any], jax.Array],
) -> VelocityField:
    """Adapts a field with time running 0 (noise) -> 1 (actions) to jaxsafe's convention.

    Args:
      velocity_fn: `u(x, t, obs)` with x_t = (1 - t) noise + t actions, u = d x_t / dt.
    Returns:
      `v(x, tau, obs) = -u(x, 1 - tau, obs)`, so that Euler steps with dtau = -1/N from
      tau = 1 visit exactly the points that steps dt = +1/N from t = 0 would.
    """

    def velocity(actions, tau, obs):
        return -velocity_fn(actions, 1.0 - tau, obs)

    return velocity


def to_forward_time(velocity_fn: VelocityField) -> Callable[[jax.Array, jax.Array, Any], jax.Array]:
    """The inverse of `from_forward_time`: a jaxsafe field in the 0 -> 1 convention."""

    def velocity(actions, t, obs):
        return -velocity_fn(actions, 1.0 - t, obs)

    return velocity
