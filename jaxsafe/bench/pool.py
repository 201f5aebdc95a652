"""Episode pools: many episodes of several scenarios on a fixed set of worlds, sharded over
the local devices and, optionally, split over the processes of `jax.distributed`.

Vmapping whole episodes (a `while_loop` until every world is done) makes a batch cost its
longest episode: with long-suite episodes of 550 steps next to 130-step ones, 4x the steps
that the episodes need were simulated. A pool instead keeps a fixed number of worlds busy:
one compiled program advances a group of worlds by one segment (a fixed number of control
steps), then each world whose episode ended takes the next episode from a queue of all
(scenario, episode) jobs, longest step limit first, so a world idles at most one segment
per episode and the long episodes do not all finish last. Any world can run any scenario:
the scenarios' model arrays and params are gathered per world.

Reproducibility: an episode's arithmetic is a function of its (scenario, episode), of
`begin` and `segment`, of `block`, of the number of local devices D and of the backend,
and of nothing else: not of the other scenarios or episodes in the pool, `slots`, or the
number of processes. The compiled programs always take one group of `block` worlds per
device (G = D x B worlds, sharded one block per device with `jax.shard_map` over a `Mesh`
of the world axis), whatever the pool's size; a pool of W worlds runs ceil(W / G) groups
through the same executables, and a group whose worlds have all finished is not run.

Why: XLA compiles a vmapped program differently for different batch widths, and with
XLA's CPU fast-math flags (`jaxsafe.configure_cpu`, which allow reassociation) a different
compilation gives different float32 bits. When the pool vmapped all its worlds in one call,
the aware expert's spatial_4 level II episodes had joint positions ~1e-8 apart after their
first control step in a pool of 2 worlds and in one of 8 (a float-level difference, not a
structural one: the same states, the same waypoints, the same step counts), ~5e-5 apart
after 130 steps, and that flipped episodes near a threshold: episode 24 collided in a pool
of 1 world and not in one of 8, the scenario alone in both. With fixed groups an episode
is bit for bit the same alone and in a mixed pool of another size (`tests/test_pool.py`).

Device count: a D-device program is compiled with `num_partitions=D`, and XLA's CPU
pipeline then fuses the per-device code differently (the expert's segment, same shapes
per device: 1,408 fusions in the optimised HLO on 1 device, 1,390 on 4; LLVM reassociates
within each fused kernel), so trajectories on 1 and 4 devices differ by ~1e-8 from the
first step (5e-5 at most over an episode). The test episodes'
outcomes agree exactly, but an episode that passes within that margin of a threshold can
end differently: compare results across device counts with that in mind. Processes add
nothing: each runs the program of its own D local devices, so P processes of D devices
give the bits of one process of D devices.

The default `block` is 1 on the CPU (vmapping MJX gains little there, docs/scenes.md) and
`_GPU_BLOCK` on accelerators, where a block's worlds share kernels but no arithmetic
(whether a world's bits also do not depend on its lane there was not checked); results
are comparable only between runs with the same block.

Notation:
  S        scenarios (envs sharing one compiled program, e.g. `jaxsafe.scenes.make`)
  D        local devices of the mesh; B `block`, worlds per device per call; G = D x B
  W        worlds: `slots` x S (or fewer when there are fewer jobs), rounded up to G
  carry    whatever `begin` returns; `carry[0]` is the tabletop `State`

`begin(env, ctx, episode)` and `segment(env, ctx, carry, episode)` are pure functions of
one world (the pool vmaps them over a block; `env`'s params and model arrays are traced,
so every scenario shares one compilation; `ctx` is the scenario's slice of the `context`
pytree, e.g. its task index). `segment` returns (carry, rows): rows is a pytree with a
leading time axis whose leaf "live" (T,) bool marks the steps taken while the episode ran;
the pool keeps those rows of every episode, in order.

Several hosts: call `init_distributed` (a thin `jax.distributed.initialize`) in every
process first, then `run(..., distributed=True)` in every process with the same arguments:
process p runs jobs p, p + P, p + 2P, ... of the queue on its own devices, and the
outcomes (and rows) are gathered so that every process returns the whole table; process 0
is the one that should write it (`is_writer`).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import pickle
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jaxsafe._xla_flags import mjx_compiler_options

__all__ = ["run", "OUTCOMES", "default_block", "init_distributed", "is_writer"]

# Fields of the final `State` returned per episode.
OUTCOMES = ("success", "collided", "robot_contact", "steps")
_AXIS = "worlds"
_GPU_BLOCK = 256  # worlds per accelerator per call by default
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()  # compiled groups, LRU
_MAX_PROGRAMS = 8


def default_block(devices: Sequence[jax.Device] | None = None) -> int:
    """Worlds per device per compiled call: 1 on the CPU, `_GPU_BLOCK` elsewhere."""
    devices = devices or jax.local_devices()
    return 1 if devices[0].platform == "cpu" else _GPU_BLOCK


def init_distributed(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    **kwargs,
) -> None:
    """`jax.distributed.initialize` (arguments as there; None lets JAX detect a cluster),
    unless this process is already initialised. Call it before any other JAX work."""
    if jax.distributed.is_initialized():
        return
    jax.distributed.initialize(coordinator_address, num_processes, process_id, **kwargs)


def is_writer() -> bool:
    """True in the process that should write a distributed pool's results (process 0)."""
    return jax.process_index() == 0


def _host_stack(trees):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)


def _programs(base, begin, segment, has_context, keep_rows, devices, block):
    """(begin_fn, segment_fn, select_fn, sharding) over one group of G worlds, cached
    across calls so that pools of any composition share the executables."""
    # Envs that name the static parts their functions read (`program_key`) share the
    # programs across pools: a method's pools per suite or per cell trace and compile once.
    env_key = getattr(base, "program_key", None) or id(base)
    key = (env_key, begin, segment, has_context, keep_rows, tuple(devices), block)
    if key in _PROGRAMS:
        _PROGRAMS.move_to_end(key)
        return _PROGRAMS[key][1:]
    mesh = Mesh(np.asarray(devices), (_AXIS,))
    sharding = NamedSharding(mesh, P(_AXIS))

    def env_of(arr, par):
        return dataclasses.replace(base, model_arrays=arr, params=par)

    def begin_one(arr, par, ctx, ep):
        return begin(env_of(arr, par), ctx if has_context else None, ep)

    def segment_one(arr, par, ctx, carry, ep):
        carry, rows = segment(env_of(arr, par), ctx if has_context else None, carry, ep)
        return carry, (rows if keep_rows else {"live": rows["live"]})

    def per_device(f):
        # shard_map: each device runs f vmapped over its own B worlds, the same program
        # whatever the device count (no partitioner rewriting of MJX's gathers). No
        # varying-axes check: the worlds never communicate, and MJX's solver has lax.cond
        # branches whose outputs the check would need annotated.
        local = jax.shard_map(
            jax.vmap(f), mesh=mesh, in_specs=P(_AXIS), out_specs=P(_AXIS), check_vma=False
        )
        # MJX on the CPU: XLA's classic emitters for this program (mjx_compiler_options).
        options = mjx_compiler_options(devices[0].platform) or None
        return jax.jit(
            local, in_shardings=sharding, out_shardings=sharding, compiler_options=options
        )

    programs = (per_device(begin_one), per_device(segment_one), per_device(_select_one))
    _PROGRAMS[key] = (base, *programs, sharding)
    while len(_PROGRAMS) > _MAX_PROGRAMS:
        _PROGRAMS.popitem(last=False)
    return (*programs, sharding)


def _select_one(mask, new, old):
    """One world: `new` if mask () else `old` (a restarted world's fresh carry)."""
    return jax.tree.map(lambda n, o: jnp.where(mask, n, o), new, old)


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
    block: int | None = None,
    devices: Sequence[jax.Device] | None = None,
    distributed: bool = False,
    timing: dict | None = None,
) -> tuple[dict[str, np.ndarray], dict]:
    """Runs episodes 0..episodes-1 of every env in a pool (module docstring).

    Args:
      envs: S `Tabletop` scenarios built by `jaxsafe.scenes.make` (one compiled program).
      episodes: episodes per scenario.
      begin: `(env, ctx, episode ()) -> carry`, the episode's initial carry.
      segment: `(env, ctx, carry, episode ()) -> (carry, rows)`; advance one segment. A
        world whose `carry[0].done` is set must stay unchanged (`Tabletop.step` does that).
      context: a pytree with leading axis S (per scenario), or None.
      slots: worlds per scenario (S x slots worlds in all, rounded up to a whole number of
        groups; any world runs any scenario). Outcomes do not depend on it.
      keep_rows: collect the live rows of every episode (else rows are dropped on device).
      progress: a tqdm bar over episodes (process 0's share when distributed).
      block: B, worlds per device in one compiled call (default `default_block`); with
        the device count, the only pool settings an episode's arithmetic depends on
        (module docstring).
      devices: the local devices to shard the worlds over (default: all local devices).
      distributed: split the job queue over the processes of `jax.distributed` (every
        process calls `run` alike) and gather the results in every process.
      timing: a dict to fill with this process's wall times (seconds): "begin" (the first
        `begin` of every group, its compilation included), "first_round" (the first
        segment of every group, the segment's compilation included), "rounds" (segment
        rounds after the first) and "round_seconds" (their total), "groups" (G-world
        groups in the pool) and "block". The compile time is about first_round minus one later
        round's mean.
    Returns:
      outcomes: {field: (S, episodes)} for `OUTCOMES` of the final states.
      rows: {(scenario, episode): rows pytree of numpy arrays (live steps only)} when
        keep_rows, else {}.
    """
    from tqdm.auto import tqdm

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1; got {episodes}")
    devices = list(devices or jax.local_devices())
    block = default_block(devices) if block is None else block
    if block < 1:
        raise ValueError(f"block must be >= 1; got {block}")
    base = envs[0]
    n_env = len(envs)
    arrays = _host_stack([e.model_arrays for e in envs])
    params = _host_stack([e.params for e in envs])
    ctx_all = np.zeros((n_env,)) if context is None else jax.tree.map(np.asarray, context)
    limits = [e.step_limit for e in envs]
    limit = max(limits)
    # The job queue: every (scenario, episode), longest step limit first (stable).
    queue = sorted(
        ((i, e) for i in range(n_env) for e in range(episodes)), key=lambda j: -limits[j[0]]
    )
    n_proc, rank = (jax.process_count(), jax.process_index()) if distributed else (1, 0)
    jobs = queue[rank::n_proc]
    begin_fn, segment_fn, select_fn, sharding = _programs(
        base, begin, segment, context is not None, keep_rows, devices, block
    )
    g_size = len(devices) * block
    n_groups = max(1, math.ceil(min(slots * n_env, len(jobs)) / g_size))
    n_w = n_groups * g_size
    job_of = np.arange(n_w)  # (W,) index into jobs of each world's episode (>= len: none)
    next_job = n_w

    def group_inputs(g):
        j = np.minimum(job_of[g * g_size : (g + 1) * g_size], max(len(jobs), 1) - 1)
        pick = [jobs[k] if jobs else queue[0] for k in j]
        scen = np.asarray([s for s, _ in pick])
        eps = np.asarray([e for _, e in pick], np.int32)
        take = lambda x: x[scen]  # noqa: E731
        host = (
            jax.tree.map(take, arrays),
            jax.tree.map(take, params),
            jax.tree.map(take, ctx_all),
            eps,
        )
        return jax.device_put(host, sharding)

    outcomes = {f: np.zeros((n_env, episodes), bool) for f in OUTCOMES}
    outcomes["steps"] = np.zeros((n_env, episodes), np.int32)
    mine = np.zeros((n_env, episodes), bool)
    for i, e in jobs:
        mine[i, e] = True
    rows_of: dict = {}
    clock = time.perf_counter()
    inputs = [group_inputs(g) for g in range(n_groups)]
    carry = jax.block_until_ready([begin_fn(*inputs[g]) for g in range(n_groups)])
    times = {"begin": time.perf_counter() - clock, "first_round": 0.0, "rounds": 0}
    times.update(round_seconds=0.0, groups=n_groups, block=block)
    bar = tqdm(total=len(jobs), desc=desc, unit="episode", disable=not progress or rank != 0)
    while jobs and np.any(job_of < len(jobs)):
        clock = time.perf_counter()
        busy = [
            g for g in range(n_groups) if np.any(job_of[g * g_size : (g + 1) * g_size] < len(jobs))
        ]
        rows = {}
        for g in busy:  # dispatch every group first, then read back
            carry[g], rows[g] = segment_fn(*inputs[g][:3], carry[g], inputs[g][3])
        for g in busy:
            worlds = np.arange(g * g_size, (g + 1) * g_size)
            active = job_of[worlds] < len(jobs)
            state = carry[g][0]
            final = {f: np.asarray(getattr(state, f)) for f in OUTCOMES}
            ended = active & (np.asarray(state.done) | (final["steps"] >= limit))
            if keep_rows:
                host = jax.tree.map(np.asarray, rows[g])
                for k in np.nonzero(active)[0]:
                    live = host["live"][k]
                    part = jax.tree.map(lambda x, k=k, live=live: x[k][live], host)
                    rows_of.setdefault(jobs[job_of[worlds[k]]], []).append(part)
            for k in np.nonzero(ended)[0]:
                i, e = jobs[job_of[worlds[k]]]
                for f in OUTCOMES:
                    outcomes[f][i, e] = final[f][k]
                job_of[worlds[k]] = next_job  # the next job, or none: this world is finished
                next_job += 1
                bar.update(1)
            restart = ended & (job_of[worlds] < len(jobs))
            if np.any(restart):
                inputs[g] = group_inputs(g)
                fresh = begin_fn(*inputs[g])
                carry[g] = select_fn(jax.device_put(restart, sharding), fresh, carry[g])
        took = time.perf_counter() - clock
        bar.set_postfix(round_s=f"{took:.1f}", busy_groups=len(busy), refresh=True)
        if times["first_round"] == 0.0:
            times["first_round"] = took
        else:
            times["rounds"] += 1
            times["round_seconds"] += took
    bar.close()
    if timing is not None:
        timing.update(times)
    rows = {k: jax.tree.map(lambda *xs: np.concatenate(xs), *parts) for k, parts in rows_of.items()}
    if n_proc > 1:
        outcomes, rows = _gather(outcomes, rows, mine, keep_rows)
    return outcomes, rows


def _gather(outcomes: dict, rows: dict, mine: np.ndarray, keep_rows: bool) -> tuple[dict, dict]:
    """Every process's share of the table, in every process (each cell has one owner)."""
    from jax.experimental import multihost_utils as mh

    owners = np.asarray(mh.process_allgather(mine))  # (P, S, E)
    if not np.all(owners.sum(0) == 1):
        raise RuntimeError("distributed pool: a (scenario, episode) ran in no or two processes")
    owner = np.argmax(owners, axis=0)[None]
    full = {}
    for f, x in outcomes.items():
        every = np.asarray(mh.process_allgather(x))
        full[f] = np.take_along_axis(every, owner, axis=0)[0].astype(x.dtype)
    if not keep_rows:  # the same in every process, so all or none take part below
        return full, {}
    blob = np.frombuffer(pickle.dumps(rows), np.uint8)
    sizes = np.asarray(mh.process_allgather(np.asarray([blob.size], np.int64)))[:, 0]
    padded = np.zeros(int(sizes.max()), np.uint8)
    padded[: blob.size] = blob
    every = np.asarray(mh.process_allgather(padded))
    gathered: dict = {}
    for p, size in enumerate(sizes):
        gathered.update(pickle.loads(every[p, :size].tobytes()))
    return full, gathered
