"""Implicit differentiation of a root, the one place jaxsafe touches jaxopt.

Upstream jaxopt is no longer developed, so everything jaxsafe needs from it goes through
this module: `custom_root(optimality_fun)` turns a solver `solver(init, *args) -> (sol, aux)`
into one whose reverse-mode derivative with respect to `args` is given by the implicit
function theorem at `optimality_fun(sol, *args) == 0`, solved densely (the systems here are
a few dozen unknowns). Only reverse mode is defined (jaxopt's `custom_root` is a
`jax.custom_vjp`). Swapping jaxopt out means re-implementing `custom_root` here, nothing else.

Trap avoided: jaxopt binds the solver's signature with its defaults and passes every
argument through `custom_vjp`, so keyword defaults become traced values. Solvers given to
`custom_root` take positional array pytrees only; static settings are closed over.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

with warnings.catch_warnings():
    # jaxopt warns on import that it is unmaintained; that is why it lives behind this module.
    warnings.filterwarnings("ignore", message="JAXopt is no longer maintained", category=Warning)
    from jaxopt import implicit_diff as _jaxopt_implicit_diff

__all__ = ["custom_root", "dense_solve"]


def dense_solve(matvec: Callable, b):
    """Solves A x = b for a small linear map given as `matvec`, by materialising A.

    The KKT systems solved here are (3H + m)-square, a few dozen unknowns, so building the
    matrix with one vmapped matvec and an LU solve is cheaper and more robust than an
    iterative solve (the default normal-equations CG of jaxopt squares the condition number).
    """
    flat_b, unravel = ravel_pytree(b)
    basis = jnp.eye(flat_b.shape[0], dtype=flat_b.dtype)

    def flat_matvec(v):
        return ravel_pytree(matvec(unravel(v)))[0]

    columns = jax.vmap(flat_matvec)(basis)  # row i is A e_i, i.e. column i of A
    return unravel(jnp.linalg.solve(columns.T, flat_b))


def custom_root(optimality_fun: Callable) -> Callable:
    """Decorator: `custom_root(F)(solver)` differentiates `solver(init, *args) -> (sol, aux)`
    implicitly through `F(sol, *args) == 0`; `aux` (status codes, counters) gets no
    derivative. Regularisation, where the system may be singular, belongs in `F`'s
    linearisation (see `jaxsafe.solvers`), so that the solve itself stays exact."""
    return _jaxopt_implicit_diff.custom_root(optimality_fun, has_aux=True, solve=dense_solve)
