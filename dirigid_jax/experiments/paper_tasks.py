"""The paper's four coverage tasks on our scenes, as the authors' code defines them (real units).

Cover points, correspondences, grids, thresholds and time limits follow the authors' task
definitions, placed relative to each scene's own obstacles; the desired-motion scale factors are
those of the paper's experiment scripts (where the launch files differ, see ``docs/tasks.md``).
"""

from __future__ import annotations

import numpy as np

from dirigid_jax import obstacles as ob
from dirigid_jax.sim.scene import Scene
from dirigid_jax.tasks import DIRECT, DISTANCE, FIXED, Task, TaskSpec

__all__ = ["TASK_SCENES", "paper_task", "paper_task_spec"]

TASK_SCENES = (
    "rope-wrapping-cylinder",
    "rope-matching-zig-path",
    "cloth-passing-single-pole",
    "cloth-covering-two-cylinders",
)


def _cylinder(scene: Scene, k: int) -> ob.Cylinder:
    c = scene.obstacles[k]
    assert isinstance(c, ob.Cylinder)
    return c


def _rope_cylinder(scene: Scene) -> TaskSpec:
    cyl = _cylinder(scene, 1)
    c = np.asarray(cyl.center)
    r, h = float(cyl.radius), 2.0 * float(cyl.half_length)
    angles = np.arange(21) * 0.3  # 0, 0.3, ..., 6.0 rad
    heights = c[2] + np.linspace(-h / 8, h / 8, 8)
    radius = r + 0.005
    cover, normals = [], []
    for z in heights:
        for a in angles:
            n = np.array([np.cos(a), np.sin(a), 0.0])
            cover.append([c[0], c[1], z] + radius * n)
            normals.append(n)
    return TaskSpec(
        name="rope_cylinder_coverage",
        cover=np.array(cover),
        normals=np.array(normals),
        correspondence=DIRECT,
        grid_step=0.05,
        workspace=((c[0] - 0.5, c[1] - 0.5, 0.0), (c[0] + 0.5, c[1] + 0.5, 0.7)),
        distance_to_normal=0.025,
        along_normal=0.05,
        done_threshold=0.4,
        scale_factor=200.0,
        max_time=6.0,
    )


def _rope_zig(scene: Scene) -> TaskSpec:
    boxes = [np.asarray(b.center) for b in scene.obstacles if isinstance(b, ob.Box)]
    mid = 0.5 * (boxes[0] + boxes[1])
    start_z = float(scene.rest_positions[0, 2])
    centre = np.array([mid[0], mid[1], start_z - 0.09])
    d = np.array([0.1, 0.26, 0.0])
    d /= np.linalg.norm(d)
    seg = centre + (np.arange(29) - 14)[:, None] * 0.02 * d
    low = seg[0] + np.arange(5, 0, -1)[:, None] * 0.02 * np.array([-1.0, 0.0, 0.0])
    high = seg[-1] + np.arange(1, 6)[:, None] * 0.02 * np.array([1.0, 0.0, 0.0])
    cover = np.concatenate([low, seg, high])
    return TaskSpec(
        name="rope_zig_match",
        cover=cover,
        normals=np.tile([0.0, 0.0, 1.0], (len(cover), 1)),
        correspondence=FIXED,
        grid_step=0.05,
        workspace=((0.25, -0.05, 0.45), (1.15, 1.05, 1.15)),
        distance_to_normal=0.025,
        along_normal=0.05,
        done_threshold=0.4,
        scale_factor=5.0,
        max_time=5.5,
    )


def _cloth_single_pole(scene: Scene) -> TaskSpec:
    table = scene.obstacles[3]
    assert isinstance(table, ob.Box)
    c = np.asarray(table.center)
    top = c[2] + float(np.asarray(table.half_extents)[2])
    xs = c[0] + (np.arange(8) - 3.5) * 0.025
    ys = c[1] + (np.arange(20) - 9.5) * 0.025
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    cover = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top + 0.005)], axis=1)
    return TaskSpec(
        name="cloth_single_pole",
        cover=cover,
        normals=np.tile([0.0, 0.0, 1.0], (len(cover), 1)),
        correspondence=DISTANCE,
        grid_step=0.02,
        workspace=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.55)),
        distance_to_normal=0.006,
        along_normal=0.023,
        done_threshold=0.1,
        scale_factor=100.0,
        max_time=20.0,
    )


def _cloth_two_cylinders(scene: Scene, margin: float = 0.002) -> TaskSpec:
    vert, horiz = _cylinder(scene, 0), _cylinder(scene, 1)
    cv = np.asarray(vert.center)
    rv = float(vert.radius)
    top = cv[2] + float(vert.half_length)
    step = rv / 8
    k = np.arange(-8, 9)
    gx, gy = np.meshgrid(k, k, indexing="ij")
    inside = gx**2 + gy**2 < 64
    disk = np.stack(
        [cv[0] + step * gx[inside], cv[1] + step * gy[inside], np.full(inside.sum(), top + 0.005)],
        axis=1,
    )
    ch = np.asarray(horiz.center)
    radius = float(horiz.radius) + margin + 0.005
    angles = np.linspace(np.pi - 0.524, 2 * np.pi, 8)
    ys = ch[1] + np.linspace(-float(horiz.half_length), float(horiz.half_length), 31)
    ring, ring_n = [], []
    for a in angles:
        n = np.array([np.cos(a), 0.0, np.sin(a)])
        for y in ys:
            ring.append(np.array([ch[0], y, ch[2]]) + radius * n)
            ring_n.append(n)
    cover = np.concatenate([disk, np.array(ring)])
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(disk), 1)), np.array(ring_n)])
    return TaskSpec(
        name="cloth_wafr",
        cover=cover,
        normals=normals,
        correspondence=DISTANCE,
        grid_step=0.02,
        workspace=((-0.7, -0.45, 0.15), (0.1, 0.45, 0.7)),
        distance_to_normal=0.006,
        along_normal=0.02,
        done_threshold=0.1,
        scale_factor=400.0,
        max_time=3.5,
    )


_SPECS = {
    "rope-wrapping-cylinder": _rope_cylinder,
    "rope-matching-zig-path": _rope_zig,
    "cloth-passing-single-pole": _cloth_single_pole,
    "cloth-covering-two-cylinders": _cloth_two_cylinders,
}


def paper_task_spec(scene: Scene) -> TaskSpec:
    """The :class:`TaskSpec` of a task scene (one of :data:`TASK_SCENES`)."""
    if scene.name not in _SPECS:
        raise ValueError(f"scene: expected one of {', '.join(TASK_SCENES)}, got {scene.name!r}")
    return _SPECS[scene.name](scene)


def paper_task(scene: Scene) -> Task:
    """The paper's task on ``scene``, with its Dijkstra fields (cached on disk)."""
    return Task(paper_task_spec(scene), scene.model_obstacles, dt=scene.dt)
