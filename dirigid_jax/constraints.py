"""The feasible set C of the new controller (Eq. 1, 10, 12-13), built once per control step.

C is an intersection of convex sets in the space of stacked twists ``x = qdot`` (6G,):

* the velocity bound of Eq. 1, ``|qdot_g| dt <= dq_max``: by default one ball of radius
  ``dq_max / dt`` per gripper's 6-vector (the authors' code), or one ball over the stacked
  twist (:attr:`VelocityBound.JOINT`);
* one collision half-space per gripper (Eq. 10 as a half-space):
  ``l_g + n_g . v_g dt >= l_c``, stored as ``a_h . x <= b_h`` with ``a_h = -n_g`` on v_g and
  ``b_h = (l_g - l_c) / dt``; ``l_g`` and ``n_g`` are the distance from the gripper centre to the
  nearest obstacle surface and the outward normal there;
* while the stretch ratio exceeds ``gamma_s``, one exact second-order cone per ordered gripper
  pair (Eq. 12-13): ``s_s |v_g| <= u_g^k . v_g``.

Every function here is pure and jit/vmap-compatible.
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
from dirigid_jax.options import VelocityBound, resolve

__all__ = [
    "ConstraintSet",
    "ConstraintSettings",
    "active_constraints",
    "build_constraints",
    "build_constraints_core",
    "constraint_names",
    "max_violation",
    "velocity_norms",
    "violations",
]


@pytree_dataclass
class ConstraintSettings:
    """Constants of the feasible set (all static). Defaults: the paper's rope experiments.

    Attributes:
        dt: control step (s), > 0.
        dq_max: largest gripper motion per step (m), > 0; the speed bound is ``dq_max / dt``.
        l_c: minimal gripper-obstacle distance (m), >= 0.
        gamma_s: stretch ratio above which the stretching cones are imposed, >= 1.
        s_s: cone parameter, ``cos angle(v_g, u_g^k) >= s_s``, in [0, 1).
        velocity_bound: :class:`VelocityBound` (``"per_gripper"`` default, or ``"joint"``).
    """

    dt: float = static_field(default=0.01)
    dq_max: float = static_field(default=0.002)
    l_c: float = static_field(default=0.023)
    gamma_s: float = static_field(default=1.10)
    s_s: float = static_field(default=0.4)
    velocity_bound: VelocityBound = static_field(default=VelocityBound.PER_GRIPPER)

    def __post_init__(self) -> None:
        for name, minimum, strict, below in (
            ("dt", 0.0, True, None),
            ("dq_max", 0.0, True, None),
            ("l_c", 0.0, False, None),
            ("gamma_s", 1.0, False, None),
            ("s_s", 0.0, False, 1.0),
        ):
            v = _checks.setting(name, getattr(self, name), minimum, strict=strict, below=below)
            object.__setattr__(self, name, v)
        object.__setattr__(
            self, "velocity_bound", resolve(VelocityBound, self.velocity_bound, "velocity_bound")
        )

    @property
    def radius(self) -> float:
        """The speed bound ``dq_max / dt`` (m/s, applied to the 6-vector norm)."""
        return self.dq_max / self.dt


@pytree_dataclass
class ConstraintSet:
    """C for one control step. ``x`` is the stacked twist (6G,).

    ``radius`` bounds each gripper's 6-vector (``bound = PER_GRIPPER``) or the whole stacked
    vector (``JOINT``); ``halfspace_*`` hold ``a . x <= b`` rows; the cones ``s |v_g| <= u . v_g``
    apply only while ``cone_active``.
    """

    radius: Float[Array, ""]
    halfspace_normal: Float[Array, "H n"]
    halfspace_offset: Float[Array, " H"]
    cone_gripper: Int[Array, " M"]
    cone_axis: Float[Array, "M 3"]
    cone_active: Bool[Array, ""]
    cone_cos: float = static_field(default=0.4)
    num_grippers: int = static_field(default=1)
    bound: VelocityBound = static_field(default=VelocityBound.PER_GRIPPER)

    @property
    def dim(self) -> int:
        return 6 * self.num_grippers

    @property
    def num_balls(self) -> int:
        return self.num_grippers if self.bound is VelocityBound.PER_GRIPPER else 1


def build_constraints(
    settings: ConstraintSettings,
    points: Float[Array, "P 3"],
    gripper_pos: Float[Array, "G 3"],
    rest_distances: Float[Array, "P P"],
    pairs: StretchingPairs,
    obstacles: Any = None,
    gamma: Float[Array, ""] | None = None,
) -> ConstraintSet:
    """Assemble C from the current state (pure, jit-compatible), in the dtype of ``points``.

    ``obstacles`` are the surfaces the grippers must keep ``l_c`` from; ``gamma`` (the stretch
    ratio, Eq. 11) is computed from ``points`` when not given. One compiled program, also when
    called outside ``jit`` (inside a traced function it is inlined).
    """
    return _build_constraints_jit(
        settings, points, gripper_pos, rest_distances, pairs, as_primitives(obstacles), gamma
    )


def build_constraints_core(
    settings: ConstraintSettings,
    points: Float[Array, "P 3"],
    gripper_pos: Float[Array, "G 3"],
    rest_distances: Float[Array, "P P"],
    pairs: StretchingPairs,
    obstacles: Any = None,
    gamma: Float[Array, ""] | None = None,
    stretched: Bool[Array, ""] | None = None,
) -> ConstraintSet:
    """:func:`build_constraints` without its own ``jit``: the form the controllers trace.

    ``stretched``, where given, is ``gamma > gamma_s`` decided by the caller (the controller's
    float32 screen, :func:`~dirigid_jax.geometry.stretch_exceeds_core`); ``gamma`` is then
    not needed."""
    num_g = gripper_pos.shape[0]
    n = 6 * num_g
    dtype = points.dtype
    prims = as_primitives(obstacles)
    if prims:
        dist, normal = jax.vmap(lambda x: distance_and_normal(prims, x))(gripper_pos.astype(dtype))
        rows = jnp.zeros((num_g, num_g, 6), dtype=dtype)
        rows = rows.at[jnp.arange(num_g), jnp.arange(num_g), :3].set(-normal.astype(dtype))
        a = rows.reshape(num_g, n)
        b = ((dist - settings.l_c) / settings.dt).astype(dtype)
    else:
        a = jnp.zeros((0, n), dtype=dtype)
        b = jnp.zeros((0,), dtype=dtype)
    if stretched is None:
        if gamma is None:
            gamma = stretch_ratio_core(points, rest_distances)
        stretched = gamma > settings.gamma_s
    return ConstraintSet(
        radius=jnp.asarray(settings.radius, dtype=dtype),
        halfspace_normal=a,
        halfspace_offset=b,
        cone_gripper=pairs.gripper,
        cone_axis=stretching_avoidance_vectors(points, pairs).astype(dtype),
        cone_active=jnp.asarray(stretched),
        cone_cos=settings.s_s,
        num_grippers=num_g,
        bound=settings.velocity_bound,
    )


# Eagerly, the stretch ratio's row-block loop (a ``lax.map`` over a fresh closure) would be
# traced and compiled again on every call: ~0.3 s per call for a 39-point rope, measured.
_build_constraints_jit = jax.jit(build_constraints_core)


def velocity_norms(x: Float[Array, " n"], c: ConstraintSet) -> Float[Array, " B"]:
    """Norms the velocity bound applies to: one per gripper (PER_GRIPPER) or one (JOINT)."""
    if c.bound is VelocityBound.PER_GRIPPER:
        return safe_norm(x.reshape(c.num_grippers, 6))
    return safe_norm(x)[None]


def violations(x: Float[Array, " n"], c: ConstraintSet) -> Float[Array, " K"]:
    """Signed violation of every constraint (<= 0 where satisfied), in velocity units.

    Order: velocity balls (G or 1), collision half-spaces (H), stretching cones (M; -inf while
    inactive). :func:`constraint_names` labels them.
    """
    ball = velocity_norms(x, c) - c.radius
    half = c.halfspace_normal @ x - c.halfspace_offset
    v = x.reshape(c.num_grippers, 6)[c.cone_gripper, :3]  # (M, 3)
    cone = c.cone_cos * safe_norm(v) - jnp.sum(c.cone_axis * v, axis=1)
    cone = jnp.where(c.cone_active, cone, -jnp.inf)
    return jnp.concatenate([ball, half, cone])


def constraint_names(c: ConstraintSet) -> list[str]:
    """Labels of the entries of :func:`violations` (e.g. ``"ball[0]"``, ``"collision[1]"``)."""
    balls = [f"ball[{g}]" for g in range(c.num_balls)]
    halves = [f"collision[{h}]" for h in range(c.halfspace_normal.shape[0])]
    cones = [f"cone[{m}]" for m in range(c.cone_gripper.shape[0])]
    return balls + halves + cones


def max_violation(x: Float[Array, " n"], c: ConstraintSet) -> Float[Array, ""]:
    """The largest entry of :func:`violations` (<= 0: ``x`` lies in C)."""
    return jnp.max(violations(x, c))


def active_constraints(
    x: Float[Array, " n"], c: ConstraintSet, tol: float = 1e-7
) -> Bool[Array, " K"]:
    """Which constraints hold with equality (within ``tol``), in the order of :func:`violations`."""
    return violations(x, c) > -tol
