"""Object geometry: rest shapes and distances, grasp sets, grasp geometry, stretch ratio,
stretching-avoidance vectors.

Rest-shape helpers (NumPy, run once when an object is described) sit beside pure JAX functions of
the current configuration (jit-compatible, used inside the control loop).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jaxtyping import Array, Bool, Float, Int

from dirigid_jax import _checks
from dirigid_jax._math import safe_normalize
from dirigid_jax._pytree import pytree_dataclass

# A point is "held" by a gripper when its rest distance to the gripper's grasp set is below this
# (DESIGN §4: rho < 1e-5 m).
HELD_DISTANCE = 1e-5


# ----------------------------------------------------------------------------------------------
# Rest shapes (NumPy, static)
# ----------------------------------------------------------------------------------------------


def rope_rest_positions(
    num_points: int,
    segment_length: float,
    start: Sequence[float] = (0.0, 0.0, 0.0),
    direction: Sequence[float] = (1.0, 0.0, 0.0),
) -> np.ndarray:
    """(P, 3) positions of a straight rope: ``num_points`` nodes ``segment_length`` apart."""
    if int(num_points) < 2:
        raise ValueError(f"num_points: expected an integer >= 2, got {num_points}")
    if not segment_length > 0:
        raise ValueError(f"segment_length: expected a positive length, got {segment_length}")
    d = np.asarray(direction, dtype=float)
    if d.shape != (3,) or np.linalg.norm(d) < 1e-12:
        raise ValueError("direction: expected a non-zero 3-vector")
    d = d / np.linalg.norm(d)
    s = np.arange(int(num_points))[:, None] * float(segment_length)
    return np.asarray(start, dtype=float)[None, :] + s * d[None, :]


def rope_edges(num_points: int) -> np.ndarray:
    """(P - 1, 2) consecutive node pairs of a rope."""
    i = np.arange(int(num_points) - 1)
    return np.stack([i, i + 1], axis=1)


def cloth_rest_positions(
    num_x: int,
    num_y: int,
    size_x: float,
    size_y: float,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """(num_x * num_y, 3) grid vertices of a flat cloth in the z = origin[2] plane.

    Vertex ``(ix, iy)`` has index ``ix * num_y + iy`` (x-major), spacing ``size / (num - 1)``.
    """
    if int(num_x) < 2 or int(num_y) < 2:
        raise ValueError(f"num_x, num_y: expected integers >= 2, got {num_x}, {num_y}")
    if not (size_x > 0 and size_y > 0):
        raise ValueError(f"size_x, size_y: expected positive sizes, got {size_x}, {size_y}")
    xs = np.linspace(0.0, size_x, int(num_x))
    ys = np.linspace(0.0, size_y, int(num_y))
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return pts + np.asarray(origin, dtype=float)[None, :]


def cloth_edges(num_x: int, num_y: int, diagonals: bool = False) -> np.ndarray:
    """Structural grid edges (and shear diagonals if asked) of :func:`cloth_rest_positions`."""
    idx = np.arange(num_x * num_y).reshape(num_x, num_y)
    e = [
        np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1),
        np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
    ]
    if diagonals:
        e.append(np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], axis=1))
        e.append(np.stack([idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], axis=1))
    return np.concatenate(e, axis=0)


def euclidean_rest_distances(rest_positions: Any) -> np.ndarray:
    """(P, P) rest distances of a straight rope or a flat cloth (geodesic = Euclidean)."""
    x = np.asarray(rest_positions, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"rest_positions: expected shape (P, 3), got {x.shape}")
    return np.sqrt(np.maximum(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1), 0.0))


def _edge_graph(x: np.ndarray, e: np.ndarray) -> scipy.sparse.csr_matrix:
    """Sparse graph of the rest mesh, edges weighted by their rest length."""
    w = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    return scipy.sparse.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(x), len(x))).tocsr()


def mesh_rest_distances(rest_positions: Any, edges: Any) -> np.ndarray:
    """(P, P) geodesic rest distances: shortest paths along the rest mesh's edges."""
    x = np.asarray(rest_positions, dtype=float)
    e = np.asarray(edges)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"rest_positions: expected shape (P, 3), got {x.shape}")
    if e.ndim != 2 or e.shape[1] != 2 or not np.issubdtype(e.dtype, np.integer):
        raise ValueError(f"edges: expected an integer array of shape (E, 2), got {e.shape}")
    if e.size and (e.min() < 0 or e.max() >= len(x)):
        raise ValueError(f"edges: indices must lie in [0, {len(x)})")
    dist = scipy.sparse.csgraph.shortest_path(_edge_graph(x, e), method="D", directed=False)
    if not np.all(np.isfinite(dist)):
        raise ValueError("edges: the rest mesh is not connected (some geodesic distances are inf)")
    return dist


# ----------------------------------------------------------------------------------------------
# Grasp sets
# ----------------------------------------------------------------------------------------------


def grasp_from_indices(num_points: int, indices_per_gripper: Sequence[Sequence[int]]) -> np.ndarray:
    """(G, P) bool grasp matrix from one list of held point indices per gripper."""
    g = np.zeros((len(indices_per_gripper), int(num_points)), dtype=bool)
    for k, held in enumerate(indices_per_gripper):
        idx = np.atleast_1d(np.asarray(held, dtype=int))
        if idx.size == 0:
            raise ValueError(f"indices_per_gripper: gripper {k} holds no point")
        if idx.min() < 0 or idx.max() >= num_points:
            raise ValueError(
                f"indices_per_gripper: gripper {k} has indices outside [0, {num_points})"
            )
        g[k, idx] = True
    return g


def grasp_from_radius(points: Any, gripper_pos: Any, radius: float) -> np.ndarray:
    """(G, P) bool: every point within ``radius`` of each gripper centre (the paper's cloth grasp)."""
    p = np.asarray(points, dtype=float)
    x = np.asarray(gripper_pos, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected shape (P, 3), got {p.shape}")
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"gripper_pos: expected shape (G, 3), got {x.shape}")
    if not radius > 0:
        raise ValueError(f"radius: expected a positive radius, got {radius}")
    g = np.linalg.norm(p[None, :, :] - x[:, None, :], axis=-1) <= radius
    empty = np.flatnonzero(~g.any(axis=1))
    if empty.size:
        raise ValueError(f"radius: gripper {int(empty[0])} holds no point within {radius} m")
    return g


@pytree_dataclass
class GraspGeometry:
    """Per point and gripper: nearest held point c(i, g), its rest distance rho, influence theta."""

    closest: Int[Array, "P G"]
    rho: Float[Array, "P G"]
    theta: Float[Array, "P G"]


def grasp_geometry(rest_distances: Float[Array, "P P"], grasp: Bool[Array, "G P"]) -> GraspGeometry:
    """c(i, g) = argmin_{j held by g} rest[i, j], rho = that minimum, theta from DESIGN §4.

    theta_ig is proportional to 1 / rho_ig and sums to 1 over grippers; a point held by gripper g
    (rho < 1e-5) has theta = 1 for g, split equally if several grippers hold it.
    """
    rest = jnp.asarray(rest_distances)
    g = jnp.asarray(grasp, dtype=bool)
    masked = jnp.where(g[:, None, :], rest[None, :, :], jnp.inf)  # (G, P, P)
    closest = jnp.argmin(masked, axis=-1).T  # (P, G)
    rho = jnp.min(masked, axis=-1).T
    held = rho < HELD_DISTANCE
    any_held = jnp.any(held, axis=1, keepdims=True)
    n_held = jnp.maximum(jnp.sum(held, axis=1, keepdims=True), 1)
    inv = 1.0 / jnp.where(held, 1.0, rho)
    theta = jnp.where(
        any_held, (held / n_held).astype(rho.dtype), inv / jnp.sum(inv, axis=1, keepdims=True)
    )
    return GraspGeometry(closest=closest, rho=rho, theta=theta)


# ----------------------------------------------------------------------------------------------
# Stretch ratio (Eq. 11)
# ----------------------------------------------------------------------------------------------


def stretch_ratio_core(
    points: Float[Array, "P 3"], rest_distances: Float[Array, "P P"], chunk: int = 256
) -> Float[Array, ""]:
    """max_{i != j, rest > 0} |p_i - p_j| / rest[i, j], computed ``chunk`` rows at a time.

    Memory is O(chunk * P), so a 1500-point cloth never builds a (P, P, 3) difference tensor.
    """
    p = jnp.asarray(points)
    rest = jnp.asarray(rest_distances, dtype=p.dtype)
    num = p.shape[0]
    chunk = max(1, min(int(chunk), num))
    pad = (-num) % chunk
    rows = jnp.pad(jnp.arange(num), (0, pad), constant_values=-1).reshape(-1, chunk)
    sq = jnp.sum(p * p, axis=1)

    def block(idx: Int[Array, " C"]) -> Float[Array, ""]:
        valid = idx >= 0
        i = jnp.where(valid, idx, 0)
        # |pi - pj|^2 = |pi|^2 + |pj|^2 - 2 pi.pj: one (C, P) matrix product per block.
        d2 = sq[i][:, None] + sq[None, :] - 2.0 * (p[i] @ p.T)
        d = jnp.sqrt(jnp.maximum(d2, 0.0))
        r = rest[i]
        ok = valid[:, None] & (r > 0) & (i[:, None] != jnp.arange(num)[None, :])
        return jnp.max(jnp.where(ok, d / jnp.where(ok, r, 1.0), 0.0))

    return jnp.max(jax.lax.map(block, rows))


_stretch_ratio_jit = jax.jit(stretch_ratio_core, static_argnames=("chunk",))


def stretch_ratio(points: Any, rest_distances: Any, chunk: int = 256) -> jax.Array:
    """Stretch ratio gamma of Eq. 11: the largest ratio of current to rest distance over pairs."""
    dims: dict[str, int] = {}
    p = _checks.array("points", points, ("P", 3), dims)
    r = _checks.rest_distances("rest_distances", rest_distances, dims)
    return _stretch_ratio_jit(p, r, chunk=chunk)


# ----------------------------------------------------------------------------------------------
# Stretching-avoidance vectors (DESIGN §5)
# ----------------------------------------------------------------------------------------------


@pytree_dataclass
class StretchingPairs:
    """For every ordered gripper pair (g, k), g != k: the anchor I_g and its geodesic neighbour.

    ``anchor[m]`` is the point held by ``gripper[m]`` nearest in rest distance to the points held
    by ``other[m]``; ``neighbour[m]`` the object point one rest edge length from it along the rest
    geodesic toward I_k. ``u = normalize(p[neighbour] - p[anchor])``.
    """

    gripper: Int[Array, " M"]
    other: Int[Array, " M"]
    anchor: Int[Array, " M"]
    neighbour: Int[Array, " M"]


def stretching_pairs(
    rest_positions: Any,
    rest_distances: Any,
    grasp: Any,
    edge_length: float | None = None,
    edges: Any = None,
) -> StretchingPairs:
    """Static indices for the stretching-avoidance vectors of every ordered gripper pair.

    With ``edges`` (a rest mesh) the neighbour is the next vertex on the shortest rest path from
    I_g to I_k. Without, the rest shape is a line or a plane and the geodesic is the straight rest
    segment: the neighbour is the vertex (other than I_g) nearest to the point ``edge_length``
    along it. ``edge_length`` defaults to the smallest non-zero rest distance.
    """
    x = np.asarray(rest_positions, dtype=float)
    rest = np.asarray(rest_distances, dtype=float)
    g = np.asarray(grasp, dtype=bool)
    num_g, num_p = g.shape
    if x.shape != (num_p, 3) or rest.shape != (num_p, num_p):
        raise ValueError(
            f"rest_positions, rest_distances: expected shapes ({num_p}, 3) and ({num_p}, {num_p}), "
            f"got {x.shape} and {rest.shape}"
        )
    if edge_length is None:
        pos = rest[rest > 0]
        edge_length = float(pos.min()) if pos.size else 0.0
    predecessors = None
    if edges is not None:
        _, predecessors = scipy.sparse.csgraph.shortest_path(
            _edge_graph(x, np.asarray(edges)), method="D", directed=False, return_predecessors=True
        )
    rows: list[tuple[int, int, int, int]] = []
    for a in range(num_g):
        for b in range(num_g):
            if a == b:
                continue
            ia = np.flatnonzero(g[a])
            ib = np.flatnonzero(g[b])
            sub = rest[np.ix_(ia, ib)]
            r, c = np.unravel_index(np.argmin(sub), sub.shape)
            anchor, target = int(ia[r]), int(ib[c])
            if predecessors is not None:
                # Walk back from the target to the vertex right after the anchor.
                n = target
                while predecessors[anchor, n] != anchor and predecessors[anchor, n] >= 0:
                    n = int(predecessors[anchor, n])
            else:
                direction = x[target] - x[anchor]
                length = np.linalg.norm(direction)
                goal = x[anchor] + (edge_length / length if length > 0 else 0.0) * direction
                dist = np.linalg.norm(x - goal[None, :], axis=1)
                dist[anchor] = np.inf
                n = int(np.argmin(dist))
            rows.append((a, b, anchor, n))
    arr = np.asarray(rows, dtype=np.int32).reshape(-1, 4)
    return StretchingPairs(
        gripper=jnp.asarray(arr[:, 0]),
        other=jnp.asarray(arr[:, 1]),
        anchor=jnp.asarray(arr[:, 2]),
        neighbour=jnp.asarray(arr[:, 3]),
    )


def stretching_avoidance_vectors(
    points: Float[Array, "P 3"], pairs: StretchingPairs
) -> Float[Array, "M 3"]:
    """u_g^k for each ordered pair in ``pairs``: unit vector from I_g to its geodesic neighbour."""
    p = jnp.asarray(points)
    return safe_normalize(p[pairs.neighbour] - p[pairs.anchor])
