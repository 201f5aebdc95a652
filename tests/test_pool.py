"""The episode pool's bookkeeping, on a counter environment (no MJX): every episode runs
once, to its own length, its rows come back whole and in order, and its outcome lands in
its (scenario, episode) cell whatever the slot count."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsafe.bench import pool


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


@pytest.mark.parametrize("slots", [1, 2, 3])
def test_every_episode_runs_once_to_its_length(slots):
    bases = [5, 11]
    envs = [
        _CounterEnv({"base": jnp.int32(b)}, {"seed": jnp.int32(i)}) for i, b in enumerate(bases)
    ]
    context = jnp.asarray([0, 2], jnp.int32)
    out, rows = pool.run(
        envs, 5, _begin, _segment, context=context, slots=slots, keep_rows=True, progress=False
    )
    want = np.asarray(
        [[b + 3 * e + c for e in range(5)] for b, c in zip(bases, [0, 2], strict=True)]
    )
    np.testing.assert_array_equal(out["steps"], want)
    np.testing.assert_array_equal(out["success"], np.tile(np.arange(5) % 2 == 0, (2, 1)))
    np.testing.assert_array_equal(out["collided"], np.tile(np.arange(5) == 1, (2, 1)))
    assert sorted(rows) == [(i, e) for i in range(2) for e in range(5)]
    for (i, e), r in rows.items():
        np.testing.assert_array_equal(r["t"], np.arange(want[i, e]))  # whole, in order
        assert np.all(r["episode"] == e)


def test_rows_are_dropped_unless_kept():
    envs = [_CounterEnv({"base": jnp.int32(4)}, {"seed": jnp.int32(0)})]
    out, rows = pool.run(envs, 3, _begin, _segment, context=jnp.zeros(1, jnp.int32), progress=False)
    assert rows == {}
    np.testing.assert_array_equal(out["steps"], [[4, 7, 10]])
    with pytest.raises(ValueError, match="episodes"):
        pool.run(envs, 0, _begin, _segment, progress=False)
