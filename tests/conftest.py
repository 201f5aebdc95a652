"""Strict JAX for the whole suite (as equinox's tests do), a float64 fixture, XLA's CPU
flags, and one compilation cache for the run.

- XLA's CPU flags (`jaxsafe.configure_cpu`: fast math with NaN/inf honoured, so MJX tests
  run at a usable speed, and Eigen's single-threaded pool, which avoids the hang of
  vmapped programs in docs/cpu.md) must be set before JAX starts a backend, hence here,
  before any test runs. The suite also takes XLA's classic CPU emitters
  (`classic_emitters=True`): they compile jaxsafe's programs faster (docs/cpu.md), and
  this suite's time is mostly compilation. Importing jaxsafe itself sets nothing
  (tests/test_layers.py checks it).
- JAX's persistent compilation cache in a directory made for this run (removed at its
  end): the xdist workers, the notebooks' kernels and the tests' subprocesses inherit it
  through `JAX_COMPILATION_CACHE_DIR`, so a program that several of them compile (the
  same HLO, flags and JAX version) is compiled once. Compilation dominates this suite's
  time on the CPU. A cache directory the user set already is used as it is.
"""

import os
import shutil
import tempfile

_OWN_CACHE = "JAXSAFE_TEST_OWNS_JAX_CACHE"
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxsafe-tests-jit-")
    os.environ[_OWN_CACHE] = os.environ["JAX_COMPILATION_CACHE_DIR"]

import jaxsafe  # noqa: E402

jaxsafe.configure_cpu(classic_emitters=True)

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


def pytest_unconfigure(config):
    """The process that made the cache directory (the xdist controller, or the only
    process) removes it; workers leave it to that process."""
    own = os.environ.get(_OWN_CACHE)
    if own and not hasattr(config, "workerinput"):
        shutil.rmtree(own, ignore_errors=True)


@pytest.fixture
def x64():
    """Runs the test in float64 (gradient checks, references against scipy)."""
    with jax.enable_x64(True):
        yield


# With -n, `--dist loadgroup` runs each xdist group in one worker, in collection order.
# Every file is its own group (so a file's tests share its compiled fixtures), except where
# two compile the same programs: the quickstart runs `run_episodes` as test_point_robot.py's
# paper claim does, so that test's programs come from the run's compilation cache (above);
# test_mjx_predictor.py and test_scenes.py step and reset the tabletop (one compiled
# program for every scenario), so the second file reuses the first's in-process.
_UNITS = {
    "quickstart.ipynb": "point_robot",
    "test_point_robot.py": "point_robot",
    "test_mjx_predictor.py": "tabletop",
    "test_scenes.py": "tabletop",
}

# The groups that take longest on a 2-core CPU (their tests' durations, compilation
# included), longest first. Workers take groups in the order they are collected
# (`--no-loadscope-reorder` in pyproject's addopts; xdist's default order is by number of
# tests, which put the single-test notebooks last), so starting the long groups first
# keeps both workers busy to the end. A group not listed keeps its collection order after
# these; the order only schedules, it checks nothing.
_LONGEST_FIRST = (
    "test_solvers.py",
    "test_sensitivity.py",
    "tabletop",
    "test_sampler.py",
    "test_reliability.py",
    "sensitivity.ipynb",
    "test_safelibero.py",
    "point_robot",
    "test_trained_policy.py",
    "guard_pi0.ipynb",
    "test_adapters.py",
    "test_geometry.py",
    "test_layers.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_UNITS.get(item.path.name, str(item.path))))
    # Stable: a group keeps its order.
    items.sort(key=lambda item: rank.get(_UNITS.get(item.path.name, item.path.name), len(rank)))
