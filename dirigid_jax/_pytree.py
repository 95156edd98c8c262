"""Frozen pytree dataclasses and the test for "is this a concrete value?".

Dataclass pytrees are re-built by JAX with tracers, abstract values or placeholders as leaves, so
validation in ``__post_init__`` must only ever look at concrete values (see :func:`is_concrete`).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar, dataclass_transform

import jax
import numpy as np

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    return dataclasses.field(metadata={"static": True}, **kwargs)


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, static_field))
def pytree_dataclass(cls: type[T]) -> type[T]:
    """A frozen dataclass registered as a JAX pytree; fields marked ``static_field`` are aux data."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def is_concrete(x: Any) -> bool:
    """True for NumPy/Python values and concrete JAX arrays; False for tracers and placeholders."""
    if isinstance(x, jax.core.Tracer):
        return False
    return isinstance(x, (np.ndarray, np.generic, int, float, list, tuple, jax.Array))


def is_host_value(x: Any) -> bool:
    """True for values that should be converted to JAX arrays at a constructor boundary."""
    return isinstance(x, (np.ndarray, np.generic, int, float, list, tuple))
