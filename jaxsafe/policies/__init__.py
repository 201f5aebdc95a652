"""Velocity fields: the protocol, adapters, an analytic field, an MLP field, and the trained
tabletop flow policy shipped with its weights (`load_default`)."""

from jaxsafe.dynamics.normalize import MeanStdNormalizer, QuantileNormalizer
from jaxsafe.policies.adapters import Guarded, guard, normalizer_from_stats, wrap_velocity
from jaxsafe.policies.analytic import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.policies.mlp import init_mlp, mlp_velocity
from jaxsafe.policies.protocol import VelocityField, from_forward_time, to_forward_time
from jaxsafe.policies.trained import TrainedPolicy, load, load_default, observation, task_index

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
    "TrainedPolicy",
    "load",
    "load_default",
    "observation",
    "task_index",
    "guard",
    "Guarded",
    "wrap_velocity",
    "normalizer_from_stats",
]
