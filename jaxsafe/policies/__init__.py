"""Velocity fields: the protocol, adapters, an analytic field and an MLP field."""

from jaxsafe.dynamics.normalize import MeanStdNormalizer, QuantileNormalizer
from jaxsafe.policies.analytic import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.policies.mlp import init_mlp, mlp_velocity
from jaxsafe.policies.protocol import VelocityField, from_forward_time, to_forward_time

__all__ = [
    "VelocityField",
    "from_forward_time",
    "to_forward_time",
    "GaussianMixture",
    "gaussian_mixture_velocity",
    "init_mlp",
    "mlp_velocity",
    "QuantileNormalizer",
    "MeanStdNormalizer",
]
