"""The paper's single-integrator predictor (eq. 7), an `AffinePredictor`.

Notation: actions (H, d), of which the first three dims are end-effector translational
velocity commands (in the normaliser's input units); p0 (3,) the current end-effector
position, metres; the result (H+1, 3) positions p_0..p_H, metres.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxsafe import _checks, _pytree
from jaxsafe.dynamics.normalize import IdentityNormalizer

__all__ = ["SingleIntegrator"]


@dataclasses.dataclass(frozen=True)
class SingleIntegrator:
    """p_i = p0 + dt * scale * sum_{k<=i} a_k[:3]  (paper eq. 7), with p_0 = p0.

    Attributes:
      dt: () control period, seconds, > 0 (20 Hz by default).
      scale: () metres per second per unit of (un-normalised) action, > 0. The default
        dt * scale = 0.01 m per unit per step is what the paper's released code uses in
        pi0.5's normalised LIBERO action space.
      normalizer: maps the chunk to environment units first (for example a
        `QuantileNormalizer` with the checkpoint's statistics); identity by default.

    Callable `(actions (H, d), p0 (3,)) -> (H+1, 3)`. A pytree: dt, scale and the
    normaliser's statistics are array leaves.
    """

    dt: jax.Array = 0.05
    scale: jax.Array = 0.2
    normalizer: Any = IdentityNormalizer()

    def __post_init__(self):
        for name in ("dt", "scale"):
            value = _checks.as_float_array(getattr(self, name))
            object.__setattr__(self, name, value)
            if _checks.is_concrete(value):
                _checks.check_shape(f"SingleIntegrator.{name}", value, ())
                _checks.check_range(f"SingleIntegrator.{name}", value, low=0.0, low_inclusive=False)

    @property
    def step_length(self) -> jax.Array:
        """Metres travelled per step per unit of action."""
        return self.dt * self.scale

    def step_gains(self, actions: jax.Array) -> jax.Array:
        """(3,) metres per unit of a_j[:3] per step on each axis: dt * scale times the
        normaliser's per-axis slope (`jaxsafe.dynamics.AffinePredictor`)."""
        ones = jnp.ones_like(actions[:1])
        _, slope = jax.jvp(self.normalizer.unnormalize, (actions[:1],), (ones,))
        return self.step_length * slope[0, :3]

    def __call__(self, actions: jax.Array, p0: jax.Array) -> jax.Array:
        velocity = self.normalizer.unnormalize(actions)[..., :3]
        steps = self.step_length * velocity
        zero = jnp.zeros_like(steps[:1])
        return p0[None, :] + jnp.cumsum(jnp.concatenate([zero, steps], axis=0), axis=0)


_pytree.register(SingleIntegrator, ["dt", "scale", "normalizer"])
