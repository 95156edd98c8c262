"""The six scenes of the paper in real units, laid out as the authors' code lays them out.

Positions follow the authors' scene files (their Bullet world was scaled x20; these are the
unscaled figures), relative to each scene's obstacles: the object's start pose relative to its
obstacles decides where it catches and what the stretching tests measure. The rope-wrapping
scene is shifted down by 0.7 m so that its table top is at z = 0; the others keep the authors'
coordinates. Grippers point down (tool z = -world z). With ``arms=True`` the grippers are the
hands of two iiwa-style arms standing on pedestals beside the workspace.

| scene | object | obstacles | gamma_s |
|---|---|---|---|
| rope-wrapping-cylinder | rope 29 x 0.02 m, 7.5 mm in front of the cylinder, 0.3 m above the table | table; vertical cylinder r 0.15, h 0.7 | 1.10 |
| rope-matching-zig-path | rope 39 x 0.02 m between two boxes | two 0.2 x 0.2 x 0.4 m boxes | 1.15 |
| cloth-passing-single-pole | cloth 0.3 x 0.5 m (30 x 50), grasped edge 2 cm from the pole | pole r 0.04, h 0.7; two side poles; three tables | 1.1667 |
| cloth-covering-two-cylinders | cloth 0.4 x 0.4 m (20 x 20) above the vertical cylinder | vertical cylinder r 0.1, h 0.3; horizontal cylinder r 0.035, l 0.8 | 1.25 |
| rope-accuracy | rope 39 x 0.02 m on a table, one gripper | table | 1.10 |
| cloth-accuracy | cloth 0.3 x 0.5 m (30 x 50) on a table, two grippers | table | 1.1667 |
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dirigid_jax import _checks
from dirigid_jax import obstacles as ob
from dirigid_jax.sim.geoms import table
from dirigid_jax.sim.objects import ClothSpec, RopeSpec
from dirigid_jax.sim.scene import Scene, SceneConfig

__all__ = ["CLOTH_GRASP_RADIUS", "SCENE_NAMES", "make_scene", "scene_config"]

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
# Friction of the surfaces (a contact takes the larger coefficient: the objects' own are low).
TABLE_FRICTION = 1.0  # rope or cloth on a wooden table
POLE_FRICTION = 0.5  # on a smooth pole, cylinder or box


# Two-gripper ropes in the air rest on a gentle arc of this sagitta (m): slack, so that they hang
# without stretching (an inextensible rope held at its full length apart cannot sag).
HANGING_SAG = 0.02


def _rope_config(n: int, start, direction, sag: float = 0.0) -> RopeSpec:  # type: ignore[no-untyped-def]
    return RopeSpec(num_points=n, start=tuple(start), direction=tuple(direction), sag=sag)


def _ends(rope: RopeSpec) -> tuple[tuple[float, float, float], ...]:
    p = rope.rest_positions()
    return (tuple(p[0]), tuple(p[-1]))  # type: ignore[return-value]


def _cloth_corners(cloth: ClothSpec) -> tuple[tuple[float, float, float], ...]:
    """The two corners of the x = x_min edge (vertices 0 and ny - 1)."""
    p = cloth.rest_positions()
    ny = cloth.count[1]
    return (tuple(p[0]), tuple(p[ny - 1]))  # type: ignore[return-value]


def rope_wrapping_cylinder(arms: bool, resolution: float) -> SceneConfig:
    # Authors: rope centre (0.06, 0, 1.0) along +x; table top z = 0.7; cylinder centre
    # (0, 0.1575, 1.05), r 0.15, h 0.7. Shifted down by 0.7 m.
    rope = _rope_config(29, (0.06 - 0.28, 0.0, 0.3), (1.0, 0.0, 0.0), HANGING_SAG)
    obstacles = (
        table((0.0, 0.05, 0.0), 0.6, 0.4),
        ob.Cylinder([0.0, 0.1575, 0.35], [0, 0, 1], 0.15, 0.35),
    )
    ends = _ends(rope)
    return SceneConfig(
        "rope-wrapping-cylinder",
        rope,
        ends,
        obstacles,
        gamma_s=1.10,
        frictions=(TABLE_FRICTION, POLE_FRICTION),
        arms=arms,
        arm_bases=tuple(((e[0], -0.5, 0.0), np.pi / 2) for e in ends),
        pedestal_bottom=-0.75,
    )


def rope_matching_zig_path(arms: bool, resolution: float) -> SceneConfig:
    # Authors: rope centre (0.7, 0.5, 0.8) along +y; boxes 0.2 x 0.2 x 0.4 m centred at
    # (0.9, 0.65, 0.8) and (0.5, 0.35, 0.8).
    rope = _rope_config(39, (0.7, 0.5 - 0.38, 0.8), (0.0, 1.0, 0.0), HANGING_SAG)
    obstacles = (
        ob.Box([0.9, 0.65, 0.8], [0.1, 0.1, 0.2]),
        ob.Box([0.5, 0.35, 0.8], [0.1, 0.1, 0.2]),
    )
    ends = _ends(rope)
    return SceneConfig(
        "rope-matching-zig-path",
        rope,
        ends,
        obstacles,
        gamma_s=1.15,
        arms=arms,
        arm_bases=tuple(((0.0, e[1], 0.4), 0.0) for e in ends),
        arm_tool_yaw=(np.pi, np.pi),
        pedestal_bottom=0.0,
        floor=0.0,
    )


def cloth_passing_single_pole(arms: bool, resolution: float) -> SceneConfig:
    # Authors: cloth 0.3 x 0.5 m centred at (0.21, 0, 0.3005), grasped edge x = 0.06; pole
    # r 0.04, h 0.7 at (0, 0, 0.32); side poles at y = +-0.6; three tables (tops 0.19 x 0.48 m,
    # surface z 0.2005) centred at x = -0.28, y in {0, +-0.6}.
    cloth = ClothSpec(count=(30, 50), size=(0.3, 0.5), origin=(0.06, -0.25, 0.3005))
    cloth = cloth.with_resolution(resolution)
    poles = tuple(ob.Cylinder([0.0, y, 0.32], [0, 0, 1], 0.04, 0.35) for y in (0.0, -0.6, 0.6))
    tables = tuple(
        ob.Box([-0.28, y, 0.2005 / 2], [0.095, 0.24, 0.2005 / 2]) for y in (0.0, -0.6, 0.6)
    )
    corners = _cloth_corners(cloth)
    return SceneConfig(
        "cloth-passing-single-pole",
        cloth,
        corners,
        poles + tables,
        gamma_s=1.1667,
        frictions=(POLE_FRICTION,) * 3 + (TABLE_FRICTION,) * 3,
        grasp_radius=CLOTH_GRASP_RADIUS,
        arms=arms,
        arm_bases=(((0.45, -0.55, 0.2), 3 * np.pi / 4), ((0.45, 0.55, 0.2), -3 * np.pi / 4)),
        pedestal_bottom=0.0,
        floor=0.0,
    )


def cloth_covering_two_cylinders(arms: bool, resolution: float) -> SceneConfig:
    # Authors: cloth 0.4 x 0.4 m (20 x 20) centred at (-0.18, 0, 0.5105); vertical cylinder
    # r 0.1, h 0.3 at (-0.4, 0, 0.3505); horizontal cylinder r 0.035, l 0.8 along y at
    # (-0.54, -0.005, 0.5705); no table. (``resolution`` applies to the 0.3 x 0.5 m cloths.)
    cloth = ClothSpec(count=(20, 20), size=(0.4, 0.4), origin=(-0.38, -0.2, 0.5105))
    obstacles = (
        ob.Cylinder([-0.4, 0.0, 0.3505], [0, 0, 1], 0.1, 0.15),
        ob.Cylinder([-0.54, -0.005, 0.5705], [0, 1, 0], 0.035, 0.4),
    )
    corners = _cloth_corners(cloth)
    return SceneConfig(
        "cloth-covering-two-cylinders",
        cloth,
        corners,
        obstacles,
        gamma_s=1.25,
        grasp_radius=CLOTH_GRASP_RADIUS,
        arms=arms,
        arm_bases=(((0.1, -0.6, 0.25), np.pi / 2), ((0.1, 0.6, 0.25), -np.pi / 2)),
        pedestal_bottom=-0.5,
    )


def rope_accuracy(arms: bool, resolution: float) -> SceneConfig:
    rope = _rope_config(39, (-0.38, 0.0, 0.005), (1.0, 0.0, 0.0))
    obstacles = (table((0.0, 0.0, 0.0), 1.0, 0.35),)
    end = _ends(rope)[:1]
    return SceneConfig(
        "rope-accuracy",
        rope,
        end,
        obstacles,
        gamma_s=1.10,
        frictions=(TABLE_FRICTION,),
        vertex_contact=(0,),
        arms=arms,
        arm_bases=(((-0.38, -0.45, 0.0), np.pi / 2),),
        pedestal_bottom=-0.75,
    )


def cloth_accuracy(arms: bool, resolution: float) -> SceneConfig:
    # MuJoCo's default contact (impratio 1, solimp 0.9 0.95 0.001): lying on the table the
    # cloth has no stick-slip to cure, and the stiffer friction of the other cloth scenes costs
    # 30 % more per step here (docs/ground_truth.md, "Options compared").
    cloth = ClothSpec(
        count=(30, 50),
        size=(0.3, 0.5),
        origin=(-0.15, -0.25, 0.004),
        contact_solimp=(0.9, 0.95, 0.001),
        impratio=1.0,
    )
    cloth = cloth.with_resolution(resolution)
    obstacles = (table((0.25, 0.0, 0.0), 0.8, 0.7),)
    corners = _cloth_corners(cloth)
    return SceneConfig(
        "cloth-accuracy",
        cloth,
        corners,
        obstacles,
        gamma_s=1.1667,
        grasp_radius=CLOTH_GRASP_RADIUS,
        frictions=(TABLE_FRICTION,),
        arms=arms,
        arm_bases=(((-0.75, -0.45, 0.0), 0.0), ((-0.75, 0.45, 0.0), 0.0)),
        arm_tool_yaw=(0.0, np.pi),
        pedestal_bottom=-0.75,
    )


_BUILDERS: dict[str, Callable[[bool, float], SceneConfig]] = {
    "rope-wrapping-cylinder": rope_wrapping_cylinder,
    "rope-matching-zig-path": rope_matching_zig_path,
    "cloth-passing-single-pole": cloth_passing_single_pole,
    "cloth-covering-two-cylinders": cloth_covering_two_cylinders,
    "rope-accuracy": rope_accuracy,
    "cloth-accuracy": cloth_accuracy,
}


def scene_config(name: str, arms: bool = False, resolution: float = 1.0) -> SceneConfig:
    """The :class:`~dirigid_jax.sim.scene.SceneConfig` of a named scene (not built)."""
    if name not in _BUILDERS:
        raise ValueError(f"name: expected one of {', '.join(SCENE_NAMES)}, got {name!r}")
    arms = _checks.boolean("arms", arms)
    resolution = _checks.setting("resolution", resolution, 0.0, strict=True, below=4.0)
    return _BUILDERS[name](arms, resolution)


def make_scene(name: str, arms: bool = False, resolution: float = 1.0) -> Scene:
    """Build a scene by name (one of :data:`SCENE_NAMES`).

    ``arms``: the grippers are the hands of two iiwa-style arms (else free-floating grippers).
    ``resolution`` scales the vertex counts of the 0.3 x 0.5 m cloths relative to the paper's
    30 x 50 (1.0, the default; 0.5 gives 15 x 25 for quick runs).
    """
    return Scene(scene_config(name, arms, resolution))
