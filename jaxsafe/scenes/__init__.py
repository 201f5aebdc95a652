"""Scenes: a registry of named scenes (the point robot and the 32 MJX tabletop scenarios).

    >>> import jaxsafe.scenes as scenes
    >>> scenes.names()[:3]
    ('point_robot', 'spatial_1_level_I', 'spatial_1_level_II')
    >>> env = scenes.make("spatial_1_level_II")    # a tabletop `Tabletop`
    >>> state = jax.jit(env.reset)(0)           # episode 0 of the 50 seeded initial states
    >>> state = jax.jit(env.step)(state, a)     # a: (7,) normalised action
    >>> scene = scenes.make("point_robot")        # the paper's Figure 1 scene

The registry maps names to `functools.partial` factories (mujoco_playground's way), so
`make` builds a scene only when asked, and `register` adds one. The tabletop is a package
(`jaxsafe.scenes.tabletop`), loaded on first use (PEP 562): the point robot and the CLI's
`demo` never import MuJoCo MJX. Importing this package changes nothing in the process;
MJX on the CPU is two orders of magnitude slower without XLA's fast-math flags, so call
`jaxsafe.configure_cpu()` before any JAX computation (docs/cpu.md).

Names kept from the earlier layout (loaded on first use): `controller`, `experts`,
`panda`, `suites` (now in `jaxsafe.scenes.tabletop`) and `pool` (now `jaxsafe.bench.pool`).
"""

import functools
import importlib
from collections.abc import Callable
from typing import Any

from jaxsafe.scenes import point_robot

__all__ = [
    "names",
    "scenarios",
    "make",
    "register",
    "point_robot",
    "State",
    "Tabletop",
    "TaskSpec",
    "tabletop",
    "controller",
    "experts",
    "panda",
    "suites",
]

# Attribute -> module, resolved on first use: the MJX tabletop, and names kept from the
# earlier layout (the episode pool moved up to the experiments layer, `jaxsafe.bench`).
_LAZY_MODULES = {
    "tabletop": "jaxsafe.scenes.tabletop",
    "controller": "jaxsafe.scenes.tabletop.controller",
    "experts": "jaxsafe.scenes.tabletop.experts",
    "panda": "jaxsafe.scenes.tabletop.panda",
    "suites": "jaxsafe.scenes.tabletop.suites",
    "pool": "jaxsafe.bench.pool",
}
_FROM_TABLETOP = ("State", "Tabletop", "TaskSpec")
_EXTRA: dict[str, Callable[..., Any]] = {}


def __getattr__(name: str) -> Any:
    if name in _LAZY_MODULES:
        return importlib.import_module(_LAZY_MODULES[name])
    if name in _FROM_TABLETOP:
        return getattr(importlib.import_module("jaxsafe.scenes.tabletop.env"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _build_tabletop(spec: Any, **kwargs: Any) -> Any:
    from jaxsafe.scenes.tabletop import env

    return env.build(spec, **kwargs)


def _tabletop_table() -> dict[str, Callable[..., Any]]:
    from jaxsafe.scenes.tabletop import suites  # pure Python: no MJX

    return {
        name: functools.partial(_build_tabletop, spec) for name, spec in suites.task_specs().items()
    }


def _registry() -> dict[str, Callable[..., Any]]:
    table = dict(_EXTRA)
    table.update(_tabletop_table())
    return table


def register(name: str, factory: Callable[..., Any]) -> None:
    """Adds a scene factory under `name` (`make(name, **kwargs)` calls `factory(**kwargs)`)."""
    if name in _registry():
        raise ValueError(f"scene {name!r} is already registered")
    _EXTRA[name] = factory


register("point_robot", point_robot.PointRobotScene)


def names() -> tuple[str, ...]:
    """Every registered scene: the point robot, the 32 tabletop scenarios, yours."""
    return tuple(_registry())


def scenarios(suite: str | None = None) -> tuple[str, ...]:
    """Names of the SafeLIBERO-style tabletop scenarios (32), optionally of one suite."""
    from jaxsafe.scenes.tabletop import suites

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
