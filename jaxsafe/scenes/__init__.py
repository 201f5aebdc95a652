"""MJX scenes: a Panda arm and SafeLIBERO-style tabletop suites, with scripted experts.

    >>> import jaxsafe.scenes as scenes
    >>> scenes.scenarios()[:2]
    ('spatial_1_level_I', 'spatial_1_level_II')
    >>> env = scenes.make("spatial_1_level_II")
    >>> state = jax.jit(env.reset)(0)           # episode 0 of the 50 seeded initial states
    >>> state = jax.jit(env.step)(state, a)     # a: (7,) normalised action

The registry maps names to `functools.partial` factories (mujoco_playground's way), so
`make` builds a scene only when asked. Importing this package changes nothing in the
process; MJX on the CPU is two orders of magnitude slower without XLA's fast-math flags,
so call `jaxsafe.configure_cpu()` before any JAX computation (docs/cpu.md).
"""

import functools
import importlib
from collections.abc import Callable
from typing import Any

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

# The MJX modules load on first use (PEP 562), so the point-robot scene and the CLI's
# `demo` never import MuJoCo MJX (and its optional-backend warnings).
_SUBMODULES = ("controller", "experts", "panda", "suites", "tabletop")
_FROM_TABLETOP = ("State", "Tabletop", "TaskSpec")
_EXTRA: dict[str, Callable[..., Any]] = {}


def __getattr__(name: str) -> Any:
    if name in _SUBMODULES:
        return importlib.import_module(f"{__name__}.{name}")
    if name in _FROM_TABLETOP:
        return getattr(importlib.import_module(f"{__name__}.tabletop"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _registry() -> dict[str, Callable[..., Any]]:
    from jaxsafe.scenes import suites, tabletop

    table = {
        name: functools.partial(tabletop.build, spec) for name, spec in suites.task_specs().items()
    }
    table.update(_EXTRA)
    return table


def register(name: str, factory: Callable[..., Any]) -> None:
    """Adds a scene factory (e.g. the 2-D point-robot scene) under `name`."""
    if name in _EXTRA or name in _registry():
        raise ValueError(f"scene {name!r} is already registered")
    _EXTRA[name] = factory


def scenarios(suite: str | None = None) -> tuple[str, ...]:
    """Names of the SafeLIBERO-style scenarios (32), optionally of one suite."""
    from jaxsafe.scenes import suites

    names = tuple(n for n in suites.task_specs())
    if suite is not None:
        if suite not in suites.SUITES:
            raise ValueError(f"suite must be one of {suites.SUITES}; got {suite!r}")
        names = tuple(n for n in names if n.startswith(suite + "_"))
    return names


def make(name: str, **kwargs: Any) -> Any:
    """Builds the scene registered under `name` (keyword arguments go to its factory)."""
    table = _registry()
    try:
        factory = table[name]
    except KeyError:
        raise ValueError(f"unknown scene {name!r}; known: {', '.join(sorted(table))}") from None
    return factory(**kwargs)
