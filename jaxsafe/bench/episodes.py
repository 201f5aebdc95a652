"""The receding-horizon episode runner: draw a chunk, execute its first actions, replan.

Used by the point robot's demo (`jaxsafe.bench.demo`), the sensitivity measures
(`jaxsafe.bench.sensitivity`) and the benchmark. Pure and single-episode: vmap it over
episodes, differentiate through it.

Notation:
  R        replans (the length of `keys`); E actions executed per replan (`execute`)
  state    the episode's state (a pytree: a position, an MJX scene state, ...)
  plan     `(state, key) -> (chunk (H, d), info)`: sample a chunk at `state`; `info` is a
           pytree of per-replan diagnostics (e.g. the `Sample`'s convergence flags)
  act      `(state, actions (E, d)) -> (state, visited)`: execute the chunk's first E
           actions; `visited` a pytree with leading axis E (e.g. the positions reached)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

__all__ = ["run", "per_action"]


def run(
    state: Any,
    keys: jax.Array,
    plan: Callable[[Any, jax.Array], tuple[jax.Array, Any]],
    act: Callable[[Any, jax.Array], tuple[Any, Any]],
    execute: int,
) -> tuple[Any, Any, Any]:
    """One receding-horizon episode of R = len(keys) replans (one `lax.scan`).

    Args:
      state: the initial state. keys: (R,) PRNG keys, one per replan (the sampler's noise).
      plan, act: as in the module docstring. execute: E (static).
    Returns:
      (final state, visited with leading axes (R, E), info with leading axis R).
    """

    def replan(state, key):
        chunk, info = plan(state, key)
        state, visited = act(state, chunk[:execute])
        return state, (visited, info)

    state, (visited, info) = jax.lax.scan(replan, state, keys)
    return state, visited, info


def per_action(step: Callable[[Any, jax.Array], tuple[Any, Any]]) -> Callable:
    """An `act` from a one-action step `(state, action (d,)) -> (state, visited)`."""

    def act(state, actions):
        return jax.lax.scan(step, state, actions)

    return act
