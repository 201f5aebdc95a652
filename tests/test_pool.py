"""The episode pool.

On a counter environment (no MJX): every episode runs once, to its own length, its rows
come back whole and in order, and its outcome lands in its (scenario, episode) cell
whatever the slot count and block; four (forced host) devices, and two processes under
`jax.distributed`, give the table of one device, rows included.

On the MJX tabletop, that an episode gives the same floats whatever shares its pool is
tested on the benchmark's own program (tests/test_safelibero.py, which compiles it once
for its smoke run). Across device counts MJX trajectories are not bit for bit (XLA
optimises the partitioned program differently; `jaxsafe.bench.pool`'s docstring), so the
device tests use the counter environment, whose table is exact."""

import dataclasses
import hashlib
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.bench import pool

_HERE = Path(__file__).resolve().parent


class _State(NamedTuple):
    done: jax.Array
    steps: jax.Array
    success: jax.Array
    collided: jax.Array
    robot_contact: jax.Array
    length: jax.Array


@dataclasses.dataclass(frozen=True)
class _CounterEnv:
    """Episode e of a scenario with base length b lasts b + 3 e steps."""

    model_arrays: dict
    params: dict
    step_limit: int = 1000


def _begin(env, ctx, episode):
    length = env.model_arrays["base"] + 3 * episode + ctx
    false = jnp.asarray(False)
    return (_State(false, jnp.int32(0), episode % 2 == 0, episode == 1, false, length),)


def _segment(env, ctx, carry, episode):
    def body(c, _):
        (s,) = c
        live = ~s.done
        steps = jnp.where(live, s.steps + 1, s.steps)
        s = s._replace(steps=steps, done=s.done | (steps >= s.length))
        return (s,), {"live": live, "t": s.steps - 1, "episode": episode}

    return jax.lax.scan(body, carry, None, length=7)


_BASES = (5, 11)


def _counter_pool(slots=2, block=None, distributed=False):
    envs = [
        _CounterEnv({"base": jnp.int32(b)}, {"seed": jnp.int32(i)}) for i, b in enumerate(_BASES)
    ]
    context = jnp.asarray([0, 2], jnp.int32)
    return pool.run(
        envs,
        5,
        _begin,
        _segment,
        context=context,
        slots=slots,
        keep_rows=True,
        progress=False,
        block=block,
        distributed=distributed,
    )


@pytest.mark.parametrize("slots, block", [(1, None), (2, None), (3, None), (2, 3), (1, 4)])
def test_every_episode_runs_once_to_its_length(slots, block):
    out, rows = _counter_pool(slots, block)
    want = np.asarray(
        [[b + 3 * e + c for e in range(5)] for b, c in zip(_BASES, [0, 2], strict=True)]
    )
    np.testing.assert_array_equal(out["steps"], want)
    np.testing.assert_array_equal(out["success"], np.tile(np.arange(5) % 2 == 0, (2, 1)))
    np.testing.assert_array_equal(out["collided"], np.tile(np.arange(5) == 1, (2, 1)))
    assert sorted(rows) == [(i, e) for i in range(2) for e in range(5)]
    for (i, e), r in rows.items():
        np.testing.assert_array_equal(r["t"], np.arange(want[i, e]))  # whole, in order
        assert np.all(r["episode"] == e)


def test_rows_are_dropped_unless_kept_and_rounds_are_timed():
    envs = [_CounterEnv({"base": jnp.int32(4)}, {"seed": jnp.int32(0)})]
    timing = {}
    out, rows = pool.run(
        envs, 3, _begin, _segment, context=jnp.zeros(1, jnp.int32), progress=False, timing=timing
    )
    assert rows == {}
    np.testing.assert_array_equal(out["steps"], [[4, 7, 10]])
    # Two one-world groups (slots 2, block 1 on the CPU); episodes of 4 and 7 steps end in
    # the first 7-step round, the third (10 steps) takes two more.
    assert timing["groups"] == 2 and timing["rounds"] == 2 and timing["block"] == 1
    assert timing["begin"] > 0 and timing["first_round"] > 0 and timing["round_seconds"] > 0
    with pytest.raises(ValueError, match="episodes"):
        pool.run(envs, 0, _begin, _segment, progress=False)
    with pytest.raises(ValueError, match="block"):
        pool.run(envs, 1, _begin, _segment, block=0, progress=False)


@dataclasses.dataclass(frozen=True)
class _KeyedCounterEnv(_CounterEnv):
    program_key: tuple = ("counter",)


def test_pools_of_envs_with_one_program_key_trace_once():
    # A method's pools per suite or per cell are new env objects each time: envs that
    # name their static parts (`program_key`) share the compiled programs, others do not.
    traced = []

    def segment(env, ctx, carry, episode):
        traced.append(1)
        return _segment(env, ctx, carry, episode)

    def run(env_type, base):
        envs = [env_type({"base": jnp.int32(base)}, {"seed": jnp.int32(0)})]
        out, _ = pool.run(envs, 2, _begin, segment, context=jnp.zeros(1, jnp.int32), progress=False)
        return out["steps"]

    np.testing.assert_array_equal(run(_KeyedCounterEnv, 4), [[4, 7]])
    n = len(traced)
    assert n > 0
    np.testing.assert_array_equal(run(_KeyedCounterEnv, 6), [[6, 9]])  # its own data
    assert len(traced) == n
    run(_CounterEnv, 4)
    run(_CounterEnv, 4)
    assert len(traced) == 3 * n


# ----------------------------------------------------------------------------- subprocesses


def _python(code: str, env_extra: dict, *args: str) -> subprocess.Popen:
    """`python -c code args...` with tests/ on the path; output to files (a pipe that
    nobody reads while the parent computes could fill and stall the worker)."""
    env = {**os.environ, **env_extra, "PYTHONPATH": str(_HERE)}
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    proc = subprocess.Popen(
        [sys.executable, "-c", code, *args], env=env, stdout=out, stderr=err, cwd=str(_HERE.parent)
    )
    proc.files = (out, err)
    return proc


def _finish(proc: subprocess.Popen, timeout: float) -> str:
    """The worker's stdout, once it exited successfully within `timeout` seconds."""
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    out, err = proc.files
    out.seek(0)
    err.seek(0)
    text, errors = out.read(), err.read()[-3000:]
    assert proc.returncode == 0, f"worker failed or timed out ({proc.returncode}):\n{errors}"
    return text


def _table(out, rows) -> dict:
    """Outcomes as lists and each episode's rows as a digest (JSON across processes)."""
    digest = {
        f"{i},{e}": hashlib.sha256(
            b"".join(np.ascontiguousarray(x).tobytes() for x in jax.tree.leaves(r))
        ).hexdigest()
        for (i, e), r in sorted(rows.items())
    }
    return {"outcomes": {f: np.asarray(out[f]).tolist() for f in pool.OUTCOMES}, "rows": digest}


_DISTRIBUTED_WORKER = """
import json, sys
import jax
jax.config.update("jax_platforms", "cpu")
from jaxsafe.bench import pool
pool.init_distributed(f"localhost:{sys.argv[1]}", 2, int(sys.argv[2]))
import test_pool
out, rows = test_pool._counter_pool(slots=1, distributed=True)
print("TABLE", json.dumps(test_pool._table(out, rows)))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_table_of_one():
    port = str(_free_port())
    flags = {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false", "JAX_PLATFORMS": "cpu"}
    procs = [_python(_DISTRIBUTED_WORKER, flags, port, str(p)) for p in range(2)]
    outs = [_finish(p, 120) for p in procs]
    tables = [json.loads(o.split("TABLE ", 1)[1]) for o in outs]
    want = _table(*_counter_pool(slots=1))
    assert tables[0] == want
    assert tables[1] == want  # every process returns the whole table


# (slots, block) cases for four devices: one world per device, and three worlds per
# scenario in blocks of two per device (G = 8 > the 6 worlds: idle worlds in the group).
_DEVICE_CASES = ((1, None), (3, 2))

_DEVICES_WORKER = """
import json
import jax
jax.config.update("jax_numpy_rank_promotion", "raise")
assert jax.local_device_count() == 4, jax.local_devices()
import test_pool
tables = [test_pool._table(*test_pool._counter_pool(s, b)) for s, b in test_pool._DEVICE_CASES]
print("TABLE", json.dumps(tables))
"""


def test_four_devices_give_the_table_of_one():
    flags = "--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false"
    four = _python(_DEVICES_WORKER, {"XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"})
    tables = json.loads(_finish(four, 120).split("TABLE ", 1)[1])
    for (slots, block), table in zip(_DEVICE_CASES, tables, strict=True):
        assert table == _table(*_counter_pool(slots, block)), (slots, block)
