"""Action normalisers: between a model's normalised action space and physical units.

Notation: x (..., d) normalised actions as a policy emits them; a (..., d) actions in the
environment's units. Statistics are per dimension, shape (d,). Dimensions beyond the
statistics' length are passed through unchanged, so (d,)-statistics of a 7-D LIBERO
policy can un-normalise a chunk padded to 32 dims as openpi pads it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _checks, _pytree

__all__ = ["QuantileNormalizer", "MeanStdNormalizer", "IdentityNormalizer"]


def _apply(x: jax.Array, scale: jax.Array, offset: jax.Array) -> jax.Array:
    """x * scale + offset on the first len(scale) dims, identity on the rest."""
    n = scale.shape[-1]
    lead = (1,) * (x.ndim - 1)  # explicit broadcasting: the library runs under strict rank rules
    head = x[..., :n] * scale.reshape(lead + (n,)) + offset.reshape(lead + (n,))
    return jnp.concatenate([head, x[..., n:]], axis=-1) if x.shape[-1] > n else head


def _check_pair(cls: str, a_name: str, a, b_name: str, b) -> None:
    if _checks.is_concrete(a) and _checks.is_concrete(b):
        a_arr = _checks.check_shape(f"{cls}.{a_name}", a, (None,))
        _checks.check_finite(f"{cls}.{a_name}", a_arr)
        _checks.check_shape(f"{cls}.{b_name}", b, (a_arr.shape[0],))
        _checks.check_finite(f"{cls}.{b_name}", b)


@dataclasses.dataclass(frozen=True)
class QuantileNormalizer:
    """openpi's quantile normalisation: a = (x + 1) / 2 * (q99 - q01) + q01.

    Attributes:
      q01, q99: (d,) per-dimension 1st and 99th percentiles in environment units, q99 > q01.
    """

    q01: jax.Array
    q99: jax.Array

    def __post_init__(self):
        object.__setattr__(self, "q01", _checks.as_float_array(self.q01))
        object.__setattr__(self, "q99", _checks.as_float_array(self.q99))
        _check_pair("QuantileNormalizer", "q01", self.q01, "q99", self.q99)
        if _checks.is_concrete(self.q01) and _checks.is_concrete(self.q99):
            # numpy, not jnp: inside a trace (a closed-over policy's normaliser built under
            # jit) jnp arithmetic on concrete arrays would give a tracer.
            gap = np.asarray(self.q99) - np.asarray(self.q01)
            _checks.check_range("QuantileNormalizer.q99 - q01", gap, low=0.0, low_inclusive=False)

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """(..., d) normalised -> environment units."""
        half_range = 0.5 * (self.q99 - self.q01)
        return _apply(x, half_range, self.q01 + half_range)

    def normalize(self, a: jax.Array) -> jax.Array:
        """(..., d) environment units -> normalised; the inverse of `unnormalize`."""
        half_range = 0.5 * (self.q99 - self.q01)
        return _apply(a, 1.0 / half_range, -(self.q01 + half_range) / half_range)

    def scale(self) -> jax.Array:
        """(d,) d(environment)/d(normalised) per dimension."""
        return 0.5 * (self.q99 - self.q01)


@dataclasses.dataclass(frozen=True)
class MeanStdNormalizer:
    """Mean/std normalisation: a = x * std + mean.

    Attributes:
      mean: (d,) in environment units. std: (d,) > 0 in environment units.
    """

    mean: jax.Array
    std: jax.Array

    def __post_init__(self):
        object.__setattr__(self, "mean", _checks.as_float_array(self.mean))
        object.__setattr__(self, "std", _checks.as_float_array(self.std))
        _check_pair("MeanStdNormalizer", "mean", self.mean, "std", self.std)
        if _checks.is_concrete(self.std):
            _checks.check_range("MeanStdNormalizer.std", self.std, low=0.0, low_inclusive=False)

    def unnormalize(self, x: jax.Array) -> jax.Array:
        return _apply(x, self.std, self.mean)

    def normalize(self, a: jax.Array) -> jax.Array:
        return _apply(a, 1.0 / self.std, -self.mean / self.std)

    def scale(self) -> jax.Array:
        return self.std


@dataclasses.dataclass(frozen=True)
class IdentityNormalizer:
    """Actions already in environment units."""

    def unnormalize(self, x: jax.Array) -> jax.Array:
        return x

    def normalize(self, a: jax.Array) -> jax.Array:
        return a


for _cls, _fields in (
    (QuantileNormalizer, ["q01", "q99"]),
    (MeanStdNormalizer, ["mean", "std"]),
    (IdentityNormalizer, []),
):
    _pytree.register(_cls, _fields)
