"""Frozen dataclasses as pytrees whose validation runs only when a user builds one.

`jax.tree_util.register_dataclass` rebuilds nodes through the constructor, so a
`__post_init__` check would also run on every pytree JAX assembles internally: cotangents
(a radius gradient may be 0 or negative), `vmap` axis specs, zeros from `tree.map`. Here
unflattening bypasses the constructor, as equinox modules do, so eager checks see exactly
what the user passed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax

__all__ = ["register"]


def register(cls: type, data_fields: Sequence[str], meta_fields: Sequence[str] = ()) -> type:
    """Registers the frozen dataclass `cls`: `data_fields` are leaves, `meta_fields` static."""
    data_fields, meta_fields = tuple(data_fields), tuple(meta_fields)
    names = {f.name for f in dataclasses.fields(cls)}
    if set(data_fields) | set(meta_fields) != names:
        raise TypeError(f"{cls.__name__}: fields {sorted(names)} must each be data or meta")

    def flatten_with_keys(obj):
        children = tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in data_fields)
        return children, tuple(getattr(obj, n) for n in meta_fields)

    def flatten(obj):
        return tuple(getattr(obj, n) for n in data_fields), tuple(
            getattr(obj, n) for n in meta_fields
        )

    def unflatten(meta, children):
        obj = object.__new__(cls)
        for name, value in zip(data_fields, children, strict=True):
            object.__setattr__(obj, name, value)
        for name, value in zip(meta_fields, meta, strict=True):
            object.__setattr__(obj, name, value)
        return obj

    jax.tree_util.register_pytree_with_keys(cls, flatten_with_keys, unflatten, flatten)
    return cls
