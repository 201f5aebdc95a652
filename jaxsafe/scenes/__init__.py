"""MJX scenes: a Panda arm and SafeLIBERO-style tabletop suites, with scripted experts.

    >>> import jaxsafe.scenes as scenes
    >>> scenes.scenarios()[:2]
    ('spatial_1_level_I', 'spatial_1_level_II')
    >>> env = scenes.make("spatial_1_level_II")
    >>> state = jax.jit(env.reset)(0)           # episode 0 of the 50 seeded initial states
    >>> state = jax.jit(env.step)(state, a)     # a: (7,) normalised action

The registry maps names to `functools.partial` factories (mujoco_playground's way), so
`make` builds a scene only when asked. Importing this package sets XLA's CPU fast-math
flags if `XLA_FLAGS` is unset and JAX has not started yet (see `jaxsafe._xla_flags`):
MJX on CPU is two orders of magnitude slower without them.
"""

from jaxsafe import _xla_flags

_xla_flags.enable_cpu_fast_math()

import functools  # noqa: E402
from collections.abc import Callable  # noqa: E402
from typing import Any  # noqa: E402

from jaxsafe.scenes import controller, panda, suites, tabletop  # noqa: E402
from jaxsafe.scenes.tabletop import State, Tabletop, TaskSpec  # noqa: E402

__all__ = [
    "scenarios",
    "make",
    "register",
    "State",
    "Tabletop",
    "TaskSpec",
    "controller",
    "panda",
    "suites",
    "tabletop",
]

_REGISTRY: dict[str, Callable[..., Any]] = {
    name: functools.partial(tabletop.build, spec) for name, spec in suites.task_specs().items()
}


def register(name: str, factory: Callable[..., Any]) -> None:
    """Adds a scene factory (e.g. the 2-D point-robot scene) under `name`."""
    if name in _REGISTRY:
        raise ValueError(f"scene {name!r} is already registered")
    _REGISTRY[name] = factory


def scenarios(suite: str | None = None) -> tuple[str, ...]:
    """Names of the SafeLIBERO-style scenarios (32), optionally of one suite."""
    names = tuple(n for n in suites.task_specs())
    if suite is not None:
        if suite not in suites.SUITES:
            raise ValueError(f"suite must be one of {suites.SUITES}; got {suite!r}")
        names = tuple(n for n in names if n.startswith(suite + "_"))
    return names


def make(name: str, **kwargs: Any) -> Any:
    """Builds the scene registered under `name` (keyword arguments go to its factory)."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; known: {', '.join(sorted(_REGISTRY))}") from None
    return factory(**kwargs)
