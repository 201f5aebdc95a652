"""Strict JAX for the whole suite (as equinox's tests do), a float64 fixture, and XLA's CPU
flags for the suite (`jaxsafe.configure_cpu`: fast math with NaN/inf honoured, so MJX tests
run at a usable speed, and Eigen's single-threaded pool, which avoids the hang of vmapped
programs in docs/cpu.md); they must be set before JAX starts a backend, hence here, before
any test runs. Importing jaxsafe itself sets nothing (tests/test_layers.py checks it)."""

import jaxsafe

jaxsafe.configure_cpu()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Runs the test in float64 (gradient checks, references against scipy)."""
    with jax.enable_x64(True):
        yield
