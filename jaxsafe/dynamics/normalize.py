"""Action normalisers: between a model's normalised action space and physical units.

Notation: x (..., D) normalised actions as a policy emits them; a (..., D) actions in the
environment's units. Statistics are per dimension, shape (d,), d <= D, and `eps` () is
openpi's stabiliser (1e-6 in openpi's `transforms.Normalize` / `Unnormalize`; 0 for
checkpoints trained without it, as jaxsafe's shipped policy was). The formulas, with
r = q99 - q01 + eps and s = std + eps:

  quantiles   a = (x + 1) / 2 * r + q01        x = (a - q01) / r * 2 - 1
  mean/std    a = x * s + mean                 x = (a - mean) / s

Dimensions beyond the statistics' length follow openpi's padding rule (a d = 7 LIBERO
checkpoint un-normalises a chunk padded to D = 32): quantile normalisation passes them
through, mean/std treats them as mean 0, std 1, so they are scaled by (1 + eps) (exactly
unchanged at eps = 0). With eps > 0 zero-range statistics are valid (q01 = q99 or std = 0:
the padding dims of older openpi checkpoints), as openpi tolerates them.

Both directions are evaluated as one multiply-add per entry, x * (r / 2) + (q01 + r / 2)
and (a - q01) * (2 / r) - 1 regrouped the same way; this equals openpi's grouping to a
few float32 roundings (openpi itself evaluates it in float64 numpy), and at eps = 0 it is
bit for bit the arithmetic the shipped policy was trained with.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxsafe import _checks, _pytree

__all__ = ["QuantileNormalizer", "MeanStdNormalizer", "IdentityNormalizer"]


def _apply(
    cls: str, x: jax.Array, scale: jax.Array, offset: jax.Array, tail_scale: float = 1.0
) -> jax.Array:
    """x * scale + offset on the first len(scale) dims, x * tail_scale on the rest."""
    n = scale.shape[-1]
    if x.shape[-1] < n:
        raise ValueError(
            f"{cls}: the actions' last axis has {x.shape[-1]} dims, fewer than the "
            f"statistics' {n}; pass dims={x.shape[-1]} when building the normaliser"
        )
    lead = (1,) * (x.ndim - 1)  # explicit broadcasting: the library runs under strict rank rules
    head = x[..., :n] * scale.reshape(lead + (n,)) + offset.reshape(lead + (n,))
    if x.shape[-1] == n:
        return head
    tail = x[..., n:] if tail_scale == 1.0 else x[..., n:] * tail_scale
    return jnp.concatenate([head, tail], axis=-1)


def _check_pair(cls: str, a_name: str, a, b_name: str, b) -> None:
    if _checks.is_concrete(a) and _checks.is_concrete(b):
        a_arr = _checks.check_shape(f"{cls}.{a_name}", a, (None,))
        _checks.check_finite(f"{cls}.{a_name}", a_arr)
        _checks.check_shape(f"{cls}.{b_name}", b, (a_arr.shape[0],))
        _checks.check_finite(f"{cls}.{b_name}", b)


def _check_eps(cls: str, eps) -> float:
    if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating, np.integer)):
        raise ValueError(f"{cls}.eps must be a Python float >= 0; got {type(eps).__name__}")
    eps = float(eps)
    if not math.isfinite(eps) or eps < 0.0:
        raise ValueError(f"{cls}.eps must be a finite float >= 0; got {eps!r}")
    return eps


@dataclasses.dataclass(frozen=True)
class QuantileNormalizer:
    """openpi's quantile normalisation: a = (x + 1) / 2 * (q99 - q01 + eps) + q01.

    Attributes:
      q01, q99: (d,) per-dimension 1st and 99th percentiles in environment units, with
        q99 - q01 + eps > 0 (q99 > q01 at eps = 0; q99 = q01 allowed for eps > 0).
      eps: () openpi's stabiliser, environment units; static. 0 (default) for checkpoints
        trained without it (jaxsafe's shipped policy); `normalizer_from_stats` uses
        openpi's 1e-6.
    """

    q01: jax.Array
    q99: jax.Array
    eps: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "q01", _checks.as_float_array(self.q01))
        object.__setattr__(self, "q99", _checks.as_float_array(self.q99))
        object.__setattr__(self, "eps", _check_eps("QuantileNormalizer", self.eps))
        _check_pair("QuantileNormalizer", "q01", self.q01, "q99", self.q99)
        if _checks.is_concrete(self.q01) and _checks.is_concrete(self.q99):
            # numpy, not jnp: inside a trace (a closed-over policy's normaliser built under
            # jit) jnp arithmetic on concrete arrays would give a tracer.
            gap = np.asarray(self.q99) - np.asarray(self.q01) + self.eps
            _checks.check_range(
                "QuantileNormalizer.q99 - q01 + eps", gap, low=0.0, low_inclusive=False
            )

    def _half_range(self) -> jax.Array:
        return 0.5 * (self.q99 - self.q01 + self.eps)

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """(..., D) normalised -> (..., D) environment units (dims >= d pass through)."""
        half_range = self._half_range()
        return _apply("QuantileNormalizer", x, half_range, self.q01 + half_range)

    def normalize(self, a: jax.Array) -> jax.Array:
        """(..., D) environment units -> normalised; the inverse of `unnormalize`."""
        half_range = self._half_range()
        return _apply(
            "QuantileNormalizer", a, 1.0 / half_range, -(self.q01 + half_range) / half_range
        )

    def scale(self) -> jax.Array:
        """(d,) d(environment)/d(normalised) per dimension."""
        return self._half_range()


@dataclasses.dataclass(frozen=True)
class MeanStdNormalizer:
    """openpi's z-score normalisation: a = x * (std + eps) + mean.

    Attributes:
      mean: (d,) in environment units.
      std: (d,) in environment units, with std + eps > 0 (std = 0 allowed for eps > 0).
      eps: () openpi's stabiliser, environment units; static. 0 by default;
        `normalizer_from_stats` uses openpi's 1e-6.
    """

    mean: jax.Array
    std: jax.Array
    eps: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "mean", _checks.as_float_array(self.mean))
        object.__setattr__(self, "std", _checks.as_float_array(self.std))
        object.__setattr__(self, "eps", _check_eps("MeanStdNormalizer", self.eps))
        _check_pair("MeanStdNormalizer", "mean", self.mean, "std", self.std)
        if _checks.is_concrete(self.std):
            _checks.check_range(
                "MeanStdNormalizer.std + eps",
                np.asarray(self.std) + self.eps,
                low=0.0,
                low_inclusive=False,
            )

    def _std(self) -> jax.Array:
        return self.std + self.eps

    def unnormalize(self, x: jax.Array) -> jax.Array:
        """(..., D) normalised -> (..., D) environment units (dims >= d: x (1 + eps))."""
        std = self._std()
        return _apply("MeanStdNormalizer", x, std, self.mean, 1.0 + self.eps)

    def normalize(self, a: jax.Array) -> jax.Array:
        """(..., D) environment units -> normalised; the inverse of `unnormalize`."""
        std = self._std()
        return _apply("MeanStdNormalizer", a, 1.0 / std, -self.mean / std, 1.0 / (1.0 + self.eps))

    def scale(self) -> jax.Array:
        """(d,) d(environment)/d(normalised) per dimension."""
        return self._std()


@dataclasses.dataclass(frozen=True)
class IdentityNormalizer:
    """Actions already in environment units."""

    def unnormalize(self, x: jax.Array) -> jax.Array:
        return x

    def normalize(self, a: jax.Array) -> jax.Array:
        return a


for _cls, _fields, _meta in (
    (QuantileNormalizer, ["q01", "q99"], ["eps"]),
    (MeanStdNormalizer, ["mean", "std"], ["eps"]),
    (IdentityNormalizer, [], []),
):
    _pytree.register(_cls, _fields, _meta)
