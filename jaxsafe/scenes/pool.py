"""Episode pools: many episodes of several scenarios on a fixed batch of vmapped worlds.

Vmapping whole episodes (a `while_loop` until every world is done) makes a batch cost its
longest episode: with long-suite episodes of 550 steps next to 130-step ones, 4x the steps
that the episodes need were simulated. A pool instead gives every scenario `slots` worlds
that run its episodes back to back: one compiled program advances every world by one
segment (a fixed number of control steps), then the worlds whose episode ended start their
next episode, so a world idles at most one segment per episode.

Notation:
  S        scenarios (envs sharing one compiled program, e.g. `jaxsafe.scenes.make`)
  W        slots (worlds) per scenario; world w of scenario i runs episodes w, w + W, ...
  carry    whatever `begin` returns; `carry[0]` is the tabletop `State`

`begin(env, ctx, episode)` and `segment(env, ctx, carry, episode)` are pure functions of
one world (the pool vmaps them over scenarios and slots; `env`'s params and model arrays
are traced, so every scenario shares one compilation; `ctx` is the scenario's slice of
the `context` pytree, e.g. its task index). `segment` returns (carry, rows): rows is a
pytree with a leading time axis whose leaf "live" (T,) bool marks the steps taken while the
episode ran; the pool keeps those rows of every episode, in order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["run", "OUTCOMES"]

# Fields of the final `State` returned per episode.
OUTCOMES = ("success", "collided", "robot_contact", "steps")


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _select(mask, new, old):
    """Per (scenario, slot) world: `new` where mask (S, W), else `old` (pytrees)."""

    def pick(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 2)), n, o)

    return jax.tree.map(pick, new, old)


def run(
    envs: Sequence[Any],
    episodes: int,
    begin: Callable[[Any, Any, jax.Array], Any],
    segment: Callable[[Any, Any, Any, jax.Array], tuple[Any, dict]],
    *,
    context: Any = None,
    slots: int = 2,
    keep_rows: bool = False,
    progress: bool = True,
    desc: str = "episodes",
) -> tuple[dict[str, np.ndarray], dict]:
    """Runs episodes 0..episodes-1 of every env in a pool (module docstring).

    Args:
      envs: S `Tabletop` scenarios built by `jaxsafe.scenes.make` (one compiled program).
      episodes: episodes per scenario.
      begin: `(env, ctx, episode ()) -> carry`, the episode's initial carry.
      segment: `(env, ctx, carry, episode ()) -> (carry, rows)`; advance one segment. A
        world whose `carry[0].done` is set must stay unchanged (`Tabletop.step` does that).
      context: a pytree with leading axis S (per scenario), or None.
      slots: worlds per scenario (S x slots worlds per call; see `trained._SLOTS_PER_TASK`
        on batch sizes that stalled XLA's CPU runtime here).
      keep_rows: collect the live rows of every episode (else rows are dropped on device).
      progress: a tqdm bar over episodes.
    Returns:
      outcomes: {field: (S, episodes)} for `OUTCOMES` of the final states.
      rows: {(scenario, episode): rows pytree of numpy arrays (live steps only)} when
        keep_rows, else {}.
    """
    from tqdm.auto import tqdm

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}")
    base = envs[0]
    arrays = _stack([e.model_arrays for e in envs])
    params = _stack([e.params for e in envs])
    n_env, n_s = len(envs), max(1, min(slots, episodes))
    limit = max(e.step_limit for e in envs)

    def env_of(arr, par):
        return dataclasses.replace(base, model_arrays=arr, params=par)

    ctx_all = jnp.zeros((n_env,)) if context is None else context

    def begin_one(arr, par, ctx, ep):
        return begin(env_of(arr, par), None if context is None else ctx, ep)

    def segment_one(arr, par, ctx, carry, ep):
        carry, rows = segment(env_of(arr, par), None if context is None else ctx, carry, ep)
        return carry, (rows if keep_rows else {"live": rows["live"]})

    def over(f, n_args):
        inner = jax.vmap(f, (None, None, None) + (0,) * n_args)
        return jax.jit(jax.vmap(inner, (0, 0, 0) + (0,) * n_args))

    begin_fn, segment_fn = over(begin_one, 1), over(segment_one, 2)
    current = np.tile(np.arange(n_s), (n_env, 1))  # (S, W) episode of each world

    def episode_ids():
        return jnp.asarray(np.minimum(current, episodes - 1), jnp.int32)

    carry = begin_fn(arrays, params, ctx_all, episode_ids())
    outcomes = {f: np.zeros((n_env, episodes), bool) for f in OUTCOMES}
    outcomes["steps"] = np.zeros((n_env, episodes), np.int32)
    rows_of: dict = {}
    bar = tqdm(total=n_env * episodes, desc=desc, unit="episode", disable=not progress)
    while np.any(current < episodes):
        active = current < episodes
        carry, rows = segment_fn(arrays, params, ctx_all, carry, episode_ids())
        state = carry[0]
        final = {f: np.asarray(getattr(state, f)) for f in OUTCOMES}
        ended = active & (np.asarray(state.done) | (final["steps"] >= limit))
        if keep_rows:
            host = jax.tree.map(np.asarray, rows)
            for i, w in zip(*np.nonzero(active), strict=True):
                live = host["live"][i, w]
                part = jax.tree.map(lambda x, i=i, w=w, live=live: x[i, w][live], host)
                rows_of.setdefault((int(i), int(current[i, w])), []).append(part)
        for i, w in zip(*np.nonzero(ended), strict=True):
            for f in OUTCOMES:
                outcomes[f][i, current[i, w]] = final[f][i, w]
            current[i, w] += n_s
            bar.update(1)
        restart = ended & (current < episodes)
        if np.any(restart):
            fresh = begin_fn(arrays, params, ctx_all, episode_ids())
            carry = _select(jnp.asarray(restart), fresh, carry)
    bar.close()
    rows = {k: jax.tree.map(lambda *xs: np.concatenate(xs), *parts) for k, parts in rows_of.items()}
    return outcomes, rows
