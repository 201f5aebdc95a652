"""Predictors: from an action chunk and the robot's state to the positions of guarded bodies.

A predictor is a callable `(actions (H, d), state) -> positions (H+1, 3)`, metres, with
positions[0] the current end-effector position. `SingleIntegrator` is the paper's eq. 7;
normalisers map a model's normalised action space to environment units.
"""

from jaxsafe.dynamics.integrator import SingleIntegrator
from jaxsafe.dynamics.normalize import IdentityNormalizer, MeanStdNormalizer, QuantileNormalizer
from jaxsafe.dynamics.protocol import AffinePredictor

__all__ = [
    "AffinePredictor",
    "SingleIntegrator",
    "QuantileNormalizer",
    "MeanStdNormalizer",
    "IdentityNormalizer",
]
