"""One obstacle description, two views: MuJoCo geoms and :mod:`dirigid_jax.obstacles` primitives.

Scenes define their obstacles once as model primitives; :func:`add_obstacle_geom` writes the
matching MuJoCo geom into an ``MjSpec`` body, so model and simulator see identical geometry.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dirigid_jax import obstacles as ob

__all__ = ["add_obstacle_geom", "inflate", "table"]


def _quat_z_to(axis: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating +z onto ``axis``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ a)
    if c < -1.0 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])
    v = np.cross(z, a)
    q = np.array([1.0 + c, *v])
    return q / np.linalg.norm(q)


def _quat_from_matrix(rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(rot, dtype=float).ravel())
    return q


def add_obstacle_geom(
    body: mujoco.MjsBody,
    prim: ob.Sphere | ob.Plane | ob.Box | ob.Capsule | ob.Cylinder,
    name: str,
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.65, 1.0),
    friction: float = 0.5,
) -> mujoco.MjsGeom:
    """Add the MuJoCo geom of one primitive to ``body`` (normally the world body)."""
    g = body.add_geom()
    g.name = name
    g.rgba = rgba
    g.friction = [friction, 0.005, 0.0001]
    if isinstance(prim, ob.Sphere):
        g.type = mujoco.mjtGeom.mjGEOM_SPHERE
        g.size = [float(prim.radius), 0, 0]
        g.pos = np.asarray(prim.center, dtype=float)
    elif isinstance(prim, ob.Plane):
        g.type = mujoco.mjtGeom.mjGEOM_PLANE
        g.size = [0.0, 0.0, 0.05]  # infinite plane
        g.pos = np.asarray(prim.point, dtype=float)
        g.quat = _quat_z_to(np.asarray(prim.normal))
    elif isinstance(prim, ob.Box):
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = np.asarray(prim.half_extents, dtype=float)
        g.pos = np.asarray(prim.center, dtype=float)
        g.quat = _quat_from_matrix(np.asarray(prim.rotation))
    elif isinstance(prim, ob.Capsule):
        a = np.asarray(prim.a, dtype=float)
        b = np.asarray(prim.b, dtype=float)
        g.type = mujoco.mjtGeom.mjGEOM_CAPSULE
        g.size = [float(prim.radius), 0.5 * float(np.linalg.norm(b - a)), 0]
        g.pos = 0.5 * (a + b)
        g.quat = _quat_z_to(b - a)
    elif isinstance(prim, ob.Cylinder):
        g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        g.size = [float(prim.radius), float(prim.half_length), 0]
        g.pos = np.asarray(prim.center, dtype=float)
        g.quat = _quat_z_to(np.asarray(prim.axis))
    else:  # pragma: no cover - guarded by the scene builders
        raise ValueError(f"obstacle {name}: unsupported primitive {type(prim).__name__}")
    return g


def table(
    top_center: tuple[float, float, float], half_x: float, half_y: float, thickness: float = 0.05
) -> ob.Box:
    """A table as a box whose top face is at ``top_center``."""
    c = np.asarray(top_center, dtype=float) - np.array([0.0, 0.0, thickness / 2])
    return ob.Box(c, [half_x, half_y, thickness / 2])


def inflate(prim: ob.Sphere | ob.Plane | ob.Box | ob.Capsule | ob.Cylinder, r: float) -> object:
    """The surface as a point of radius ``r`` (a vertex centre) meets it: ``prim`` grown by ``r``.

    Exact for planes, spheres and capsules (their offset surfaces are of the same kind); for
    boxes and finite cylinders the grown primitive has sharp edges where the true offset
    surface is rounded by ``r``, so it is a slightly larger (conservative) solid near edges.
    """
    if r < 0:
        raise ValueError(f"r: expected a non-negative radius, got {r}")
    if isinstance(prim, ob.Sphere):
        return ob.Sphere(np.asarray(prim.center), float(prim.radius) + r)
    if isinstance(prim, ob.Plane):
        n = np.asarray(prim.normal, dtype=float)
        return ob.Plane(np.asarray(prim.point) + r * n, n)
    if isinstance(prim, ob.Box):
        return ob.Box(np.asarray(prim.center), np.asarray(prim.half_extents) + r, prim.rotation)
    if isinstance(prim, ob.Capsule):
        return ob.Capsule(np.asarray(prim.a), np.asarray(prim.b), float(prim.radius) + r)
    if isinstance(prim, ob.Cylinder):
        return ob.Cylinder(
            np.asarray(prim.center),
            np.asarray(prim.axis),
            float(prim.radius) + r,
            float(prim.half_length) + r,
        )
    raise ValueError(f"prim: unsupported primitive {type(prim).__name__}")
