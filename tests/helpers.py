"""Random but reproducible configurations shared by the tests (built from the public API), and
a check that a block compiles nothing."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import jax
import numpy as np
from scipy.spatial.transform import Rotation

import dirigid_jax as dj


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()


def rope_case(
    rng: np.random.Generator, num_points: int = 12, grippers: int = 2, slack: float = 0.0
):
    """A rope with one or two end grippers; ``slack`` > 0 bends and compresses it."""
    rest_pos = dj.rope_rest_positions(num_points, 0.02)
    rest = dj.euclidean_rest_distances(rest_pos)
    held = [[0]] if grippers == 1 else [[0], [num_points - 1]]
    grasp = dj.grasp_from_indices(num_points, held)
    pts = rest_pos.copy()
    if slack > 0:
        s = np.linspace(0, 1, num_points)
        pts[:, 0] *= 1.0 - slack
        pts[:, 1] += slack * 0.1 * np.sin(np.pi * s)
    pts = pts + 0.002 * rng.standard_normal(pts.shape)
    rot = random_rotations(rng, grippers)
    pos = pts[[h[0] for h in held]] + 0.01 * rng.standard_normal((grippers, 3))
    return pts, rest, grasp, pos, rot


def cloth_case(rng: np.random.Generator, nx: int = 6, ny: int = 5, slack: float = 0.0):
    """A cloth held at two corners of one edge by radius grasps (several points each)."""
    rest_pos = dj.cloth_rest_positions(nx, ny, 0.3, 0.25)
    rest = dj.euclidean_rest_distances(rest_pos)
    corners = rest_pos[[0, (nx - 1) * ny]]
    grasp = dj.grasp_from_radius(rest_pos, corners, 0.07)
    pts = rest_pos.copy()
    if slack > 0:
        pts[:, 0] *= 1.0 - slack
        pts[:, 2] += slack * 0.1 * np.sin(np.pi * pts[:, 0] / 0.3)
    pts = pts + 0.002 * rng.standard_normal(pts.shape)
    rot = random_rotations(rng, 2)
    return pts, rest, grasp, corners.copy(), rot


@contextlib.contextmanager
def compiles_nothing(caplog) -> Iterator[None]:
    """Run the block with JAX's compile log on; then assert it logged no compilation."""
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level("WARNING", logger="jax"):
        yield
    found = [r.getMessage() for r in caplog.records if "ompil" in r.getMessage()]
    assert found == [], found[:3]


def task_spec(corr: str = "distance", cover=None, **kw):
    """A small coverage task's spec (two cover points unless ``cover`` is given, normals along
    z, a 5 cm grid in a 0.6 x 0.6 x 0.4 m box); keyword arguments override any field."""
    from dirigid_jax.tasks import TaskSpec

    cover = np.array([[0.2, 0.0, 0.0], [0.0, 0.2, 0.05]]) if cover is None else cover
    args = dict(
        name=f"test-{corr}",
        cover=cover,
        normals=np.tile([0.0, 0.0, 1.0], (len(cover), 1)),
        correspondence=corr,
        grid_step=0.05,
        workspace=((-0.3, -0.3, -0.2), (0.3, 0.3, 0.2)),
        distance_to_normal=0.01,
        along_normal=0.02,
        done_threshold=0.05,
        scale_factor=10.0,
        max_time=1.0,
    )
    args.update(kw)
    return TaskSpec(**args)
