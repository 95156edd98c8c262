"""The paper's coverage tasks: cover points, the free-space voxel graph, Dijkstra fields, the
desired point motion, the task error and the done test (the authors' definitions, real units).

* **Free-space graph**: a regular voxel grid over the task's workspace box, 26-connected with
  Euclidean edge weights; a node exists only where the model-facing obstacles (the contact
  surfaces grown by the object's vertex radius) leave a clearance of ``margin`` (2 mm).
* **Dijkstra fields**: ``scipy.sparse.csgraph.dijkstra`` once from every cover point (each cover
  point is linked to its nearest free grid node); per node the distance to that cover point. The
  next node toward a cover point is the neighbour minimising edge length plus distance. Fields
  are cached on disk by a hash of the task (``$DIRIGID_CACHE``).
* **Correspondence** of cover points to object points: ``"distance"`` (cloth tasks: each cover
  point to the object point with the least graph distance -- straight-line within sqrt(2) grid
  steps, else the Dijkstra distance from the point's grid cell), ``"fixed"`` (rope zig path:
  point i to cover point i), ``"direct"`` (rope around the cylinder: each cover point pulls its
  Euclidean-nearest rope point).
* **Desired motion** of point i: the sum over its uncovered cover points c of ``next_c - p_i``
  (``next_c`` the next Dijkstra node toward c, or c itself within sqrt(2) grid steps; ``c - p_i``
  for the direct task), weight ``w_i`` = the largest of their distances. The authors divide the
  sum by a ``desired_motion_scale_factor`` and use it as a displacement per control step in
  their x20 world; the same figure in real units is a displacement of ``sum / f`` metres per
  step, so the desired *velocity* here is ``sum / (f dt)``.
* **Covered**: c is covered when some object point lies within ``distance_to_normal`` of the line
  through c along its surface normal and within ``along_normal`` of c along it. **Task error**:
  the sum over uncovered c of their correspondence distance; **done** when it is below
  ``done_threshold``.

The :class:`Task` is host-side NumPy (it runs once per control step in a closed loop);
:func:`field_grid` and :func:`trilinear` give a differentiable JAX view of the fields for
planners.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jaxtyping import Array, Float
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from dirigid_jax import _checks
from dirigid_jax import obstacles as ob

__all__ = [
    "DIRECT",
    "DISTANCE",
    "FIXED",
    "Task",
    "TaskSpec",
    "VoxelGraph",
    "field_grid",
    "trilinear",
]

DISTANCE, FIXED, DIRECT = "distance", "fixed", "direct"
SQRT2 = float(np.sqrt(2.0))
FIELD_VERSION = "1"


def _pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)) Euclidean distances between rows of two (n, 3) arrays: the same values
    as ``np.linalg.norm(a[:, None] - b[None], axis=-1)`` to the last bit (SciPy's ``cdist``
    sums the squared differences in the same order; a test holds it to that), several times
    faster (no (n, m, 3) temporary, one compiled loop)."""
    return cdist(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


@dataclass(frozen=True)
class TaskSpec:
    """A coverage task in real units (see the module docstring for the definitions).

    Attributes:
        name: the task's name.
        cover: (C, 3) cover points. normals: (C, 3) their unit surface normals.
        correspondence: ``"distance"``, ``"fixed"`` or ``"direct"``.
        grid_step: voxel grid step (m). workspace: ((x0, y0, z0), (x1, y1, z1)) box (m).
        distance_to_normal, along_normal: the covered test (m).
        done_threshold: task error below which the task is done (m).
        scale_factor: the authors' desired_motion_scale_factor.
        max_time: the authors' time limit (s).
        margin: clearance of a graph node from the model-facing obstacles (m).
    """

    name: str
    cover: np.ndarray
    normals: np.ndarray
    correspondence: str
    grid_step: float
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]]
    distance_to_normal: float
    along_normal: float
    done_threshold: float
    scale_factor: float
    max_time: float
    margin: float = 0.002

    def __post_init__(self) -> None:
        cover = np.asarray(self.cover, dtype=float)
        normals = np.asarray(self.normals, dtype=float)
        _checks.array("cover", cover, ("C", 3), convert=False)
        _checks.array("normals", normals, (cover.shape[0], 3), convert=False)
        n = np.linalg.norm(normals, axis=1, keepdims=True)
        if np.any(n < 1e-9):
            raise ValueError("normals: expected non-zero normals")
        object.__setattr__(self, "cover", cover)
        object.__setattr__(self, "normals", normals / n)
        if self.correspondence not in (DISTANCE, FIXED, DIRECT):
            raise ValueError(
                f"correspondence: expected 'distance', 'fixed' or 'direct', got "
                f"{self.correspondence!r}"
            )
        for name in ("grid_step", "distance_to_normal", "along_normal", "scale_factor"):
            _checks.setting(name, getattr(self, name), 0.0, strict=True)
        for name in ("done_threshold", "max_time", "margin"):
            _checks.setting(name, getattr(self, name), 0.0)
        lo, hi = (np.asarray(b, dtype=float) for b in self.workspace)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
            raise ValueError("workspace: expected ((x0, y0, z0), (x1, y1, z1)) with x1 > x0 etc.")

    @property
    def num_cover(self) -> int:
        return int(self.cover.shape[0])


class VoxelGraph:
    """The free-space grid: node positions, a 26-connected sparse graph, nearest-node lookup."""

    def __init__(self, spec: TaskSpec, obstacles: Any) -> None:
        lo, hi = (np.asarray(b, dtype=float) for b in spec.workspace)
        step = spec.grid_step
        self.shape = tuple(int(np.floor((hi[k] - lo[k]) / step)) + 1 for k in range(3))
        self.origin = lo
        self.step = step
        axes = [lo[k] + step * np.arange(self.shape[k]) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        prims = ob.as_primitives(obstacles)
        sdf = _sdf(prims, grid)
        self.free = sdf > spec.margin  # (nx * ny * nz,) on the full grid
        self.grid_index = np.full(grid.shape[0], -1)
        self.grid_index[self.free] = np.arange(int(self.free.sum()))
        self.nodes = grid[self.free]
        self.tree = cKDTree(self.nodes)
        self.graph = self._edges()

    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    def _edges(self) -> scipy.sparse.csr_matrix:
        nx, ny, nz = self.shape
        idx = np.arange(nx * ny * nz).reshape(nx, ny, nz)
        rows, cols, weights = [], [], []
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                for dz in (-1, 0, 1):
                    if (dx, dy, dz) <= (0, 0, 0):
                        continue  # each undirected edge once
                    a = idx[
                        max(0, -dx) : nx - max(0, dx),
                        max(0, -dy) : ny - max(0, dy),
                        max(0, -dz) : nz - max(0, dz),
                    ].ravel()
                    b = a + dx * ny * nz + dy * nz + dz
                    keep = self.free[a] & self.free[b]
                    rows.append(self.grid_index[a[keep]])
                    cols.append(self.grid_index[b[keep]])
                    weights.append(
                        np.full(int(keep.sum()), self.step * np.sqrt(dx * dx + dy * dy + dz * dz))
                    )
        r, c, w = (np.concatenate(x) for x in (rows, cols, weights))
        n = self.num_nodes
        return scipy.sparse.coo_matrix((w, (r, c)), shape=(n, n)).tocsr()

    def nearest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest free node of each point (N, 3): (index, distance)."""
        d, i = self.tree.query(np.asarray(x, dtype=float))
        return np.asarray(i), np.asarray(d)


def _sdf(prims: tuple[Any, ...], x: np.ndarray) -> np.ndarray:
    """Signed distance of points to the union of primitives (NumPy; inf without obstacles)."""
    out = np.full(len(x), np.inf)
    if not prims:
        return out
    import jax

    for p in prims:
        vals = np.asarray(jax.jit(jax.vmap(p.sdf))(jnp.asarray(x)))
        out = np.minimum(out, vals)
    return out


def _cache_dir() -> Path:
    env = os.environ.get("DIRIGID_CACHE")
    return (Path(env) if env else Path.home() / ".cache" / "dirigid_jax") / "fields"


def _task_hash(spec: TaskSpec, obstacles: Any) -> str:
    h = hashlib.sha256()
    for f in dataclasses.fields(spec):
        v = getattr(spec, f.name)
        h.update(np.asarray(v).tobytes() if isinstance(v, np.ndarray) else repr(v).encode())
    for p in ob.as_primitives(obstacles):
        h.update(type(p).__name__.encode())
        for leaf in (np.asarray(x) for x in dataclasses.astuple(p) if x is not None):
            h.update(np.asarray(leaf, dtype=float).tobytes())
    h.update(FIELD_VERSION.encode())
    return h.hexdigest()[:16]


class Task:
    """A coverage task on a scene: build once (fields cached on disk), then per control step
    :meth:`desired_motion` and :meth:`error`.

    Args:
        spec: the :class:`TaskSpec`.
        obstacles: the model-facing obstacles (the contact surfaces grown by the vertex radius).
        dt: control step (s), for the desired velocity.
    """

    def __init__(self, spec: TaskSpec, obstacles: Any, dt: float = 0.01) -> None:
        self.spec = spec
        self.dt = _checks.setting("dt", dt, 0.0, strict=True)
        self.graph = VoxelGraph(spec, obstacles)
        self._cover_node, self._cover_link = self.graph.nearest(spec.cover)
        self.dist = self._fields(obstacles)  # (C, N) float32: Dijkstra distance to cover point
        self._neighbours = self._neighbour_table()
        # The last points' correspondence and covered flags (a closed-loop step asks for them
        # three times: the logged error, the desired motion, the done test).
        self._memo: tuple[Any, dict[str, Any]] = (None, {})

    def _memoised(self, name: str, points: Any, fn: Any) -> Any:
        """``fn(points)`` (float64), computed once for the same points in a row (values
        compared exactly). The key and its results are one tuple, replaced whole: callers in
        several threads can only lose a cached value, never read another points' one."""
        p = np.asarray(points, dtype=float)
        key = (p.shape, p.tobytes())
        memo_key, store = self._memo
        if memo_key != key:
            store = {}
            self._memo = (key, store)
        if name not in store:
            store[name] = fn(p)
        return store[name]

    # -- fields ------------------------------------------------------------------------------

    def _fields(self, obstacles: Any) -> np.ndarray:
        if self.spec.correspondence == DIRECT:
            return np.zeros((self.spec.num_cover, 0), dtype=np.float32)
        path = _cache_dir() / f"{self.spec.name}-{_task_hash(self.spec, obstacles)}.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    dist = z["dist"]
                if dist.shape == (self.spec.num_cover, self.graph.num_nodes):
                    return dist
            except (OSError, KeyError, ValueError):
                pass
        dist = scipy.sparse.csgraph.dijkstra(
            self.graph.graph, directed=False, indices=self._cover_node
        )
        dist = (dist + self._cover_link[:, None]).astype(np.float32)  # + the cover point's link
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")  # unique per process
            np.savez_compressed(tmp, dist=dist)
            tmp.replace(path)
        except OSError:
            pass
        return dist

    def _neighbour_table(self) -> np.ndarray:
        """(N, 26) neighbour node indices (-1 where absent); their edge lengths alongside."""
        g = self.graph.graph.tocsr()
        g = (g + g.T).tocsr()  # both directions of every undirected edge
        n = self.graph.num_nodes
        counts = np.diff(g.indptr)
        rows = np.repeat(np.arange(n), counts)
        slot = np.arange(g.nnz) - np.repeat(g.indptr[:-1], counts)
        table = np.full((n, 26), -1, dtype=np.int64)
        lengths = np.full((n, 26), np.inf)
        table[rows, slot] = g.indices
        lengths[rows, slot] = g.data
        self._neighbour_lengths = lengths
        return table

    def next_node(self, cover: np.ndarray, node: np.ndarray) -> np.ndarray:
        """The next node from ``node`` toward cover point ``cover`` (arrays of equal shape);
        the node itself when no neighbour is closer (it is the cover point's own node)."""
        nb = self._neighbours[node]  # (K, 26)
        lens = self._neighbour_lengths[node]
        d_nb = np.where(nb >= 0, self.dist[cover[:, None], np.maximum(nb, 0)], np.inf)
        total = lens + d_nb
        best = np.argmin(total, axis=1)
        here = self.dist[cover, node]
        better = total[np.arange(len(node)), best] < here - 1e-9
        return np.where(better, nb[np.arange(len(node)), best], node)

    # -- per step ----------------------------------------------------------------------------

    def covered(self, points: Any) -> np.ndarray:
        """(C,) bool: cover points with an object point near their normal line."""
        return self._memoised("covered", points, self._covered).copy()

    def _covered(self, p: np.ndarray) -> np.ndarray:
        s = self.spec
        n = s.normals
        # Per coordinate (no (C, P, 3) temporaries), the perpendicular distance only for the
        # pairs within ``along_normal`` along the normal: the same sums in the same order as
        # the plain (C, P, 3) formula, so the same flags to the last bit (a test compares).
        rel = [p[None, :, k] - s.cover[:, None, k] for k in range(3)]  # 3 x (C, P)
        along = rel[0] * n[:, 0:1] + rel[1] * n[:, 1:2] + rel[2] * n[:, 2:3]
        ci, pi = np.nonzero(np.abs(along) <= s.along_normal)
        a = along[ci, pi]
        q = [rel[k][ci, pi] - a * n[ci, k] for k in range(3)]
        perp = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
        out = np.zeros(s.num_cover, dtype=bool)
        out[ci[perp <= s.distance_to_normal]] = True
        return out

    def correspondence(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """For every cover point: its object point and the correspondence distance (m)."""
        idx, dist = self._memoised("correspondence", points, self._correspondence)
        return idx.copy(), dist.copy()

    def _correspondence(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = self.spec
        num_c = s.num_cover
        if s.correspondence == FIXED:
            if p.shape[0] != num_c:
                raise ValueError(
                    f"points: a fixed correspondence needs {num_c} points (one per cover point), "
                    f"got {p.shape[0]}"
                )
            idx = np.arange(num_c)
            return idx, self._graph_distance(np.arange(num_c), p, idx)
        d = self.correspondence_distances(p)
        idx = np.argmin(d, axis=1)
        return idx, d[np.arange(num_c), idx]

    def correspondence_distances(self, points: Any) -> np.ndarray:
        """(C, P): the distance of every cover point to every object point that the
        correspondence minimises -- straight-line for ``direct``; otherwise the graph distance,
        straight-line within sqrt(2) grid steps."""
        p = np.asarray(points, dtype=float)
        s = self.spec
        euclid = _pairwise_distances(s.cover, p)  # (C, P)
        if s.correspondence == DIRECT:
            return euclid
        cells, link = self.graph.nearest(p)
        out = self.dist[:, cells].astype(float)  # the graph distance, in place: no temporaries
        out += link[None, :]
        np.copyto(out, euclid, where=euclid <= SQRT2 * s.grid_step)
        return out

    def _graph_distance(self, cover: np.ndarray, p: np.ndarray, idx: np.ndarray) -> np.ndarray:
        x = p[idx]
        euclid = np.linalg.norm(self.spec.cover[cover] - x, axis=1)
        cells, link = self.graph.nearest(x)
        graph = self.dist[cover, cells] + link
        return np.where(euclid <= SQRT2 * self.spec.grid_step, euclid, graph)

    def error(self, points: Any) -> float:
        """Task error: the sum over uncovered cover points of their correspondence distance (m).
        For the direct task only distances of at least ``distance_to_normal`` count."""
        _, dist = self.correspondence(points)
        if self.spec.correspondence == DIRECT:
            return float(np.sum(np.where(dist >= self.spec.distance_to_normal, dist, 0.0)))
        return float(np.sum(np.where(self.covered(points), 0.0, dist)))

    def done(self, points: Any) -> bool:
        return self.error(points) < self.spec.done_threshold

    # -- what no object state can beat -------------------------------------------------------

    def _slack(self, u: np.ndarray) -> np.ndarray:
        """(C,) how far along ``u`` a cover point may lie from every object point and still
        contribute nothing to :meth:`error`: a covered point has an object point within
        ``along_normal`` along its normal n and ``distance_to_normal`` across it, so at most
        ``along |n.u| + across sqrt(1 - (n.u)^2)`` along u; the direct task counts only
        distances of at least ``distance_to_normal``."""
        s = self.spec
        if s.correspondence == DIRECT:
            return np.full(s.num_cover, s.distance_to_normal)
        nu = np.minimum(np.abs(s.normals @ u), 1.0)
        return s.along_normal * nu + s.distance_to_normal * np.sqrt(1.0 - nu * nu)

    def error_bound(self, points: Any, direction: Any) -> float:
        """A lower bound of :meth:`error` (m) from the object's extent along ``direction``.

        With ``[a, b]`` the interval the points span along the unit vector ``u``, every cover
        point c whose ``u . c`` lies outside it by a gap g contributes at least
        ``max(g - slack_c, 0)`` (a correspondence distance is at least the straight-line
        distance, which is at least g; a covered point has ``g <= slack_c``, the most a covering
        point may sit from c along u). Summed over the cover points. (Exact up to the float32
        rounding of the stored Dijkstra fields, about 1e-7 of a distance.)
        """
        u = _checks.unit_vector("direction", direction)
        p = np.asarray(_checks.array("points", points, ("P", 3), convert=False), dtype=float)
        s = p @ u
        c = self.spec.cover @ u
        gap = np.maximum(np.maximum(s.min() - c, c - s.max()), 0.0)
        return float(np.sum(np.maximum(gap - self._slack(u), 0.0)))

    def error_floor(self, extent: float, direction: Any) -> float:
        """The least :meth:`error_bound` (m) over every object state whose points span at most
        ``extent`` (m) along ``direction``: no such state has a lower task error.

        The bound is ``F(y0) = sum_c max(|u . c - y0| - extent / 2 - slack_c, 0)`` for the
        interval centred at ``y0``, convex and piecewise linear in ``y0``, so its minimum lies on
        one of the breakpoints ``u . c +- (extent / 2 + slack_c)``, where it is evaluated.
        """
        u = _checks.unit_vector("direction", direction)
        e = _checks.setting("extent", extent, 0.0)
        c = self.spec.cover @ u
        reach = 0.5 * e + self._slack(u)
        y0 = np.concatenate([c - reach, c + reach])
        f = np.maximum(np.abs(c[None, :] - y0[:, None]) - reach[None, :], 0.0).sum(axis=1)
        return float(f.min())

    def desired_motion(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """Desired point velocities (P, 3) in m/s and weights (P,) in m (module docstring)."""
        p = np.asarray(points, dtype=float)
        s = self.spec
        idx, dist = self.correspondence(p)
        if s.correspondence == DIRECT:
            active = dist >= s.distance_to_normal
            step = s.cover - p[idx]
        else:
            active = ~self.covered(p)
            x = p[idx]
            cover = np.arange(s.num_cover)
            cells, _ = self.graph.nearest(x)
            nxt = self.graph.nodes[self.next_node(cover, cells)]
            close = np.linalg.norm(s.cover - x, axis=1) <= SQRT2 * s.grid_step
            nxt = np.where(close[:, None], s.cover, nxt)
            step = nxt - x
        motion = np.zeros_like(p)
        weights = np.zeros(p.shape[0])
        np.add.at(motion, idx[active], step[active])
        np.maximum.at(weights, idx[active], dist[active])
        return motion / (s.scale_factor * self.dt), weights


def field_grid(task: Task, fill: float | str | None = None) -> np.ndarray:
    """The Dijkstra distances on the full voxel grid, (C, nx, ny, nz) float32.

    Grid nodes that are not free (inside or too near an obstacle, or unreachable) get ``fill``:
    a number, ``None`` (the largest finite distance plus the grid's diagonal: a wall), or
    ``"extend"`` (the distance of the nearest free node plus the straight-line gap to it: a
    continuous extension, so that interpolation near an obstacle does not climb a wall --
    what planners that interpolate the field want).
    """
    g = task.graph
    dist = task.dist
    finite = dist[np.isfinite(dist)]
    wall = float(finite.max() if finite.size else 0.0) + float(np.linalg.norm(g.shape) * g.step)
    clean = np.where(np.isfinite(dist), dist, wall)
    if isinstance(fill, str):
        if fill != "extend":
            raise ValueError(f"fill: expected a number, None or 'extend', got {fill!r}")
        axes = [g.origin[k] + g.step * np.arange(g.shape[k]) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        out = np.empty((dist.shape[0], grid.shape[0]), dtype=np.float32)
        out[:, g.free] = clean
        blocked = np.flatnonzero(~g.free)
        if blocked.size:
            node, gap = g.nearest(grid[blocked])
            out[:, blocked] = clean[:, node] + gap[None, :]
        return out.reshape(dist.shape[0], *g.shape)
    value = wall if fill is None else float(fill)
    out = np.full((dist.shape[0], int(np.prod(g.shape))), value, dtype=np.float32)
    out[:, g.free] = np.where(np.isfinite(dist), dist, value)
    return out.reshape(dist.shape[0], *g.shape)


def trilinear_cell(shape: tuple[int, ...], origin: Any, step: float, x: Any) -> tuple[Any, Any]:
    """The trilinear cell of each query ``x`` (..., 3) on a grid of ``shape`` (nx, ny, nz): its
    lowest corner's integer indices (..., 3), always in [0, n - 2], and the fractions (..., 3)
    in [0, 1] along each axis. Queries outside the grid are clamped to its nearest face."""
    x = jnp.asarray(x)
    u = (x - jnp.broadcast_to(origin, x.shape)) / step  # explicit: no implicit rank promotion
    hi = jnp.broadcast_to((jnp.asarray(shape) - 1).astype(u.dtype) - 1e-6, u.shape)
    u = jnp.clip(u, 0.0, hi)
    i0 = jnp.floor(u).astype(jnp.int32)
    return i0, u - i0


CORNERS = tuple(itertools.product((0, 1), repeat=3))


def corner_weight(f: Any, d: tuple[int, int, int]) -> Any:
    """The trilinear weight of corner offset ``d`` for fractions ``f`` (..., 3)."""
    return (
        (f[..., 0] if d[0] else 1 - f[..., 0])
        * (f[..., 1] if d[1] else 1 - f[..., 1])
        * (f[..., 2] if d[2] else 1 - f[..., 2])
    )


def trilinear_corners(
    shape: tuple[int, ...], origin: Any, step: float, x: Any
) -> list[tuple[Any, Any]]:
    """The eight ``(index, weight)`` corners of the trilinear cell of each query ``x`` (..., 3)
    on a grid of ``shape`` (nx, ny, nz): integer indices (..., 3) and weights (...,) that sum to
    1. Queries outside the grid are clamped to its nearest face."""
    i0, f = trilinear_cell(shape, origin, step, x)
    return [
        (i0 + jnp.broadcast_to(jnp.asarray(d, dtype=jnp.int32), i0.shape), corner_weight(f, d))
        for d in CORNERS
    ]


def trilinear(
    grid: Float[Array, "C nx ny nz"],
    origin: Float[Array, " 3"],
    step: float,
    x: Float[Array, " 3"],
) -> Float[Array, " C"]:
    """Trilinear interpolation of C fields at one point (pure JAX, differentiable in ``x``);
    points outside the grid take the value at the nearest grid face."""
    out = jnp.zeros(grid.shape[0], dtype=grid.dtype)
    for i, w in trilinear_corners(grid.shape[1:], origin, step, x):
        out = out + w * grid[:, i[0], i[1], i[2]]
    return out
