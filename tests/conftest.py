"""Strict JAX for the whole suite (as equinox's tests do), a float64 fixture, and XLA's CPU
fast-math flags (NaN/inf honoured) so MJX tests run at a usable speed; they must be set
before JAX starts a backend, hence here, before any test runs."""

from jaxsafe import _xla_flags

_xla_flags.enable_cpu_fast_math()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Runs the test in float64 (gradient checks, references against scipy)."""
    with jax.enable_x64(True):
        yield
