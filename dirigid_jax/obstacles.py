"""Obstacles as signed distance fields: primitives, unions, exact ray entries, outward normals.

Each primitive is a frozen pytree with three pure methods for a single query point:

* ``sdf(x)``: signed distance, negative inside (the solid).
* ``ray_entry(p, delta)``: ``(hit, t)`` for the segment ``p + t * delta``, ``t`` in [0, 1): the
  exact fraction at which a segment starting *outside* first enters the solid. ``hit`` is False
  when it does not (``t`` is then 1).
* ``outward_normal(x)``: the outward unit normal, the normalised gradient of ``sdf``, in closed
  form for every primitive (equal to ``safe_normalize(jax.grad(sdf))`` with JAX's conventions at
  kinks: |s| has slope +1 at 0, tied maxima share their gradient equally; the tests compare the
  two). Closed form matters for speed: the autodiff normal made every derivative of Eq. 9 a
  second derivative of the SDF.

Everything is written with safe norms and double-``where`` guards so that values *and* gradients
stay finite for zero-length segments, points at a centre, and tangent rays.

:func:`union` groups primitives. :func:`distance_and_normal` and :func:`project_onto_obstacles`
(Eq. 9 of the paper) accept a primitive, a :class:`Union`, a sequence of primitives, or ``None``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol
from typing import Union as TypingUnion

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm, safe_normalize, safe_sqrt
from dirigid_jax._pytree import is_concrete, is_host_value, pytree_dataclass

__all__ = [
    "NEAR_MIN_CAPACITY",
    "Box",
    "Capsule",
    "Cylinder",
    "NearPoints",
    "Obstacle",
    "Plane",
    "Sphere",
    "Union",
    "as_primitives",
    "component_point_terms",
    "distance_and_normal",
    "from_description",
    "near_capacities",
    "near_points",
    "point_terms",
    "project_component_velocities",
    "project_given",
    "project_given_planes",
    "project_onto_obstacles",
    "project_velocities",
    "to_description",
    "union",
]

Vec3 = Float[Array, "3"]
Scalar = Float[Array, ""]

# Entries closer than this to the start of a ray (in units of the segment fraction) are treated
# as starting on the surface; it only guards divisions, it never moves a hit.
_TINY = 1e-30


def _safe_div(a: Scalar, b: Scalar) -> Scalar:
    ok = jnp.abs(b) > _TINY
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), jnp.inf)


def _sphere_entry(m: Vec3, delta: Vec3, radius: Scalar) -> tuple[Bool[Array, ""], Scalar]:
    """Entry of p + t*delta into the ball |x - c| <= r, with m = p - c, for p outside the ball."""
    b = jnp.dot(m, delta)
    c = jnp.dot(m, m) - radius**2
    a = jnp.dot(delta, delta)
    disc = b * b - a * c
    hit = (c > 0) & (b < 0) & (disc > 0)
    # Stable root: t = c / (-b + sqrt(disc)) (the smaller root, no division by a).
    t = _safe_div(c, -b + safe_sqrt(disc))
    return hit & (t < 1.0), jnp.where(hit, t, 1.0)


def _cylinder_side_entry(
    m: Vec3, delta: Vec3, axis: Vec3, radius: Scalar, s_min: Scalar, s_max: Scalar
) -> tuple[Bool[Array, ""], Scalar]:
    """Entry through the curved side of {|x_perp| <= r, s_min <= s <= s_max}, m = p - origin."""
    m_perp = m - jnp.dot(m, axis) * axis
    d_perp = delta - jnp.dot(delta, axis) * axis
    # Same algebra as the sphere, on the components perpendicular to the axis.
    hit, t = _sphere_entry(m_perp, d_perp, radius)
    s = jnp.dot(m + t * delta, axis)
    hit = hit & (s >= s_min) & (s <= s_max)
    return hit, jnp.where(hit, t, 1.0)


def _as3(name: str, x: Any) -> Any:
    """A 3-vector: host values become JAX arrays; concrete values are checked (finite)."""
    return _checks.array(name, x, (3,), convert=is_host_value(x))


def _as_scalar(name: str, x: Any) -> Any:
    """A positive scalar (radius, half length): checked when concrete, also as a JAX array."""
    return _checks.scalar(name, x, minimum=0.0, strict=True, convert=is_host_value(x))


class Obstacle(Protocol):
    def sdf(self, x: Vec3) -> Scalar: ...

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]: ...

    def outward_normal(self, x: Vec3) -> Vec3: ...


class _Primitive:
    """Shared method: the outward normal as the normalised SDF gradient (by autodiff; every
    primitive overrides it in closed form, and the tests use this one as the reference)."""

    def sdf(self, x: Vec3) -> Scalar:  # pragma: no cover - overridden
        raise NotImplementedError

    def outward_normal(self, x: Vec3) -> Vec3:
        return self.autodiff_normal(x)

    def autodiff_normal(self, x: Vec3) -> Vec3:
        """``safe_normalize(jax.grad(sdf)(x))``: the reference for the closed forms."""
        return safe_normalize(jax.grad(self.sdf)(x))


def _sign(s: Array) -> Array:
    """d|s|/ds as JAX defines it: +1 at s = 0."""
    return jnp.where(s >= 0, 1.0, -1.0).astype(s.dtype)


def _kink_normal(d0: Scalar, d1: Scalar, g0: Vec3, g1: Vec3) -> Vec3:
    """Normalised gradient of ``min(max(d0, d1), 0) + |max((d0, d1), 0)|`` given the gradients
    g0, g1 of d0, d1 (the cylinder's distance; outside: the excess-weighted sum, inside: the
    larger one's, half each at a tie)."""
    outside = (d0 > 0) | (d1 > 0)
    g_out = jnp.maximum(d0, 0.0) * g0 + jnp.maximum(d1, 0.0) * g1
    w0 = jnp.where(d0 > d1, 1.0, jnp.where(d0 == d1, 0.5, 0.0)).astype(d0.dtype)
    g_in = w0 * g0 + (1.0 - w0) * g1
    return safe_normalize(jnp.where(outside, g_out, g_in))


@pytree_dataclass
class Sphere(_Primitive):
    """Solid ball of ``radius`` around ``center``."""

    center: Vec3
    radius: Scalar

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _as3("Sphere.center", self.center))
        object.__setattr__(self, "radius", _as_scalar("Sphere.radius", self.radius))

    def sdf(self, x: Vec3) -> Scalar:
        return safe_norm(x - self.center) - self.radius

    def outward_normal(self, x: Vec3) -> Vec3:
        return safe_normalize(x - self.center)

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        return _sphere_entry(p - self.center, delta, self.radius)


@pytree_dataclass
class Plane(_Primitive):
    """Half-space below the plane through ``point``; ``normal`` points out of the solid."""

    point: Vec3
    normal: Vec3

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _as3("Plane.point", self.point))
        n = _as3("Plane.normal", self.normal)
        if is_concrete(n):
            nn = np.asarray(n, dtype=float)
            length = float(np.linalg.norm(nn))
            if length < 1e-12:
                raise ValueError("Plane.normal: expected a non-zero 3-vector")
            n = jnp.asarray(nn / length, dtype=jnp.asarray(n).dtype)
        object.__setattr__(self, "normal", n)

    def sdf(self, x: Vec3) -> Scalar:
        return jnp.dot(x - self.point, self.normal)

    def outward_normal(self, x: Vec3) -> Vec3:
        return self.normal

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        s0 = self.sdf(p)
        rate = jnp.dot(delta, self.normal)
        t = _safe_div(s0, -rate)
        hit = (s0 > 0) & (rate < 0) & (t < 1.0)
        return hit, jnp.where(hit, t, 1.0)


@pytree_dataclass
class Capsule(_Primitive):
    """Points within ``radius`` of the segment from ``a`` to ``b``."""

    a: Vec3
    b: Vec3
    radius: Scalar

    def __post_init__(self) -> None:
        object.__setattr__(self, "a", _as3("Capsule.a", self.a))
        object.__setattr__(self, "b", _as3("Capsule.b", self.b))
        object.__setattr__(self, "radius", _as_scalar("Capsule.radius", self.radius))

    def sdf(self, x: Vec3) -> Scalar:
        w = self.b - self.a
        ww = jnp.dot(w, w)
        s = jnp.clip(
            jnp.where(ww > 0, jnp.dot(x - self.a, w) / jnp.where(ww > 0, ww, 1.0), 0.0), 0.0, 1.0
        )
        return safe_norm(x - (self.a + s * w)) - self.radius

    def outward_normal(self, x: Vec3) -> Vec3:
        # From the closest point of the segment (the clamp's own derivative is orthogonal).
        w = self.b - self.a
        ww = jnp.dot(w, w)
        s = jnp.clip(
            jnp.where(ww > 0, jnp.dot(x - self.a, w) / jnp.where(ww > 0, ww, 1.0), 0.0), 0.0, 1.0
        )
        return safe_normalize(x - (self.a + s * w))

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        w = self.b - self.a
        length = safe_norm(w)
        axis = safe_normalize(w)
        hits = []
        ts = []
        h, t = _cylinder_side_entry(p - self.a, delta, axis, self.radius, 0.0, length)
        hits.append(h & (length > 0))
        ts.append(t)
        for end in (self.a, self.b):
            h, t = _sphere_entry(p - end, delta, self.radius)
            hits.append(h)
            ts.append(t)
        return _first(hits, ts)


@pytree_dataclass
class Cylinder(_Primitive):
    """Finite solid cylinder with flat caps: ``|axial| <= half_length``, ``radial <= radius``."""

    center: Vec3
    axis: Vec3
    radius: Scalar
    half_length: Scalar

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _as3("Cylinder.center", self.center))
        axis = _as3("Cylinder.axis", self.axis)
        if is_concrete(axis):
            an = np.asarray(axis, dtype=float)
            length = float(np.linalg.norm(an))
            if length < 1e-12:
                raise ValueError("Cylinder.axis: expected a non-zero 3-vector")
            axis = jnp.asarray(an / length, dtype=jnp.asarray(axis).dtype)
        object.__setattr__(self, "axis", axis)
        object.__setattr__(self, "radius", _as_scalar("Cylinder.radius", self.radius))
        object.__setattr__(
            self, "half_length", _as_scalar("Cylinder.half_length", self.half_length)
        )

    def sdf(self, x: Vec3) -> Scalar:
        m = x - self.center
        s = jnp.dot(m, self.axis)
        rho = safe_norm(m - s * self.axis)
        d = jnp.stack([rho - self.radius, jnp.abs(s) - self.half_length])
        return jnp.minimum(jnp.max(d), 0.0) + safe_norm(jnp.maximum(d, 0.0))

    def outward_normal(self, x: Vec3) -> Vec3:
        m = x - self.center
        s = jnp.dot(m, self.axis)
        radial = m - s * self.axis
        d0 = safe_norm(radial) - self.radius
        d1 = jnp.abs(s) - self.half_length
        return _kink_normal(d0, d1, safe_normalize(radial), _sign(s) * self.axis)

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        m = p - self.center
        h_side, t_side = _cylinder_side_entry(
            m, delta, self.axis, self.radius, -self.half_length, self.half_length
        )
        hits = [h_side]
        ts = [t_side]
        s0 = jnp.dot(m, self.axis)
        rate = jnp.dot(delta, self.axis)
        for sign in (1.0, -1.0):
            # Cap plane sign*s = half_length, entered from sign*s > half_length.
            above = sign * s0 - self.half_length
            t = _safe_div(above, -sign * rate)
            at = m + jnp.where(jnp.isfinite(t), t, 0.0) * delta
            radial = safe_norm(at - jnp.dot(at, self.axis) * self.axis)
            h = (above > 0) & (sign * rate < 0) & (t < 1.0) & (radial <= self.radius)
            hits.append(h)
            ts.append(jnp.where(h, t, 1.0))
        return _first(hits, ts)


@pytree_dataclass
class Box(_Primitive):
    """Oriented box: ``center``, ``half_extents`` along the columns of ``rotation``."""

    center: Vec3
    half_extents: Vec3
    rotation: Float[Array, "3 3"] = None  # type: ignore[assignment]  # None -> identity

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _as3("Box.center", self.center))
        he = _as3("Box.half_extents", self.half_extents)
        if is_concrete(he) and not bool(np.all(np.asarray(he) > 0)):
            raise ValueError("Box.half_extents: expected three positive numbers")
        object.__setattr__(self, "half_extents", he)
        rotation = self.rotation
        if rotation is None:
            rotation = np.eye(3)
        rotation = _checks.array("Box.rotation", rotation, (3, 3), convert=is_host_value(rotation))
        _checks.rotations("Box.rotation", rotation)
        object.__setattr__(self, "rotation", rotation)

    def sdf(self, x: Vec3) -> Scalar:
        local = self.rotation.T @ (x - self.center)
        q = jnp.abs(local) - self.half_extents
        return safe_norm(jnp.maximum(q, 0.0)) + jnp.minimum(jnp.max(q), 0.0)

    def outward_normal(self, x: Vec3) -> Vec3:
        local = self.rotation.T @ (x - self.center)
        q = jnp.abs(local) - self.half_extents
        top = q == jnp.max(q)
        g_in = top / jnp.sum(top)  # the largest q's axis (shared equally at a tie)
        g = jnp.where(jnp.any(q > 0), jnp.maximum(q, 0.0), g_in.astype(q.dtype))
        return safe_normalize(self.rotation @ (g * _sign(local)))

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        lp = self.rotation.T @ (p - self.center)
        ld = self.rotation.T @ delta
        moving = jnp.abs(ld) > _TINY
        inv = 1.0 / jnp.where(moving, ld, 1.0)
        t1 = (-self.half_extents - lp) * inv
        t2 = (self.half_extents - lp) * inv
        inside_slab = jnp.abs(lp) <= self.half_extents
        t_near = jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside_slab, -jnp.inf, jnp.inf))
        t_far = jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside_slab, jnp.inf, -jnp.inf))
        enter = jnp.max(t_near)
        leave = jnp.min(t_far)
        outside = self.sdf(p) > 0
        hit = outside & (enter <= leave) & (enter >= 0.0) & (enter < 1.0)
        return hit, jnp.where(hit, enter, 1.0)


Primitive = TypingUnion[Sphere, Plane, Capsule, Cylinder, Box]
_PRIMITIVE_TYPES = (Sphere, Plane, Capsule, Cylinder, Box)


@pytree_dataclass
class Union(_Primitive):
    """Union of primitives (solid where any of them is)."""

    primitives: tuple[Primitive, ...]

    def __post_init__(self) -> None:
        prims = self.primitives
        if not isinstance(prims, (list, tuple)):
            raise ValueError(
                f"Union.primitives: expected a tuple of primitives, got {type(prims).__name__}"
            )
        flat: list[Any] = []
        for k, p in enumerate(prims):
            if isinstance(p, Union):
                flat.extend(p.primitives)
            elif isinstance(p, _PRIMITIVE_TYPES):
                flat.append(p)
            else:
                raise ValueError(
                    f"Union.primitives[{k}]: expected a Sphere, Plane, Box, Capsule, Cylinder or "
                    f"Union, got {type(p).__name__}"
                )
        if not flat:
            raise ValueError("Union.primitives: expected at least one primitive")
        object.__setattr__(self, "primitives", tuple(flat))

    def sdf(self, x: Vec3) -> Scalar:
        return jnp.min(jnp.stack([p.sdf(x) for p in self.primitives]))

    def outward_normal(self, x: Vec3) -> Vec3:
        return distance_and_normal(self, x)[1]

    def ray_entry(self, p: Vec3, delta: Vec3) -> tuple[Bool[Array, ""], Scalar]:
        hits, ts = zip(*[q.ray_entry(p, delta) for q in self.primitives], strict=True)
        return _first(list(hits), list(ts))


def union(*primitives: Primitive | Union) -> Union:
    """The union of the given primitives (unions are flattened)."""
    if not primitives:
        raise ValueError("union: expected at least one primitive")
    return Union(tuple(primitives))


ObstacleSet = TypingUnion[Primitive, Union, Sequence[Primitive], None]


def as_primitives(obstacles: Any) -> tuple[Primitive, ...]:
    """Normalise ``None`` / a primitive / a :class:`Union` / a sequence into a tuple of primitives."""
    if obstacles is None:
        return ()
    if isinstance(obstacles, Union):
        return tuple(obstacles.primitives)
    if isinstance(obstacles, (list, tuple)):
        out: list[Any] = []
        for o in obstacles:
            out.extend(as_primitives(o))
        return tuple(out)
    if isinstance(obstacles, _PRIMITIVE_TYPES):
        return (obstacles,)
    raise ValueError(
        "obstacles: expected None, a primitive (Sphere, Plane, Box, Capsule, Cylinder), a Union or "
        f"a sequence of them, got {type(obstacles).__name__}"
    )


def _first(hits: list[Any], ts: list[Any]) -> tuple[Bool[Array, ""], Scalar]:
    h = jnp.stack(hits)
    t = jnp.where(h, jnp.stack(ts), 1.0)
    return jnp.any(h), jnp.min(t)


def _runs(prims: tuple[Primitive, ...]) -> list[tuple[Any, bool]]:
    """The primitives in order, each run of consecutive primitives of one type stacked into one
    batched primitive (leaves with a leading axis): ``(primitive, batched)`` pairs. Eq. 9 then
    evaluates a run by one ``vmap`` instead of one copy of its operations per primitive -- for a
    few hundred points the number of operations, not the arithmetic, bounds XLA on the CPU."""
    out: list[tuple[Any, bool]] = []
    i = 0
    while i < len(prims):
        j = i + 1
        while j < len(prims) and type(prims[j]) is type(prims[i]):
            j += 1
        if j - i == 1:
            out.append((prims[i], False))
        else:
            out.append((jax.tree.map(lambda *xs: jnp.stack(xs), *prims[i:j]), True))
        i = j
    return out


def _each(runs: list[tuple[Any, bool]], fn: Any) -> Any:
    """``fn(primitive)`` for every primitive of :func:`_runs`, stacked along a new first axis in
    the primitives' order (``fn`` may return a tuple of arrays)."""
    parts = [
        jax.vmap(fn)(q) if batched else jax.tree.map(lambda a: a[None], fn(q))
        for q, batched in runs
    ]
    if len(parts) == 1:
        return parts[0]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)


def _pick(values: Array, k: Any) -> Array:
    """``values[k]`` along the first axis of a small stack (one entry per primitive), as a
    masked sum: under ``vmap`` and reverse mode an elementwise select rather than a gather and
    its scatter-add, which made the gradient of Eq. 9 7x dearer than its value on the CPU."""
    if values.shape[0] == 1:
        return values[0]
    sel = (jnp.arange(values.shape[0]) == k).reshape((-1,) + (1,) * (values.ndim - 1))
    if values.dtype == jnp.bool_:
        return jnp.any(sel & values, axis=0)
    return jnp.sum(jnp.where(sel, values, jnp.zeros((), values.dtype)), axis=0)


def distance_and_normal(obstacles: Any, x: Vec3) -> tuple[Scalar, Vec3]:
    """Signed distance to the nearest primitive and its outward normal at ``x`` (one point)."""
    prims = as_primitives(obstacles)
    if not prims:
        return jnp.asarray(jnp.inf, dtype=x.dtype), jnp.zeros_like(x)
    runs = _runs(prims)
    d = _each(runs, lambda q: q.sdf(x))
    n = _each(runs, lambda q: q.outward_normal(x))
    k = jnp.argmin(d)
    return _pick(d, k), _pick(n, k)


def point_terms(prims: tuple[Primitive, ...], p: Vec3) -> tuple[Bool[Array, ""], Vec3]:
    """The velocity-independent half of Eq. 9 for one point: whether it is on or inside the
    union (its SDF, the minimum over primitives, is <= 0) and the union's outward normal there.
    Batched scoring computes it once per control step instead of once per candidate."""
    inside, n_in, _ = _point_terms_sdf(prims, p)
    return inside, n_in


def _point_terms_sdf(prims: tuple[Primitive, ...], p: Vec3) -> tuple[Any, Vec3, Scalar]:
    runs = _runs(prims)
    sdfs = _each(runs, lambda q: q.sdf(p))
    k_in = jnp.argmin(sdfs)
    n_in = _pick(_each(runs, lambda q: q.outward_normal(p)), k_in)
    sdf = _pick(sdfs, k_in)
    return sdf <= 0.0, n_in, sdf


def project_given(
    prims: tuple[Primitive, ...], p: Vec3, v: Vec3, dt: Scalar, inside: Any, n_in: Vec3
) -> Vec3:
    """Eq. 9 for one point given its :func:`point_terms`: slide the part of the predicted step
    beyond the entry point. A point on or inside the union uses the normal ``n_in`` and
    lambda = 0 when moving inward; a point outside uses the earliest exact ray entry over the
    primitives and the normal at that entry point."""
    delta = v * dt
    runs = _runs(prims)
    ray_hits, ray_ts = _each(runs, lambda q: q.ray_entry(p, delta))
    ts = jnp.where(ray_hits, ray_ts, jnp.inf)
    k_ray = jnp.argmin(ts)
    hit_ray = _pick(ray_hits, k_ray)
    lam_ray = jnp.where(hit_ray, _pick(ts, k_ray), 1.0)
    entry = p + lam_ray * delta
    n_ray = _pick(_each(runs, lambda q: q.outward_normal(entry)), k_ray)
    hit = jnp.where(inside, jnp.dot(v, n_in) < 0.0, hit_ray)
    lam = jnp.where(inside, 0.0, lam_ray)
    n = jnp.where(inside, n_in, n_ray)
    projected = v - (1.0 - lam) * jnp.dot(n, v) * n
    return jnp.where(hit, projected, v)


def project_given_planes(
    planes: tuple[Plane, ...],
    p_t: Float[Array, "3 K"],
    v_t: Float[Array, "3 *C K"],
    dt: Scalar,
    inside: Bool[Array, " K"],
    n_in_t: Float[Array, "3 K"],
) -> list[Array]:
    """:func:`project_given` for a union of half-spaces (:class:`Plane` only), on component
    arrays: the points ``p_t`` (3, K) and their terms (``inside`` (K,), ``n_in_t`` (3, K)), the
    velocities ``v_t`` (3, ..., K) with any axes (candidates) before the points'. Returns the
    three projected components, each of ``v_t[0]``'s shape. The same operations as
    :func:`project_given` (the earliest entry over the planes, the first plane on ties), written
    elementwise: XLA's CPU code runs them as vector loops, where the general path's vmapped dot
    products become scalar ones. Batched scoring of a cloth 30 x 50 lying on a table (every
    point near it), 256 candidates, alternated against the vmapped form in one process: the
    chunk 0.43x as long, rope 39 0.81-0.83x, the same objectives to the bit (stop 42)."""
    lead = (1,) * (v_t.ndim - 2)  # the per-point arrays, broadcast over the candidate axes
    p_t = p_t.reshape((3, *lead, p_t.shape[-1]))
    n_in_t = n_in_t.reshape((3, *lead, n_in_t.shape[-1]))
    inside = inside.reshape((*lead, inside.shape[-1]))
    delta = [v_t[k] * dt for k in range(3)]
    best_t = None
    best_n: list[Any] = [planes[0].normal[k] for k in range(3)]
    for q in planes:
        n = q.normal
        s0 = (p_t[0] - q.point[0]) * n[0] + (p_t[1] - q.point[1]) * n[1]
        s0 = s0 + (p_t[2] - q.point[2]) * n[2]  # sdf(p), (K,)
        rate = delta[0] * n[0] + delta[1] * n[1] + delta[2] * n[2]  # dot(delta, n)
        t = _safe_div(s0, -rate)
        hit = (s0 > 0) & (rate < 0) & (t < 1.0)
        t = jnp.where(hit, t, jnp.inf)
        if best_t is None:
            best_t = t
        else:  # strictly earlier only: ties keep the first plane, as argmin does
            earlier = t < best_t
            best_t = jnp.where(earlier, t, best_t)
            best_n = [jnp.where(earlier, n[k], best_n[k]) for k in range(3)]
    assert best_t is not None
    hit_ray = best_t < jnp.inf
    lam_ray = jnp.where(hit_ray, best_t, 1.0)
    n_in_v = v_t[0] * n_in_t[0] + v_t[1] * n_in_t[1] + v_t[2] * n_in_t[2]
    hit = jnp.where(inside, n_in_v < 0.0, hit_ray)
    lam = jnp.where(inside, 0.0, lam_ray)
    nvec = [jnp.where(inside, n_in_t[k], best_n[k]) for k in range(3)]
    ndv = nvec[0] * v_t[0] + nvec[1] * v_t[1] + nvec[2] * v_t[2]
    scale = (1.0 - lam) * ndv
    return [jnp.where(hit, v_t[k] - scale * nvec[k], v_t[k]) for k in range(3)]


def _project_one(prims: tuple[Primitive, ...], p: Vec3, v: Vec3, dt: Scalar) -> Vec3:
    """Eq. 9 for one point (:func:`point_terms`, then :func:`project_given`)."""
    inside, n_in = point_terms(prims, p)
    return project_given(prims, p, v, dt, inside, n_in)


def project_velocities(
    points: Float[Array, "P 3"], pdot: Float[Array, "P 3"], obstacles: Any, dt: Any
) -> Float[Array, "P 3"]:
    """Eq. 9 on all points (no validation; for use inside jitted code)."""
    prims = as_primitives(obstacles)
    if not prims:
        return pdot
    return jax.vmap(_project_one, in_axes=(None, 0, 0, None))(prims, points, pdot, dt)


def component_point_terms(
    points_t: Float[Array, "3 P"], obstacles: Any
) -> tuple[Bool[Array, " P"], Float[Array, "3 P"], Float[Array, " P"]]:
    """:func:`point_terms` of every point, component-major, and the union's signed distance:
    whether each point is on or inside the union, the outward normal there and the SDF, (P,),
    (3, P) and (P,). They depend on the points only, so a caller evaluating many velocities at
    one state computes them once."""
    prims = as_primitives(obstacles)
    return jax.vmap(_point_terms_sdf, in_axes=(None, 1), out_axes=(0, 1, 0))(prims, points_t)


# The smallest capacity of a compacted set of points near an obstacle (:func:`near_points`).
NEAR_MIN_CAPACITY = 32


def near_capacities(num_points: int) -> tuple[int, ...]:
    """The capacities of :func:`near_points`'s compacted sets for an object of ``num_points``
    points (static): one, the largest power of two up to a quarter of the points, from
    ``4 * NEAR_MIN_CAPACITY`` points on (none for a rope of 29 or 39; 64 for a 20 x 20 cloth,
    256 for 30 x 50). Each capacity is one more branch of Eq. 9, its derivatives included, in
    a controller's program: in the cloth task scenes a second level (P / 16) made the calls
    0.70x as long again but added 5 s to the first call's compile (docs/models.md)."""
    if num_points < 4 * NEAR_MIN_CAPACITY:
        return ()
    return (1 << ((num_points // 4).bit_length() - 1),)


def _may_reach(sdf: Array, reach: Array) -> Array:
    """The near test of :func:`near_points` (and of the scoring's near list): a signed distance
    within the reach bound, with a relative margin of 1e-3 and 1e-9 m for rounding."""
    return sdf <= reach * (1.0 + 1e-3) + 1e-9


@pytree_dataclass
class NearPoints:
    """The points that may reach an obstacle within one step, compacted (:func:`near_points`).

    Attributes:
        count: int32 scalar, how many points may reach an obstacle.
        level: int32 scalar. 0: no point can reach an obstacle, Eq. 9 changes nothing; ``j`` in
            1..L: every such point is among the ``index[j - 1]``; L + 1: more than the largest
            capacity, Eq. 9 runs on all points.
        index: per capacity K_j, (K_j,) int32 point indices in ascending order, the near points
            first, then padded with P (an index past the end: read clamped, written never).
        points_t: per capacity, the (3, K_j) columns of those points.
        terms: per capacity, their :func:`component_point_terms` (inside (K_j,), normal
            (3, K_j), sdf (K_j,)).
    """

    count: Array
    level: Array
    index: tuple[Array, ...]
    points_t: tuple[Array, ...]
    terms: tuple[tuple[Array, Array, Array], ...]


def near_points(
    points_t: Float[Array, "3 P"], terms: tuple[Any, ...], reach: Float[Array, " P"]
) -> NearPoints:
    """Which points may reach an obstacle within one step, compacted for Eq. 9 (pure).

    ``terms``: the points' :func:`component_point_terms`; ``reach`` (m): a bound of each
    point's displacement over the step (:func:`dirigid_jax.models.reach_bound` times dt). A
    point whose signed distance exceeds its reach (with a relative margin of 1e-3 and 1e-9 m)
    cannot enter an obstacle in the step, and Eq. 9 leaves its velocity unchanged; the others
    are gathered into the smallest capacity of :func:`near_capacities` that holds them all.
    """
    num_p = points_t.shape[1]
    near = _may_reach(terms[2], reach)
    count = jnp.sum(near.astype(jnp.int32))
    caps = near_capacities(num_p)
    level = jnp.where(count == 0, 0, 1 + sum((count > k).astype(jnp.int32) for k in caps))
    if not caps:
        return NearPoints(
            count=count, level=level.astype(jnp.int32), index=(), points_t=(), terms=()
        )
    first = jnp.nonzero(near, size=caps[-1], fill_value=num_p)[0].astype(jnp.int32)
    index = tuple(first[:k] for k in caps)

    def take(a: Array, idx: Array) -> Array:
        return jnp.take(a, idx, axis=-1, mode="clip")

    return NearPoints(
        count=count,
        level=level.astype(jnp.int32),
        index=index,
        points_t=tuple(take(points_t, i) for i in index),
        terms=tuple(tuple(take(t, i) for t in terms[:3]) for i in index),  # type: ignore[misc]
    )


def project_component_velocities(
    points_t: Float[Array, "3 P"],
    pdot_t: Float[Array, "3 P"],
    obstacles: Any,
    dt: Any,
    terms: tuple[Any, ...] | None = None,
    near: NearPoints | None = None,
) -> Float[Array, "3 P"]:
    """:func:`project_velocities` on component-major (3, P) arrays (their transposes), the
    layout of :func:`dirigid_jax.models.component_velocities` (no validation). ``terms``: the
    points' :func:`component_point_terms`, when already computed. ``near`` (optional, from
    :func:`near_points`): Eq. 9 runs only on the points that may reach an obstacle -- none, a
    compacted set, or all of them, chosen at run time (``lax.switch``; under ``vmap`` over
    states every branch runs) -- the same velocities, since the others are left unchanged."""
    prims = as_primitives(obstacles)
    if not prims:
        return pdot_t
    one = jax.vmap(project_given, in_axes=(None, 1, 1, None, 0, 1), out_axes=1)

    def every(v: Array) -> Array:
        inside, n_in = (component_point_terms(points_t, prims) if terms is None else terms)[:2]
        return one(prims, points_t, v, dt, inside, n_in)

    if near is None:
        return every(pdot_t)

    def subset(j: int) -> Any:
        def run(v: Array) -> Array:
            idx = near.index[j]
            inside, n_in = near.terms[j][:2]
            sub = one(
                prims, near.points_t[j], jnp.take(v, idx, axis=1, mode="clip"), dt, inside, n_in
            )
            return v.at[:, idx].set(sub, mode="drop")

        return run

    branches = [lambda v: v, *(subset(j) for j in range(len(near.index))), every]
    return jax.lax.switch(near.level, branches, pdot_t)


_project_jit = jax.jit(project_velocities)


def project_onto_obstacles(
    points: Float[Array, "P 3"], pdot: Float[Array, "P 3"], obstacles: Any, dt: float
) -> Float[Array, "P 3"]:
    """Obstacle-penetration projection of predicted point velocities (paper Eq. 9; docs/models.md).

    With the predicted step ``delta_i = pdot_i * dt``: if the segment ``p_i -> p_i + delta_i``
    enters an obstacle at fraction ``lambda_i`` in [0, 1) (0 for a point on or inside the surface
    moving inward) with outward unit normal ``n_i`` at the entry point, then
    ``pdot_i <- (lambda_i I + (1 - lambda_i)(I - n_i n_i^T)) pdot_i``; otherwise it is unchanged.
    """
    dims: dict[str, int] = {}
    pts = _checks.array("points", points, ("P", 3), dims)
    vel = _checks.array("pdot", pdot, ("P", 3), dims)
    step = _checks.scalar("dt", dt, minimum=0.0, strict=True)
    as_primitives(obstacles)
    return _project_jit(pts, vel, obstacles, step)


_FIELDS = {
    "Sphere": ("center", "radius"),
    "Plane": ("point", "normal"),
    "Box": ("center", "half_extents", "rotation"),
    "Capsule": ("a", "b", "radius"),
    "Cylinder": ("center", "axis", "radius", "half_length"),
}


def to_description(obstacles: Any) -> list[dict[str, Any]]:
    """A JSON-ready description of obstacles (a list of {"type": ..., field: values})."""
    out = []
    for p in as_primitives(obstacles):
        name = type(p).__name__
        out.append({"type": name, **{f: np.asarray(getattr(p, f)).tolist() for f in _FIELDS[name]}})
    return out


def from_description(description: Any) -> tuple[Primitive, ...]:
    """Rebuild obstacles from :func:`to_description`'s output (validated like any constructor)."""
    if not isinstance(description, (list, tuple)):
        raise ValueError("description: expected a list of obstacle dicts")
    types = {"Sphere": Sphere, "Plane": Plane, "Box": Box, "Capsule": Capsule, "Cylinder": Cylinder}
    out = []
    for k, d in enumerate(description):
        if not isinstance(d, dict) or d.get("type") not in types:
            raise ValueError(
                f"description[{k}]: expected a dict with type in {sorted(types)}, got {d!r}"
            )
        fields = _FIELDS[d["type"]]
        missing = [f for f in fields if f not in d]
        if missing:
            raise ValueError(f"description[{k}]: missing field(s) {missing}")
        out.append(types[d["type"]](*(np.asarray(d[f], dtype=float) for f in fields)))
    return tuple(out)
