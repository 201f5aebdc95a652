"""XLA's CPU fast-math flags for MJX work, set before JAX starts its backend.

XLA's CPU defaults make MJX very slow for a hinge-joint arm (measured here: MJX kinematics
on 32 worlds 643 ms per call with the defaults, 2.9 ms with these flags; joint positions
after 40 steps differed by at most 6e-8 from the defaults). NaN and inf stay honoured, so
non-finite values are still detected and propagated.

`enable_cpu_fast_math()` only ever adds the flags when the user has not set `XLA_FLAGS`
themselves and JAX has not initialised a backend yet (the flags are read once, then). It
is called on import of `jaxsafe.scenes` and `jaxsafe.dynamics.mjx`; import those before
running any JAX computation, or export the flags yourself:

    export XLA_FLAGS="--xla_cpu_enable_fast_math=true \
--xla_cpu_fast_math_honor_nans=true --xla_cpu_fast_math_honor_infs=true"

The flags only affect XLA's CPU backend; on GPU they are inert.
"""

from __future__ import annotations

import os
import sys
import warnings

__all__ = ["CPU_FAST_MATH_FLAGS", "enable_cpu_fast_math", "backend_initialised"]

CPU_FAST_MATH_FLAGS = (
    "--xla_cpu_enable_fast_math=true "
    "--xla_cpu_fast_math_honor_nans=true "
    "--xla_cpu_fast_math_honor_infs=true"
)


def backend_initialised() -> bool:
    """True once JAX has created a backend (after which XLA_FLAGS are no longer read)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except ImportError:  # private module moved: assume the worst, the flags may be late
        return True


def enable_cpu_fast_math() -> bool:
    """Adds the fast-math flags to XLA_FLAGS if the user set none. Returns True if set now.

    Leaves an existing XLA_FLAGS untouched (the user's choice wins). Warns when the flags
    would be set too late to matter (a backend already exists), since MJX on CPU is then
    two orders of magnitude slower.
    """
    if "XLA_FLAGS" in os.environ:
        return False
    if backend_initialised():
        warnings.warn(
            "jaxsafe: JAX's backend started before jaxsafe could set XLA's CPU fast-math "
            "flags; MJX on CPU will be very slow. Import jaxsafe.scenes before any JAX "
            f'computation, or export XLA_FLAGS="{CPU_FAST_MATH_FLAGS}".',
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    os.environ["XLA_FLAGS"] = CPU_FAST_MATH_FLAGS
    return True
