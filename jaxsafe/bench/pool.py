"""Episode pools: many episodes of several scenarios on a fixed batch of vmapped worlds.

Vmapping whole episodes (a `while_loop` until every world is done) makes a batch cost its
longest episode: with long-suite episodes of 550 steps next to 130-step ones, 4x the steps
that the episodes need were simulated. A pool instead keeps a fixed number of worlds busy:
one compiled program advances every world by one segment (a fixed number of control
steps), then each world whose episode ended takes the next episode from a queue of all
(scenario, episode) jobs, longest step limit first, so a world idles at most one segment
per episode and the long episodes do not all finish last. Any world can run any scenario:
the scenarios' model arrays and params are gathered per world.

Notation:
  S        scenarios (envs sharing one compiled program, e.g. `jaxsafe.scenes.make`)
  W        worlds, `slots` x S (or fewer when there are fewer jobs)
  carry    whatever `begin` returns; `carry[0]` is the tabletop `State`

`begin(env, ctx, episode)` and `segment(env, ctx, carry, episode)` are pure functions of
one world (the pool vmaps them over worlds; `env`'s params and model arrays are traced, so
every scenario shares one compilation; `ctx` is the scenario's slice of the `context`
pytree, e.g. its task index). `segment` returns (carry, rows): rows is a pytree with a
leading time axis whose leaf "live" (T,) bool marks the steps taken while the episode ran;
the pool keeps those rows of every episode, in order.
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
    """Per world: `new` where mask (W,), else `old` (pytrees with leading axis W)."""

    def pick(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)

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
      slots: worlds per scenario (S x slots worlds per call, any world runs any scenario;
        see `jaxsafe.bench.train._SLOTS_PER_TASK` on batch sizes that stalled XLA's CPU
        runtime here).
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
    n_env = len(envs)
    ctx_all = jnp.zeros((n_env,)) if context is None else context
    limits = [e.step_limit for e in envs]
    limit = max(limits)
    # The job queue: every (scenario, episode), longest step limit first (stable).
    jobs = sorted(
        ((i, e) for i in range(n_env) for e in range(episodes)), key=lambda j: -limits[j[0]]
    )
    n_w = max(1, min(slots * n_env, len(jobs)))

    def env_of(arr, par):
        return dataclasses.replace(base, model_arrays=arr, params=par)

    def begin_one(arr, par, ctx, ep):
        return begin(env_of(arr, par), None if context is None else ctx, ep)

    def segment_one(arr, par, ctx, carry, ep):
        carry, rows = segment(env_of(arr, par), None if context is None else ctx, carry, ep)
        return carry, (rows if keep_rows else {"live": rows["live"]})

    begin_fn = jax.jit(jax.vmap(begin_one))
    segment_fn = jax.jit(jax.vmap(segment_one))
    job_of = np.arange(n_w)  # (W,) index into jobs of each world's episode
    next_job = n_w

    def world_inputs():
        j = np.minimum(job_of, len(jobs) - 1)
        scen = jnp.asarray([jobs[k][0] for k in j], jnp.int32)
        eps = jnp.asarray([jobs[k][1] for k in j], jnp.int32)
        take = lambda x: x[scen]  # noqa: E731
        return (
            jax.tree.map(take, arrays),
            jax.tree.map(take, params),
            jax.tree.map(take, ctx_all),
            eps,
        )

    inputs = world_inputs()
    carry = begin_fn(*inputs)
    outcomes = {f: np.zeros((n_env, episodes), bool) for f in OUTCOMES}
    outcomes["steps"] = np.zeros((n_env, episodes), np.int32)
    rows_of: dict = {}
    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress)
    while np.any(job_of < len(jobs)):
        active = job_of < len(jobs)
        carry, rows = segment_fn(*inputs[:3], carry, inputs[3])
        state = carry[0]
        final = {f: np.asarray(getattr(state, f)) for f in OUTCOMES}
        ended = active & (np.asarray(state.done) | (final["steps"] >= limit))
        if keep_rows:
            host = jax.tree.map(np.asarray, rows)
            for w in np.nonzero(active)[0]:
                live = host["live"][w]
                part = jax.tree.map(lambda x, w=w, live=live: x[w][live], host)
                rows_of.setdefault(jobs[job_of[w]], []).append(part)
        for w in np.nonzero(ended)[0]:
            i, e = jobs[job_of[w]]
            for f in OUTCOMES:
                outcomes[f][i, e] = final[f][w]
            job_of[w] = next_job  # the next job, or past the end: this world is finished
            next_job += 1
            bar.update(1)
        restart = ended & (job_of < len(jobs))
        if np.any(restart):
            inputs = world_inputs()
            carry = _select(jnp.asarray(restart), begin_fn(*inputs), carry)
    bar.close()
    rows = {k: jax.tree.map(lambda *xs: np.concatenate(xs), *parts) for k, parts in rows_of.items()}
    return outcomes, rows
