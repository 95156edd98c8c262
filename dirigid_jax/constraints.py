"""The feasible set C of the new controller (Eq. 1, 10, 12-13; DESIGN §5), built once per step.

C is an intersection of convex sets in the space of stacked twists ``x = qdot`` (6G,):

* the velocity ball ``|x| <= radius`` with ``radius = dq_max / dt`` (Eq. 1: |qdot| dt <= dq_max);
* one collision half-space per gripper (Eq. 10 as a half-space):
  ``l_g + n_g . v_g dt >= l_c``, stored as ``a_h . x <= b_h`` with ``a_h = -n_g`` on v_g and
  ``b_h = (l_g - l_c) / dt``;
* while the stretch ratio exceeds ``gamma_s``, one exact second-order cone per ordered gripper
  pair (Eq. 12-13): ``s_s |v_g| <= u_g^k . v_g``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.geometry import StretchingPairs, stretch_ratio_core, stretching_avoidance_vectors
from dirigid_jax.obstacles import as_primitives, distance_and_normal


@pytree_dataclass
class ConstraintSettings:
    """Constants of the feasible set (all static). Defaults: the paper's rope experiments."""

    dt: float = static_field(default=0.01)  # control step (s)
    dq_max: float = static_field(default=0.002)  # largest |qdot| * dt per step (m)
    l_c: float = static_field(default=0.023)  # minimal gripper-obstacle distance (m)
    gamma_s: float = static_field(default=1.10)  # stretch ratio that activates the cones
    s_s: float = static_field(default=0.4)  # cone: cos angle(v_g, u_g^k) >= s_s

    def __post_init__(self) -> None:
        _checks.setting("dt", self.dt, 0.0, strict=True)
        _checks.setting("dq_max", self.dq_max, 0.0, strict=True)
        _checks.setting("l_c", self.l_c, 0.0)
        _checks.setting("gamma_s", self.gamma_s, 1.0)
        _checks.setting("s_s", self.s_s, 0.0, below=1.0)

    @property
    def radius(self) -> float:
        return self.dq_max / self.dt


@pytree_dataclass
class ConstraintSet:
    """C for one control step. ``x`` is the stacked twist (6G,)."""

    radius: Float[Array, ""]
    halfspace_normal: Float[Array, "H n"]
    halfspace_offset: Float[Array, " H"]
    cone_gripper: Int[Array, " M"]
    cone_axis: Float[Array, "M 3"]
    cone_active: Bool[Array, ""]
    cone_cos: float = static_field(default=0.4)
    num_grippers: int = static_field(default=1)

    @property
    def dim(self) -> int:
        return 6 * self.num_grippers


def build_constraints(
    settings: ConstraintSettings,
    points: Float[Array, "P 3"],
    gripper_pos: Float[Array, "G 3"],
    rest_distances: Float[Array, "P P"],
    pairs: StretchingPairs,
    obstacles: Any = None,
) -> ConstraintSet:
    """Assemble C from the current state (pure, jit-compatible)."""
    num_g = gripper_pos.shape[0]
    n = 6 * num_g
    dtype = points.dtype
    prims = as_primitives(obstacles)
    if prims:
        dist, normal = jax.vmap(lambda x: distance_and_normal(prims, x))(gripper_pos)
        rows = jnp.zeros((num_g, num_g, 6), dtype=dtype)
        rows = rows.at[jnp.arange(num_g), jnp.arange(num_g), :3].set(-normal)
        a = rows.reshape(num_g, n)
        b = (dist - settings.l_c) / settings.dt
    else:
        a = jnp.zeros((0, n), dtype=dtype)
        b = jnp.zeros((0,), dtype=dtype)
    gamma = stretch_ratio_core(points, rest_distances)
    return ConstraintSet(
        radius=jnp.asarray(settings.radius, dtype=dtype),
        halfspace_normal=a,
        halfspace_offset=b,
        cone_gripper=pairs.gripper,
        cone_axis=stretching_avoidance_vectors(points, pairs).astype(dtype),
        cone_active=gamma > settings.gamma_s,
        cone_cos=settings.s_s,
        num_grippers=num_g,
    )


def violations(x: Float[Array, " n"], c: ConstraintSet) -> Float[Array, " K"]:
    """Signed violation of every constraint (<= 0 where satisfied), in velocity units."""
    ball = safe_norm(x) - c.radius
    half = c.halfspace_normal @ x - c.halfspace_offset
    v = x.reshape(c.num_grippers, 6)[c.cone_gripper, :3]  # (M, 3)
    cone = c.cone_cos * safe_norm(v) - jnp.sum(c.cone_axis * v, axis=1)
    cone = jnp.where(c.cone_active, cone, -jnp.inf)
    return jnp.concatenate([ball[None], half, cone])


def max_violation(x: Float[Array, " n"], c: ConstraintSet) -> Float[Array, ""]:
    return jnp.max(violations(x, c))


def active_constraints(
    x: Float[Array, " n"], c: ConstraintSet, tol: float = 1e-7
) -> Bool[Array, " K"]:
    """Which constraints hold with equality (within ``tol``): ball, half-spaces, cones."""
    return violations(x, c) > -tol
