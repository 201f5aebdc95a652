"""One compiled program per call signature for the public entry points.

`jaxsafe.correct` and `jaxsafe.sample` run their loops (`lax.while_loop`, `lax.scan`,
`lax.cond`) through `call`, as one compiled program. Called eagerly without it, JAX
dispatches every loop on its own and, since each call builds new closures, compiles them
again on every call: seconds per call where the compiled program takes milliseconds.

The arguments' array leaves (`jax.Array`, tracers included, and NumPy arrays and scalars)
are the program's inputs; every other leaf (callables, strings, Python numbers, options
objects) is static and keys the cache, as `equinox.filter_jit` splits them. Inside a
user's `jit`, `vmap`, `grad` or `scan` the program is traced inline, so nothing changes
there. Arguments with an unhashable static leaf are traced without a program of their own.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

__all__ = ["call"]


def call(fun: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """`fun(*args, **kwargs)`, run as the compiled program for its static parts."""
    leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
    traced = tuple(isinstance(x, (jax.Array, np.ndarray, np.generic)) for x in leaves)
    static = tuple(None if t else x for x, t in zip(leaves, traced, strict=True))
    signature = (fun, treedef, traced, static)
    try:
        hash(signature)
    except TypeError:
        return fun(*args, **kwargs)
    return _program(signature, [x for x, t in zip(leaves, traced, strict=True) if t])


@functools.partial(jax.jit, static_argnums=0)
def _program(signature, inputs):
    fun, treedef, traced, static = signature
    it = iter(inputs)
    args, kwargs = jax.tree_util.tree_unflatten(
        treedef, [next(it) if t else x for x, t in zip(static, traced, strict=True)]
    )
    return fun(*args, **kwargs)
