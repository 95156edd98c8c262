"""Modes as enums, resolved once at the boundary.

Every choice that changes what a function computes or how it is laid out is a ``str``-valued
enum: pass the member (``Backend.CLARABEL``) or its value (``"clarabel"``). :func:`resolve`
turns either into the member and raises a ``ValueError`` naming the argument and the choices
for anything else, so internals only ever compare enum members.
"""

from __future__ import annotations

import enum
from typing import Any, TypeVar

__all__ = ["Backend", "Gradient", "Layout", "VelocityBound", "resolve"]

E = TypeVar("E", bound=enum.Enum)


class Backend(enum.StrEnum):
    """Projection onto the feasible set C (:mod:`dirigid_jax.projection`)."""

    # Inside jit: the closed form where it applies (no active cone, one half-space per
    # gripper), else Dykstra's projections, Clarabel fallback through a host callback.
    JAX = "jax"
    CLARABEL = "clarabel"  # Clarabel's interior-point SOCP on the host, reached by a callback
    # The closed form or Dykstra's projections, no host callback: NOT_CONVERGED (and the safe
    # command) where "jax" would fall back to Clarabel; the compiled programs can then be
    # stored by JAX's persistent compilation cache and serialized by jax.export, which
    # programs with host callbacks cannot.
    DYKSTRA = "dykstra"


class Gradient(enum.StrEnum):
    """Gradient of the controller objective."""

    AUTODIFF = "autodiff"  # exact, jax.grad
    CENTRAL = "central"  # the paper's numerical central differences (2n evaluations)


class Layout(enum.StrEnum):
    """How the model's formulas are laid out for XLA (same numbers either way)."""

    FUSED = "fused"  # all grippers at once, component-major inside: lowest latency for one twist
    PER_GRIPPER = "per_gripper"  # gripper by gripper on (P,) arrays: fastest under vmap


class VelocityBound(enum.StrEnum):
    """How Eq. 1's velocity bound |qdot| dt <= dq_max applies to several grippers."""

    PER_GRIPPER = "per_gripper"  # each gripper's 6-vector separately (the authors' code)
    JOINT = "joint"  # the stacked 6G-vector of all grippers


def resolve(cls: type[E], value: Any, name: str) -> E:
    """``value`` as a member of ``cls`` (a member or its string value); ValueError otherwise."""
    if isinstance(value, cls):
        return value
    try:
        return cls(value)
    except (ValueError, TypeError):
        choices = ", ".join(repr(m.value) for m in cls)  # type: ignore[attr-defined]
        raise ValueError(f"{name}: expected one of {choices}, got {value!r}") from None
