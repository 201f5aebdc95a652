"""Eager validation of user input, shared by every public constructor.

Checks run only on concrete values (Python numbers, lists, numpy arrays, concrete jax
arrays). Traced values pass through untouched, so that `jax.grad` with respect to a
config field, `vmap` over obstacles and pytree unflattening all keep working.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x: Any) -> bool:
    """True for values whose contents can be inspected now (not tracers, not sentinels)."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (int, float, np.ndarray, np.generic, jax.Array, list, tuple))


def as_float_array(x: Any) -> Any:
    """Turns Python numbers and sequences into float jax arrays; leaves arrays alone."""
    if isinstance(x, (int, float, list, tuple)):
        return jnp.asarray(x, dtype=jnp.result_type(float))
    return x


def _describe(value: np.ndarray) -> str:
    text = np.array2string(np.asarray(value), threshold=8, precision=4)
    return text if len(text) < 80 else text[:77] + "..."


def check_shape(name: str, value: Any, shape: Sequence[int | None]) -> np.ndarray:
    """Raises ValueError unless `value` has `shape` (None matches any length)."""
    arr = np.asarray(value)
    ok = arr.ndim == len(shape) and all(
        s is None or s == a for s, a in zip(shape, arr.shape, strict=False)
    )
    if not ok:
        dims = ["N" if s is None else str(s) for s in shape]
        want = "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"
        raise ValueError(f"{name} must have shape {want}; got shape {arr.shape}")
    return arr


def check_finite(name: str, value: Any) -> np.ndarray:
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real-valued array; got dtype {arr.dtype}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; got {_describe(arr)}")
    return arr


def check_range(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = True,
    high_inclusive: bool = True,
) -> np.ndarray:
    """Raises ValueError unless every entry of `value` lies in the stated interval."""
    arr = check_finite(name, value)
    ok = np.ones(arr.shape, bool)
    if low is not None:
        ok &= arr >= low if low_inclusive else arr > low
    if high is not None:
        ok &= arr <= high if high_inclusive else arr < high
    if not np.all(ok):
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        interval = f"{'[' if low_inclusive else '('}{lo}, {hi}{']' if high_inclusive else ')'}"
        raise ValueError(f"{name} must lie in {interval}; got {_describe(arr)}")
    return arr


def check_type(name: str, value: Any, cls: type, what: str | None = None) -> None:
    """Raises ValueError unless `value` is an instance of `cls`."""
    if not isinstance(value, cls):
        want = what or cls.__name__
        raise ValueError(f"{name} must be {want}; got {type(value).__name__}")


def check_finite_tree(name: str, tree: Any) -> None:
    """Raises ValueError if a concrete floating-point leaf of `tree` holds NaN or inf."""
    leaves = jax.tree_util.tree_leaves_with_path(tree)
    for path, leaf in leaves:
        if not is_concrete(leaf) or isinstance(leaf, (list, tuple)):
            continue
        arr = np.asarray(leaf)
        if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
            where = name + jax.tree_util.keystr(path)
            raise ValueError(f"{where} must be finite; got {_describe(arr)}")


def _struct(x: Any) -> Any:
    return jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x))


def check_predictor_output(predictor: Any, horizon: int, action_dim: int, dtype, p0: Any) -> None:
    """Raises ValueError unless `predictor(actions (H, d), p0)` gives (H+1, 3) positions
    (an array, or an object whose `ee` is one, as `jaxsafe.ArmTrajectory`). Abstract
    evaluation only (`jax.eval_shape`): no FLOPs, and traced `p0` works."""
    if not callable(predictor):
        raise ValueError(
            "predictor must be a callable (actions (H, d), p0) -> (H+1, 3) positions; "
            f"got {type(predictor).__name__}"
        )
    chunk = jax.ShapeDtypeStruct((horizon, action_dim), dtype)
    try:
        out = jax.eval_shape(predictor, chunk, jax.tree_util.tree_map(_struct, p0))
    except Exception as err:  # the user's predictor failed on the declared shapes
        raise ValueError(
            f"predictor failed on actions of shape (H, d) = ({horizon}, {action_dim}) and the "
            f"given p0: {type(err).__name__}: {err}"
        ) from err
    positions = getattr(out, "ee", out)
    shape = getattr(positions, "shape", None)
    if shape != (horizon + 1, 3):
        raise ValueError(
            f"predictor must return positions of shape (H+1, 3) = ({horizon + 1}, 3) for "
            f"actions of shape ({horizon}, {action_dim}); got "
            f"{shape if shape is not None else type(out).__name__}"
        )
