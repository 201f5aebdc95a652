"""SafeLIBERO-style tabletop scenes in MJX: a Panda arm, primitives, one obstacle.

    >>> import jaxsafe.scenes as scenes
    >>> env = scenes.make("spatial_1_level_II")   # a `Tabletop`
    >>> state = jax.jit(env.reset)(0)
    >>> state = jax.jit(env.step)(state, a)       # a: (7,) normalised action

Modules:
  mjcf         items, fixtures, goals, `TaskSpec` and the shared scene XML
  layout       the scenario's `Params`; fixture, object and obstacle placement per episode
  suites       the 4 suites x 4 tasks x 2 safety levels (`task_specs`)
  panda        the Panda's MJCF, joint limits, capsules and home posture
  controller   the end-effector controller (7-D normalised actions to joint targets)
  env          the environment: reset, step, grasping, outcomes, and the MJX predictor of
               its arm (`Tabletop.predictor`, `PandaArm`)
  experts      scripted experts (obstacle-aware and -unaware)
  observation  the observation a tabletop policy reads (`observation`, `TASKS`)

The environment's names are available here too (`tabletop.State`, `tabletop.goal_xy`, ...),
as they were when the tabletop was one module. Everything loads on first use (PEP 562), so
the suites' names (`jaxsafe.scenes.scenarios()`) need no MuJoCo MJX.
"""

import importlib
from typing import Any

_SUBMODULES = (
    "controller",
    "env",
    "experts",
    "layout",
    "mjcf",
    "observation",
    "panda",
    "suites",
)

# The environment's main names (env.py's `__all__` starts with them).
ENV_NAMES = (
    "Item",
    "Fixture",
    "Goal",
    "TaskSpec",
    "State",
    "Tabletop",
    "PandaArm",
    "build",
    "COLLISION_THRESHOLD",
    "GRASP_RADIUS",
    "ITEMS",
    "FIXTURES",
)

__all__ = [*_SUBMODULES, *ENV_NAMES]


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    # Every other name of the one-module tabletop (e.g. N_OBJ, goal_xy), as before the split
    # into env, layout and mjcf.
    for part in ("env", "layout", "mjcf"):
        module = importlib.import_module(f"{__name__}.{part}")
        if hasattr(module, name):
            return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
