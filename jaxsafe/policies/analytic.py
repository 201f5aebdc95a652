"""A velocity field known in closed form: the exact flow for a Gaussian-mixture target.

With target actions a ~ sum_m w_m N(mu_m, sigma_m^2 I) over chunks (mu_m: (H, d)) and
x_tau = tau * eps + (1 - tau) * a, eps ~ N(0, I), given mode m the pair (x_tau, eps - a)
is jointly Gaussian:

  x_tau | m ~ N((1 - tau) mu_m, s_m^2 I),  s_m^2 = (1 - tau)^2 sigma_m^2 + tau^2,
  E[eps - a | x, m] = -mu_m + (tau - (1 - tau) sigma_m^2) / s_m^2 * (x - (1 - tau) mu_m),

and the exact flow-matching velocity is the posterior average over modes,
v(x, tau) = sum_m pi_m(x) E[eps - a | x, m], pi_m ∝ w_m N(x; (1 - tau) mu_m, s_m^2 I).
Integrating it exactly from tau = 1 maps N(0, I) onto the mixture, so it stands in for a
trained policy in tests and demos: what a sampler does to it can be checked against the
known distribution.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["GaussianMixture", "gaussian_mixture_velocity"]


@dataclasses.dataclass(frozen=True)
class GaussianMixture:
    """A mixture of isotropic Gaussians over action chunks.

    Attributes:
      means: (M, H, d) mode means, in the policy's action units.
      stds: (M,) per-mode standard deviations, > 0.
      log_weights: (M,) unnormalised log mixture weights.
    """

    means: jax.Array
    stds: jax.Array
    log_weights: jax.Array


jax.tree_util.register_dataclass(
    GaussianMixture, data_fields=["means", "stds", "log_weights"], meta_fields=[]
)


def gaussian_mixture_velocity(x: jax.Array, tau: jax.Array, mixture: GaussianMixture) -> jax.Array:
    """Exact velocity (H, d) at the noisy chunk x (H, d) and flow time tau () (see module doc)."""
    mu = mixture.means
    sigma2 = mixture.stds**2
    s2 = (1.0 - tau) ** 2 * sigma2 + tau**2  # (M,)
    resid = x[None] - (1.0 - tau) * mu  # (M, H, d)
    dim = x.size
    log_post = (
        mixture.log_weights - 0.5 * jnp.sum(resid**2, axis=(1, 2)) / s2 - 0.5 * dim * jnp.log(s2)
    )
    post = jax.nn.softmax(log_post)
    gain = (tau - (1.0 - tau) * sigma2) / s2
    conditional = -mu + gain[:, None, None] * resid
    return jnp.tensordot(post, conditional, axes=1)
