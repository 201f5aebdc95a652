"""jaxsafe: safe sampling from flow-matching robot policies, in JAX.

The public API; see README.md for a tour and DESIGN notes in the module docstrings.
"""

from jaxsafe._xla_flags import configure_cpu, configure_gpu, mjx_compiler_options
from jaxsafe.barriers import (
    ArmTrajectory,
    SafetyConfig,
    arm_barrier_values,
    barrier_values,
    cbf_residuals,
)
from jaxsafe.dynamics import MeanStdNormalizer, QuantileNormalizer, SingleIntegrator
from jaxsafe.geometry import (
    Spheres,
    approx_ellipsoid_sphere_distance,
    capsule_sphere_distance,
    ellipsoid_sphere_distance,
    point_segment_distance,
)
from jaxsafe.sampler import Sample, sample
from jaxsafe.solvers import Correction, Status, correct

__version__ = "0.1.0"

__all__ = [
    "configure_cpu",
    "configure_gpu",
    "mjx_compiler_options",
    "SafetyConfig",
    "Spheres",
    "SingleIntegrator",
    "QuantileNormalizer",
    "MeanStdNormalizer",
    "barrier_values",
    "cbf_residuals",
    "approx_ellipsoid_sphere_distance",
    "ellipsoid_sphere_distance",
    "capsule_sphere_distance",
    "point_segment_distance",
    "ArmTrajectory",
    "arm_barrier_values",
    "correct",
    "Correction",
    "Status",
    "sample",
    "Sample",
]
