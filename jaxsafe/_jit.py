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

__all__ = ["call", "call_with", "jit_with"]


def call(fun: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """`fun(*args, **kwargs)`, run as the compiled program for its static parts."""
    return call_with(None, fun, *args, **kwargs)


def call_with(
    compiler_options: dict[str, Any] | None, fun: Callable[..., Any], *args: Any, **kwargs: Any
) -> Any:
    """`call`, the program compiled with XLA `compiler_options` (e.g.
    `jaxsafe.mjx_compiler_options()`; None or {}: XLA's defaults). Inside a user's `jit`,
    `vmap` or `grad` the program is traced inline, without them (JAX takes compiler options
    on top-level programs only): the options of the user's program apply."""
    leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
    traced = tuple(isinstance(x, (jax.Array, np.ndarray, np.generic)) for x in leaves)
    static = tuple(None if t else x for x, t in zip(leaves, traced, strict=True))
    signature = (fun, treedef, traced, static)
    try:
        hash(signature)
    except TypeError:
        return fun(*args, **kwargs)
    if compiler_options and not _at_top_level(leaves):
        compiler_options = None  # JAX compiles only top-level programs with options
    program = _program(tuple(sorted((compiler_options or {}).items())))
    return program(signature, [x for x, t in zip(leaves, traced, strict=True) if t])


def jit_with(
    options: Callable[[], dict[str, Any]], fun: Callable[..., Any], **jit_kwargs: Any
) -> Callable[..., Any]:
    """`jax.jit(fun, **jit_kwargs)` whose top-level calls compile with `options()` (asked at
    call time, when the backend is known, not at import; e.g. `mjx_compiler_options`).
    Inside a caller's transformation it is traced into the caller's program."""

    @functools.cache
    def jitted(opts: tuple[tuple[str, Any], ...]):
        return jax.jit(fun, compiler_options=dict(opts) or None, **jit_kwargs)

    def call(*args: Any) -> Any:
        opts = options() if _at_top_level(jax.tree_util.tree_leaves(args)) else {}
        return jitted(tuple(sorted(opts.items())))(*args)

    return call


def _at_top_level(leaves) -> bool:
    """True outside every JAX transformation (no jit, vmap or grad is tracing), where a
    `jax.jit` may carry `compiler_options`; False inside one, and wherever that cannot be
    told."""
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return False
    try:
        from jax._src.core import trace_state_clean
    except ImportError:  # a private name: without it, assume a transformation
        return False
    return bool(trace_state_clean())


@functools.cache
def _program(options: tuple[tuple[str, Any], ...]):
    """The jitted runner for one set of compiler options (its cache holds the programs)."""
    return jax.jit(_run, static_argnums=0, compiler_options=dict(options) or None)


def _run(signature, inputs):
    fun, treedef, traced, static = signature
    it = iter(inputs)
    args, kwargs = jax.tree_util.tree_unflatten(
        treedef, [next(it) if t else x for x, t in zip(static, traced, strict=True)]
    )
    return fun(*args, **kwargs)
