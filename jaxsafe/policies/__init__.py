"""Velocity fields: the protocol, adapters, an analytic field, an MLP field, and the trained
tabletop flow policy shipped with its weights (`load_default`). Nothing here knows a scene:
the observation the tabletop policy reads is the scene's
(`jaxsafe.scenes.tabletop.observation`); `observation` and `task_index` still resolve here,
loaded on first use (PEP 562)."""

import importlib
from typing import Any

from jaxsafe.dynamics.normalize import MeanStdNormalizer, QuantileNormalizer
from jaxsafe.policies.adapters import (
    Guarded,
    guard,
    normalizer_from_stats,
    openpi_velocity,
    wrap_velocity,
)
from jaxsafe.policies.analytic import GaussianMixture, gaussian_mixture_velocity
from jaxsafe.policies.mlp import init_mlp, mlp_velocity
from jaxsafe.policies.protocol import VelocityField, from_forward_time, to_forward_time
from jaxsafe.policies.trained import TrainedPolicy, load, load_default

# Moved to the scenes layer; resolved on first use so that importing policies loads no scene.
_FROM_SCENES = {"observation", "task_index"}


def __getattr__(name: str) -> Any:
    if name in _FROM_SCENES:
        return getattr(importlib.import_module("jaxsafe.scenes.tabletop.observation"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
    "openpi_velocity",
]
