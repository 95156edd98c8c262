"""Frozen pytree dataclasses and the test for "is this a concrete value?".

:func:`pytree_dataclass` registers a frozen dataclass as a JAX pytree whose *unflatten* bypasses
``__init__`` and ``__post_init__``: JAX rebuilds pytrees with tracers, abstract values,
``in_axes`` integers or ``None`` placeholders as leaves, and validation must never run on those.
Validation therefore runs exactly once, when a user constructs the object, and only on concrete
values (:func:`is_concrete`); inside a traced function it steps aside.
"""

from __future__ import annotations

import dataclasses
import operator
from typing import Any, TypeVar, dataclass_transform

import jax
import numpy as np

__all__ = ["is_concrete", "is_host_value", "is_traced", "pytree_dataclass", "static_field"]

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field stored in the pytree's aux data (hashable, compared by jit)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def _getter(names: tuple[str, ...]) -> Any:
    """A function returning the tuple of the named attributes of its argument."""
    if len(names) > 1:
        return operator.attrgetter(*names)
    if len(names) == 1:
        one = operator.attrgetter(names[0])
        return lambda x: (one(x),)
    return lambda x: ()


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, static_field))
def pytree_dataclass(cls: type[T]) -> type[T]:
    """A frozen dataclass registered as a JAX pytree; ``static_field`` fields are aux data."""
    dc = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(dc)  # type: ignore[arg-type]
    data = tuple(f.name for f in fields if not f.metadata.get("static"))
    meta = tuple(f.name for f in fields if f.metadata.get("static"))
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in data)

    def flatten_with_keys(x: Any) -> tuple[list[tuple[Any, Any]], tuple[Any, ...]]:
        return [(k, getattr(x, n)) for k, n in zip(keys, data, strict=True)], tuple(
            getattr(x, n) for n in meta
        )

    # attrgetter reads all fields in C: every jitted call flattens its arguments, and for the
    # small objects of a single prediction that flattening was a tenth of the call.
    get_data, get_meta = _getter(data), _getter(meta)

    def flatten(x: Any) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
        return get_data(x), get_meta(x)

    def unflatten(aux: tuple[Any, ...], children: Any) -> Any:
        obj = object.__new__(dc)
        for n, v in zip(data, children, strict=True):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux, strict=True):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(dc, flatten_with_keys, unflatten, flatten)
    return dc  # type: ignore[return-value]


def is_traced(x: Any) -> bool:
    """True if any leaf of ``x`` is a JAX tracer (we are inside jit, vmap or grad)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def is_concrete(x: Any) -> bool:
    """True for NumPy/Python values and concrete JAX arrays; False for tracers and placeholders."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (np.ndarray, np.generic, int, float, list, tuple, jax.Array))


def is_host_value(x: Any) -> bool:
    """True for values that should be converted to JAX arrays at a constructor boundary."""
    return isinstance(x, (np.ndarray, np.generic, int, float, list, tuple))
