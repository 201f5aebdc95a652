"""The minimum-norm correction of an action chunk (paper eq. 10), batched and differentiable.

  problem    the shared problem: data, linearisation, box, KKT test, the loop every
             algorithm's step runs in, statuses, fallbacks, the optimality conditions
  sqp        sequential projection (dense; any predictor; the fallbacks' polish)
  auglag     safeguarded augmented Lagrangian (dense; any predictor)
  interior   primal-dual interior point on the banded problem of an `AffinePredictor`
  interior_fused  the interior point's iterations as one Pallas (Triton) kernel per solve,
             the interior point's kernel on GPUs (`Interior(kernel="auto")`)
  linearized sequential linearisation of a costly predictor (an MJX rollout), each
             round's model solved by a dense method
  api        `correct`: validation, the choice of method ("auto": by the predictor's
             structure), sanitising, implicit differentiation, statuses; `polish`:
             the fallbacks alone, on a correction made without them

Each algorithm has its typed options (`SQP`, `AugLag`, `Interior`, `Linearized`), passed
as `method=`; docs/solvers.md compares them and says why "auto" picks what it picks.
"""

from jaxsafe.solvers.api import DEFAULT_METHOD, METHODS, correct, polish, resolve_method
from jaxsafe.solvers.auglag import AugLag
from jaxsafe.solvers.interior import Interior
from jaxsafe.solvers.linearized import Linearized, LinearizedPredictor
from jaxsafe.solvers.problem import Correction, Status
from jaxsafe.solvers.sqp import SQP

__all__ = [
    "correct",
    "polish",
    "Correction",
    "Status",
    "SQP",
    "AugLag",
    "Interior",
    "Linearized",
    "LinearizedPredictor",
    "resolve_method",
    "METHODS",
    "DEFAULT_METHOD",
]
