"""Small numerical helpers whose values and gradients stay finite at singular points, and the
dtype policy (every pure function computes in the floating dtype of its points)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["cast_floats", "safe_norm", "safe_normalize", "safe_sqrt"]


def safe_norm(v: Float[Array, "... n"], axis: int = -1) -> Float[Array, "..."]:
    """Euclidean norm over ``axis`` with gradient 0 (not NaN) at v = 0 (double ``where``)."""
    sq = jnp.sum(v * v, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_normalize(v: Float[Array, "... n"]) -> Float[Array, "... n"]:
    """v / |v|, and 0 at v = 0, with finite gradients everywhere."""
    n = safe_norm(v)
    pos = n > 0
    return jnp.where(pos[..., None], v / jnp.where(pos, n, 1.0)[..., None], 0.0)


def safe_sqrt(x: Float[Array, "..."]) -> Float[Array, "..."]:
    """sqrt(max(x, 0)) with gradient 0 at x <= 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def cast_floats(tree: Any, dtype: Any) -> Any:
    """Every floating-point leaf of ``tree`` as ``dtype`` (integer and bool leaves untouched).

    The dtype policy: a pure function computes in the dtype of its points, so float32 points
    give float32 results whatever the dtype of the parameters, obstacles or twists, with x64
    on or off.
    """

    def one(x: Any) -> Any:
        if isinstance(x, (float, int)) and not isinstance(x, bool):
            return jnp.asarray(x, dtype) if isinstance(x, float) else x
        if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != dtype:
            return jnp.asarray(x).astype(dtype)
        return x

    return jax.tree_util.tree_map(one, tree)
