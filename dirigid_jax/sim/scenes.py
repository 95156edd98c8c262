"""The six scenes of DESIGN §7 by name, in real units (the authors' Bullet world was x20).

World: z up, a table top at z = 0 unless stated; grippers point down (tool z = -world z).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dirigid_jax import obstacles as ob
from dirigid_jax.sim.geoms import table
from dirigid_jax.sim.scene import ObjectSpec, Scene

SCENE_NAMES = (
    "rope-wrapping-cylinder",
    "rope-matching-zig-path",
    "cloth-passing-single-pole",
    "cloth-covering-two-cylinders",
    "rope-accuracy",
    "cloth-accuracy",
)

# Cloth grippers hold every vertex within this radius of their centre (as in the paper).
CLOTH_GRASP_RADIUS = 0.03


def _rope(n: int, z: float, y: float = 0.0) -> ObjectSpec:
    length = 0.02 * (n - 1)
    return ObjectSpec("rope", (n, 1), (length, 0.01), (-length / 2, y, z), mass=0.05, radius=0.01)


def _cloth(
    nx: int, ny: int, sx: float, sy: float, z: float, y0: float = 0.0, hang: bool = False
) -> ObjectSpec:
    return ObjectSpec(
        "cloth", (nx, ny), (sx, sy), (-sx / 2, y0, z), mass=0.1, radius=0.005, hang=hang
    )


def _rope_ends(spec: ObjectSpec) -> np.ndarray:
    rest = spec.rest_positions()
    return rest[[0, -1]]


def _cloth_corners(spec: ObjectSpec) -> np.ndarray:
    """The two corners of the edge y = y0 (indices 0 and (nx - 1) * ny)."""
    rest = spec.rest_positions()
    nx, ny = spec.count
    return rest[[0, (nx - 1) * ny]]


def rope_wrapping_cylinder(arms: bool = False, resolution: float = 1.0) -> Scene:
    obj = _rope(29, 0.45)
    obstacles = (
        table((0.0, 0.3, 0.0), 0.6, 0.6),
        ob.Cylinder([0.0, 0.3, 0.35], [0, 0, 1], 0.15, 0.35),
    )
    return Scene("rope-wrapping-cylinder", obj, _rope_ends(obj), 0.005, obstacles, 1.10, arms=arms)


def rope_matching_zig_path(arms: bool = False, resolution: float = 1.0) -> Scene:
    obj = _rope(39, 0.5)
    obstacles = (
        table((0.0, 0.3, 0.0), 0.7, 0.6),
        ob.Box([-0.2, 0.35, 0.2], [0.1, 0.1, 0.2]),
        ob.Box([0.2, 0.35, 0.2], [0.1, 0.1, 0.2]),
    )
    return Scene("rope-matching-zig-path", obj, _rope_ends(obj), 0.005, obstacles, 1.15, arms=arms)


def cloth_passing_single_pole(arms: bool = False, resolution: float = 1.0) -> Scene:
    nx, ny = max(2, round(30 * resolution)), max(2, round(50 * resolution))
    obj = _cloth(nx, ny, 0.3, 0.5, 0.75, y0=-0.25, hang=True)
    obstacles = (
        ob.Cylinder([0.0, 0.35, 0.35], [0, 0, 1], 0.04, 0.35),
        table((0.0, 0.0, 0.0), 0.6, 0.7),
    )
    return Scene(
        "cloth-passing-single-pole",
        obj,
        _cloth_corners(obj),
        CLOTH_GRASP_RADIUS,
        obstacles,
        1.1667,
        arms=arms,
    )


def cloth_covering_two_cylinders(arms: bool = False, resolution: float = 0.5) -> Scene:
    n = 20  # DESIGN §7: 20 x 20 (``resolution`` applies to the 0.3 x 0.5 m cloths only)
    obj = _cloth(n, n, 0.4, 0.4, 0.6, y0=-0.3, hang=True)
    obstacles = (
        table((0.0, 0.2, 0.0), 0.7, 0.7),
        ob.Cylinder([0.0, 0.25, 0.15], [0, 0, 1], 0.1, 0.15),
        ob.Cylinder([0.0, 0.25, 0.35], [1, 0, 0], 0.035, 0.4),
    )
    return Scene(
        "cloth-covering-two-cylinders",
        obj,
        _cloth_corners(obj),
        CLOTH_GRASP_RADIUS,
        obstacles,
        1.25,
        arms=arms,
    )


def rope_accuracy(arms: bool = False, resolution: float = 1.0) -> Scene:
    obj = _rope(39, 0.0105)
    obstacles = (table((0.0, 0.0, 0.0), 0.8, 0.6),)
    ends = _rope_ends(obj)[:1]
    return Scene("rope-accuracy", obj, ends, 0.005, obstacles, 1.1, arms=arms)


def cloth_accuracy(arms: bool = False, resolution: float = 1.0) -> Scene:
    nx, ny = max(2, round(30 * resolution)), max(2, round(50 * resolution))
    obj = _cloth(nx, ny, 0.3, 0.5, 0.0055, y0=-0.25)
    obstacles = (table((0.0, 0.0, 0.0), 0.6, 0.7),)
    return Scene(
        "cloth-accuracy", obj, _cloth_corners(obj), CLOTH_GRASP_RADIUS, obstacles, 1.1667, arms=arms
    )


_BUILDERS: dict[str, Callable[..., Scene]] = {
    "rope-wrapping-cylinder": rope_wrapping_cylinder,
    "rope-matching-zig-path": rope_matching_zig_path,
    "cloth-passing-single-pole": cloth_passing_single_pole,
    "cloth-covering-two-cylinders": cloth_covering_two_cylinders,
    "rope-accuracy": rope_accuracy,
    "cloth-accuracy": cloth_accuracy,
}


def make_scene(name: str, arms: bool = False, resolution: float = 0.5) -> Scene:
    """Build a scene of DESIGN §7 by name.

    ``resolution`` scales the vertex counts of the 0.3 x 0.5 m cloths relative to the paper's
    30 x 50 (default 0.5: 15 x 25 vertices, 2 cm spacing like the 20 x 20 cloth; at 1.0 the
    edge-equality cloth runs at 67-400 ms per control step and stretches by up to 48 % hanging).
    """
    if name not in _BUILDERS:
        raise ValueError(f"name: expected one of {', '.join(SCENE_NAMES)}, got {name!r}")
    if not resolution > 0:
        raise ValueError(f"resolution: expected a positive factor, got {resolution}")
    return _BUILDERS[name](arms=arms, resolution=resolution)
