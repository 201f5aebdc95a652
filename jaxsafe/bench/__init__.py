"""Experiments: what runs on top of the library, its policies and its scenes.

Modules (loaded on first use):
  episodes     the one receding-horizon episode runner (draw a chunk, execute, replan)
  pool         episode pools: many episodes of several scenarios on a fixed batch of worlds
  demo         the point robot's demo (the paper's Figure 1): field, episodes, summary, plot
  train        training the tabletop policy: expert data, fitting, closed-loop rollouts
  sensitivity  gradients of outcome measures, (gamma, d_safe) sweeps, tuning, plots
  safelibero   the SafeLIBERO-MJX benchmark: five methods on the 32 tabletop scenarios

This layer may import every layer below it (core, policies, scenes); nothing below imports
it (tests/test_layers.py).
"""

import importlib
from typing import Any

_SUBMODULES = ("demo", "episodes", "pool", "safelibero", "sensitivity", "train")
__all__ = list(_SUBMODULES)


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
