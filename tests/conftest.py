"""Strict JAX for the whole suite (as equinox's tests do) and a float64 fixture."""

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def x64():
    """Runs the test in float64 (gradient checks, references against scipy)."""
    with jax.enable_x64(True):
        yield
