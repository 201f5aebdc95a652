"""The structure a predictor may declare, so that solvers can exploit it.

A predictor is any callable `(actions (H, d), state) -> positions (H+1, 3)`, metres. One
that is an integrator in the chunk's translation, affine step by step and axis by axis,

  p_{j+1} = p_j + c * a_j[:3] + b_j      c (3,) metres per action unit per step, constant,

(b_j free of a[:, :3]: offsets of a normaliser, the other action dims) declares it with
`step_gains`. Then the correction problem is banded in the points' displacements and
`jaxsafe.correct(method="auto")` solves it with the banded interior point
(`jaxsafe.solvers.interior`); any other predictor gets a dense method. `SingleIntegrator`
and the point robot's planar integrator implement it, and so can a user's model.

A predictor that is costly to evaluate against the barriers (an MJX rollout) may declare
`costly = True`: `method="auto"` then linearises it once per round
(`jaxsafe.solvers.Linearized`) instead of evaluating and differentiating it at every
inner step; `MJXPredictor` does.

A predictor may also carry `compiler_options`, a dict of XLA options for the programs it
runs in: `jaxsafe.correct` and `jaxsafe.sample` compile their own program with them
(`MJXPredictor` asks for XLA's classic CPU emitters, `jaxsafe.mjx_compiler_options`).
Inside a user's `jit` the user's options apply.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax

__all__ = ["AffinePredictor", "compiler_options", "is_costly"]


@runtime_checkable
class AffinePredictor(Protocol):
    """A predictor affine in the chunk's translation dims, per step and per axis.

    `step_gains(actions (H, d)) -> (3,)`: c, the metres each point moves per unit of
    a_j[:3] on each axis (constant: the same for every chunk and step; the chunk is passed
    for its shape and dtype). A zero gain (a planar robot's z) is allowed.
    """

    def __call__(self, actions: jax.Array, state: jax.Array) -> jax.Array: ...

    def step_gains(self, actions: jax.Array) -> jax.Array: ...


def compiler_options(predictor) -> dict:
    """The XLA options a predictor asks its programs to be compiled with ({} if none)."""
    return dict(getattr(predictor, "compiler_options", None) or {})


def is_costly(predictor) -> bool:
    """Whether a predictor declares itself costly to evaluate (`costly = True`)."""
    return bool(getattr(predictor, "costly", False))
