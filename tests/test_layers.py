"""The package's shape: importing it changes nothing in the process.

The subprocess tests import jaxsafe's modules in a fresh interpreter and compare the
environment and the CPU affinity before and after (third-party imports first, so that only
jaxsafe's own effects are measured).
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

_NO_SIDE_EFFECTS = textwrap.dedent(
    """
    import importlib, json, os, sys
    import jax, jax.numpy, numpy, mujoco, optax, jaxopt  # third-party effects, if any, first
    from mujoco import mjx
    before = dict(os.environ)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    for name in sys.argv[1:]:
        importlib.import_module(name)
    import jaxsafe.scenes as scenes
    scenes.tabletop, scenes.controller  # the lazily loaded MJX modules too
    after = dict(os.environ)
    print(json.dumps({
        "changed": sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k)),
        "flags": os.environ.get("XLA_FLAGS"),
        "affinity_same": cores is None or sorted(os.sched_getaffinity(0)) == cores,
        "backend": importlib.import_module("jaxsafe._xla_flags").backend_initialised(),
    }))
    """
)

_MODULES = ("jaxsafe", "jaxsafe.policies", "jaxsafe.scenes", "jaxsafe.dynamics.mjx")


@pytest.mark.parametrize("user_flags", [None, "--xla_cpu_enable_fast_math=false"])
def test_import_leaves_environment_and_affinity_alone(user_flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if user_flags is not None:
        env["XLA_FLAGS"] = user_flags
    out = subprocess.run(
        [sys.executable, "-c", _NO_SIDE_EFFECTS, *_MODULES],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["changed"] == [], got
    assert got["flags"] == user_flags
    assert got["affinity_same"]
    assert not got["backend"]  # importing started no JAX backend either


_CONFIGURE = textwrap.dedent(
    """
    import json, os, warnings
    import jaxsafe
    first = jaxsafe.configure_cpu()
    flags = os.environ.get("XLA_FLAGS")
    again = jaxsafe.configure_cpu()  # everything already there: no change, no warning
    os.environ.pop("XLA_FLAGS")
    import jax.numpy as jnp
    jnp.zeros(1).block_until_ready()  # JAX has started: too late now
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        late = jaxsafe.configure_cpu()
    print(json.dumps({"first": first, "flags": flags, "again": again, "late": late,
                      "late_flags": os.environ.get("XLA_FLAGS"),
                      "warned": [str(w.message) for w in caught]}))
    """
)


def test_configure_cpu_sets_flags_before_jax_starts_and_warns_after():
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_enable_fast_math=false", JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", _CONFIGURE], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["first"] is True and got["again"] is False
    flags = got["flags"].split()
    # The user's fast-math choice wins; the flags they did not set are added.
    assert "--xla_cpu_enable_fast_math=false" in flags
    assert "--xla_cpu_enable_fast_math=true" not in flags
    assert "--xla_cpu_multi_thread_eigen=false" in flags
    assert "--xla_cpu_fast_math_honor_nans=true" in flags
    assert got["late"] is False and got["late_flags"] is None
    assert len(got["warned"]) == 1 and "already started" in got["warned"][0]
