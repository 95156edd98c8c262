"""Small numerical helpers whose values and gradients stay finite at singular points."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def safe_norm(v: Float[Array, "... n"]) -> Float[Array, "..."]:
    """Euclidean norm over the last axis with gradient 0 (not NaN) at v = 0 (double ``where``)."""
    sq = jnp.sum(v * v, axis=-1)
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
