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
from dirigid_jax._math import safe_normalize, safe_sqrt
from dirigid_jax._pytree import pytree_dataclass

__all__ = [
    "HELD_DISTANCE",
    "SCREEN_MIN_POINTS",
    "SOFT_STRETCH_TEMPERATURE",
    "GraspGeometry",
    "PlanarBound",
    "StretchScreen",
    "StretchingPairs",
    "check_pairs",
    "cloth_edges",
    "cloth_rest_positions",
    "euclidean_rest_distances",
    "grasp_from_indices",
    "grasp_from_radius",
    "grasp_geometry",
    "mesh_rest_distances",
    "planar_bound",
    "planar_edge_ratio",
    "planar_sigma_max",
    "rope_edges",
    "rope_rest_positions",
    "soft_stretch_ratio",
    "soft_stretch_ratio_core",
    "stretch_exceeds_core",
    "stretch_ratio",
    "stretch_ratio_core",
    "stretch_screen",
    "stretching_avoidance_vectors",
    "stretching_pairs",
]

# A point is "held" by a gripper when its rest distance to the gripper's grasp set is below this
# (rho < 1e-5 m; docs/models.md).
HELD_DISTANCE = 1e-5


# ----------------------------------------------------------------------------------------------
# Rest shapes (NumPy, static)
# ----------------------------------------------------------------------------------------------


def _vec3(name: str, v: Any) -> np.ndarray:
    return np.asarray(_checks.array(name, v, (3,), convert=False), dtype=float)


def rope_rest_positions(
    num_points: int,
    segment_length: float,
    start: Sequence[float] = (0.0, 0.0, 0.0),
    direction: Sequence[float] = (1.0, 0.0, 0.0),
) -> np.ndarray:
    """(P, 3) positions of a straight rope: ``num_points`` (>= 2) nodes ``segment_length`` (m)
    apart, from ``start`` along ``direction`` (normalised)."""
    n = _checks.integer_setting("num_points", num_points, 2)
    length = _checks.setting("segment_length", segment_length, 0.0, strict=True)
    d = _checks.unit_vector("direction", direction)
    s = np.arange(n)[:, None] * length
    return _vec3("start", start)[None, :] + s * d[None, :]


def rope_edges(num_points: int) -> np.ndarray:
    """(P - 1, 2) consecutive node pairs of a rope of ``num_points`` (>= 2) nodes."""
    i = np.arange(_checks.integer_setting("num_points", num_points, 2) - 1)
    return np.stack([i, i + 1], axis=1)


def cloth_rest_positions(
    num_x: int,
    num_y: int,
    size_x: float,
    size_y: float,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """(num_x * num_y, 3) grid vertices of a flat cloth in the z = origin[2] plane (m).

    Vertex ``(ix, iy)`` has index ``ix * num_y + iy`` (x-major), spacing ``size / (num - 1)``.
    """
    nx = _checks.integer_setting("num_x", num_x, 2)
    ny = _checks.integer_setting("num_y", num_y, 2)
    sx = _checks.setting("size_x", size_x, 0.0, strict=True)
    sy = _checks.setting("size_y", size_y, 0.0, strict=True)
    xs = np.linspace(0.0, sx, nx)
    ys = np.linspace(0.0, sy, ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    return pts + _vec3("origin", origin)[None, :]


def cloth_edges(num_x: int, num_y: int, diagonals: bool = False) -> np.ndarray:
    """Structural grid edges (and shear diagonals if asked) of :func:`cloth_rest_positions`."""
    nx = _checks.integer_setting("num_x", num_x, 2)
    ny = _checks.integer_setting("num_y", num_y, 2)
    idx = np.arange(nx * ny).reshape(nx, ny)
    e = [
        np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1),
        np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
    ]
    if _checks.boolean("diagonals", diagonals):
        e.append(np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], axis=1))
        e.append(np.stack([idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], axis=1))
    return np.concatenate(e, axis=0)


def euclidean_rest_distances(rest_positions: Any) -> np.ndarray:
    """(P, P) rest distances of a straight rope or a flat cloth (geodesic = Euclidean)."""
    x = np.asarray(
        _checks.array("rest_positions", rest_positions, ("P", 3), convert=False), dtype=float
    )
    return np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))


def _edge_graph(x: np.ndarray, e: np.ndarray) -> scipy.sparse.csr_matrix:
    """Sparse graph of the rest mesh, edges weighted by their rest length."""
    w = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    return scipy.sparse.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(x), len(x))).tocsr()


def _edges(edges: Any, num_points: int) -> np.ndarray:
    e = np.asarray(edges)
    if e.ndim != 2 or e.shape[1] != 2 or not np.issubdtype(e.dtype, np.integer):
        raise ValueError(f"edges: expected an integer array of shape (E, 2), got {e.shape}")
    if e.size and (e.min() < 0 or e.max() >= num_points):
        raise ValueError(f"edges: indices must lie in [0, {num_points})")
    if e.size and np.any(e[:, 0] == e[:, 1]):
        raise ValueError("edges: an edge joins a point to itself")
    return e


def mesh_rest_distances(rest_positions: Any, edges: Any) -> np.ndarray:
    """(P, P) geodesic rest distances: shortest paths along the rest mesh's edges (m)."""
    x = np.asarray(
        _checks.array("rest_positions", rest_positions, ("P", 3), convert=False), dtype=float
    )
    e = _edges(edges, len(x))
    dist = scipy.sparse.csgraph.shortest_path(_edge_graph(x, e), method="D", directed=False)
    if not np.all(np.isfinite(dist)):
        raise ValueError("edges: the rest mesh is not connected (some geodesic distances are inf)")
    return dist


# ----------------------------------------------------------------------------------------------
# Grasp sets
# ----------------------------------------------------------------------------------------------


def grasp_from_indices(num_points: int, indices_per_gripper: Sequence[Sequence[int]]) -> np.ndarray:
    """(G, P) bool grasp matrix from one list of held point indices per gripper."""
    n = _checks.integer_setting("num_points", num_points, 1)
    if isinstance(indices_per_gripper, (str, bytes)) or len(indices_per_gripper) == 0:
        raise ValueError("indices_per_gripper: expected one list of point indices per gripper")
    g = np.zeros((len(indices_per_gripper), n), dtype=bool)
    for k, held in enumerate(indices_per_gripper):
        idx = np.atleast_1d(np.asarray(held))
        if idx.size == 0:
            raise ValueError(f"indices_per_gripper: gripper {k} holds no point")
        if not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"indices_per_gripper: gripper {k} has non-integer indices")
        if idx.min() < 0 or idx.max() >= n:
            raise ValueError(f"indices_per_gripper: gripper {k} has indices outside [0, {n})")
        g[k, idx] = True
    return g


def grasp_from_radius(points: Any, gripper_pos: Any, radius: float) -> np.ndarray:
    """(G, P) bool: every point within ``radius`` of each gripper centre (the paper's cloth grasp)."""
    dims: dict[str, int] = {}
    p = np.asarray(_checks.array("points", points, ("P", 3), dims, convert=False), dtype=float)
    x = np.asarray(
        _checks.array("gripper_pos", gripper_pos, ("G", 3), dims, convert=False), dtype=float
    )
    r = _checks.setting("radius", radius, 0.0, strict=True)
    g = np.linalg.norm(p[None, :, :] - x[:, None, :], axis=-1) <= r
    empty = np.flatnonzero(~g.any(axis=1))
    if empty.size:
        raise ValueError(f"radius: gripper {int(empty[0])} holds no point within {r} m")
    return g


@pytree_dataclass
class GraspGeometry:
    """Per point and gripper: nearest held point c(i, g), its rest distance rho, influence theta."""

    closest: Int[Array, "P G"]
    rho: Float[Array, "P G"]
    theta: Float[Array, "P G"]


def grasp_geometry(rest_distances: Float[Array, "P P"], grasp: Bool[Array, "G P"]) -> GraspGeometry:
    """c(i, g) = argmin_{j held by g} rest[i, j], rho = that minimum, theta as in docs/models.md.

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

# Default temperature of :func:`soft_stretch_ratio` (dimensionless, in units of the ratio): the
# log-sum-exp exceeds the true maximum by at most T log(P^2) (0.015 for a 1500-point cloth).
SOFT_STRETCH_TEMPERATURE = 1e-3
# Up to this many row blocks, stretch_ratio_core visits each pair of the symmetric rest matrix
# once through static slices (unrolled: the program grows with the block count); beyond, a
# loop over full rows.
MAX_TRIANGLE_BLOCKS = 16


def _pair_squares(
    p: Float[Array, "P 3"], sq: Float[Array, " P"], rest: Float[Array, "P P"], idx: Int[Array, " C"]
) -> tuple[Float[Array, "C P"], Float[Array, "C P"], Bool[Array, "C P"]]:
    """|p_i - p_j|^2 and rest[i, j] for the rows ``idx`` (-1 = padding), and the mask of real
    pairs (the diagonal, rest = 0, and the padding are masked out).

    ``p`` is centred on its centroid and ``sq = |p|^2``: the distances come from one (C, P)
    matrix product, ``|p_i - p_j|^2 = |p_i|^2 + |p_j|^2 - 2 p_i . p_j``. Centring bounds the
    rounding of that identity by ``2 eps R^2`` (R the object's size, not its distance from the
    origin): for a 0.3 x 0.5 m cloth in float32, 5e-5 relative on its 1 cm edges, wherever it
    is. 8x faster on the CPU than forming the (C, P, 3) differences (measured, P = 1500).
    """
    valid = idx >= 0
    i = jnp.where(valid, idx, 0)
    d2 = sq[i][:, None] + sq[None, :] - 2.0 * (p[i] @ p.T)
    r = rest[i]
    return d2, r, valid[:, None] & (r > 0)


def _pair_ratios(
    p: Float[Array, "P 3"], sq: Float[Array, " P"], rest: Float[Array, "P P"], idx: Int[Array, " C"]
) -> tuple[Float[Array, "C P"], Bool[Array, "C P"]]:
    """|p_i - p_j| / rest[i, j] for the rows ``idx`` (:func:`_pair_squares`) and the mask of
    real pairs. The square root is guarded, so coincident points have gradient 0 (not NaN)."""
    d2, r, ok = _pair_squares(p, sq, rest, idx)
    d = safe_sqrt(jnp.where(ok, d2, 0.0))
    return jnp.where(ok, d / jnp.where(ok, r, 1.0), 0.0), ok


def _centred(points: Any) -> tuple[Array, Array]:
    p = jnp.asarray(points)
    p = p - jnp.mean(p, axis=0, keepdims=True)
    return p, jnp.sum(p * p, axis=1)


def _row_blocks(num: int, chunk: int) -> Int[Array, "B C"]:
    chunk = max(1, min(int(chunk), num))
    pad = (-num) % chunk
    return jnp.pad(jnp.arange(num), (0, pad), constant_values=-1).reshape(-1, chunk)


def _triangle_squares(p: Array, sq: Array, chunk: int) -> list[tuple[int, int, Array]]:
    """``(a, b, |p_i - p_j|^2)`` for each row block [a, b) against the columns from a on: every
    pair of a symmetric matrix once, through static slices (``p`` centred, ``sq = |p|^2``)."""
    num = p.shape[0]
    out = []
    for a in range(0, num, chunk):
        b = min(a + chunk, num)
        out.append((a, b, sq[a:b, None] + sq[None, a:] - 2.0 * (p[a:b] @ p[a:].T)))
    return out


def stretch_ratio_core(
    points: Float[Array, "P 3"], rest_distances: Float[Array, "P P"], chunk: int = 256
) -> Float[Array, ""]:
    """max_{i != j} |p_i - p_j| / rest[i, j] (Eq. 11), ``chunk`` rows at a time (pure, no checks;
    ``rest_distances`` symmetric, as every validated object's is: up to
    ``MAX_TRIANGLE_BLOCKS`` blocks only the pairs i <= j are visited).

    Memory is O(chunk * P); distances from one matrix product per block on centred points
    (see :func:`_pair_squares` for the rounding bound). The gradient is the subgradient of the
    maximum that JAX defines (the ratio's gradient at the maximising pair, shared equally between
    tied pairs); it is
    finite everywhere, also at rest (every neighbour pair tied at 1) and for coincident points.
    """
    p, sq = _centred(points)
    rest = jnp.asarray(rest_distances).astype(p.dtype)
    num = p.shape[0]
    c = max(1, min(int(chunk), num))

    def squared_ratio(d2: Array, r: Array, ok: Array) -> Array:
        # The squared ratio |p_i - p_j|^2 / rest^2 per pair and one square root of the
        # maximum: no root per pair (1.6x faster at P = 1500 on the CPU, measured); the
        # maximum and its (sub)gradient are those of the ratio itself.
        return jnp.max(jnp.where(ok, jnp.maximum(d2, 0.0) / jnp.where(ok, r * r, 1.0), 0.0))

    if -(-num // c) <= MAX_TRIANGLE_BLOCKS:
        # The pairs of a symmetric matrix once: row block [a, b) against the columns from a on,
        # each block a static slice (no gather). Half the reads and the arithmetic of the full
        # rows: at P = 1500, 0.61x (float32) and 0.78x (float64) the time of the full-row loop
        # below, 0.19x / 0.26x with the gradient; the same value, the gradient the same to
        # rounding (benchmarks/stretch_ratio.py).
        best = [
            squared_ratio(d2, rest[a:b, a:], rest[a:b, a:] > 0)
            for a, b, d2 in _triangle_squares(p, sq, c)
        ]
        return safe_sqrt(jnp.max(jnp.stack(best)))

    def block(idx: Int[Array, " C"]) -> Float[Array, ""]:
        return squared_ratio(*_pair_squares(p, sq, rest, idx))

    return safe_sqrt(jnp.max(jax.lax.map(block, _row_blocks(num, c))))


def soft_stretch_ratio_core(
    points: Float[Array, "P 3"],
    rest_distances: Float[Array, "P P"],
    temperature: float = SOFT_STRETCH_TEMPERATURE,
    chunk: int = 256,
) -> Float[Array, ""]:
    """Smooth maximum of the pair ratios: ``T log sum exp(ratio / T)`` over pairs i != j (pure).

    An upper bound of :func:`stretch_ratio_core` by at most ``T log(P (P - 1))``, with a smooth
    gradient (a softmax-weighted mix of the pairs' gradients): for penalties and planners.
    """
    p, sq = _centred(points)
    rest = jnp.asarray(rest_distances).astype(p.dtype)
    t = jnp.asarray(temperature, p.dtype)
    blocks = _row_blocks(p.shape[0], chunk)
    # Shift by the exact maximum (no gradient needed through the shift: it cancels).
    top = jax.lax.stop_gradient(stretch_ratio_core(points, rest, chunk))

    def block(idx: Int[Array, " C"]) -> Float[Array, ""]:
        ratio, ok = _pair_ratios(p, sq, rest, idx)
        return jnp.sum(jnp.where(ok, jnp.exp((ratio - top) / t), 0.0))

    return top + t * jnp.log(jnp.sum(jax.lax.map(block, blocks)))


# Unit roundoff of float32 (2^-24).
_U32 = 2.0**-24
# Objects with fewer points keep the exact test alone: below one row block the screen saves
# nothing (the rest matrix of a 256-point object is 0.5 MB).
SCREEN_MIN_POINTS = 256


# Relative rest-distance error allowed in a flat object's recovered rest plane, and the margin
# by which the planar bound must clear gamma_s (covering float64 rounding of the bound itself,
# a few 1e-13 relative for a cloth 50 m from the origin: see PlanarBound).
PLANAR_REST_TOLERANCE = 1e-10
PLANAR_MARGIN = 1e-8


@pytree_dataclass
class PlanarBound:
    """A flat object's rest shape as triangles, for bounding Eq. 11's gamma from O(P) work
    (:func:`stretch_exceeds_core`; made by :func:`planar_bound`).

    Where every rest distance is the straight-line distance of points lying in one plane (a
    cloth's flat rest sheet), triangulate those rest points (Delaunay: the triangles cover their
    convex hull) and map each triangle linearly onto the current points. The straight rest
    segment between any two points i, j lies in the hull and is carried onto a curve from p_i to
    p_j, each piece stretched by at most its triangle's largest singular value sigma_T; so
    ``|p_i - p_j| <= max_T sigma_T * rest[i, j]`` (within the recovery tolerance), and
    ``max_T sigma_T <= gamma_s`` proves ``gamma <= gamma_s``. Conversely one triangle edge whose
    ratio exceeds gamma_s proves ``gamma > gamma_s``.
    """

    triangles: Int[Array, "T 3"]
    rest_inverse: Float[Array, "T 2 2"]  # inverse of [r_b - r_a, r_c - r_a] in the rest plane
    edges: Int[Array, "E 2"]
    edge_rest: Float[Array, " E"]  # the edges' rest distances, from the matrix itself


def _rest_plane(r: np.ndarray) -> np.ndarray | None:
    """Planar coordinates (P, 2) reproducing every rest distance within
    ``PLANAR_REST_TOLERANCE`` relative, or None (a rope, a curved or non-Euclidean rest shape).
    Trilateration from three anchors far apart (the last one's coordinate found linearly, with no
    square root near zero), then every pair checked."""
    a = 0
    b = int(np.argmax(r[a]))
    dab = r[a, b]
    if not dab > 0:
        return None
    ra2 = r[a] ** 2
    x = (ra2 - r[b] ** 2 + dab**2) / (2.0 * dab)
    h = ra2 - x**2
    c = int(np.argmax(h))  # the point farthest from the line ab
    if not h[c] > (1e-6 * dab) ** 2:
        return None  # (nearly) collinear: no plane to recover
    yc = np.sqrt(h[c])
    y = (ra2 - r[c] ** 2 - 2.0 * x * x[c] + x[c] ** 2 + yc**2) / (2.0 * yc)
    d2 = np.subtract.outer(x, x) ** 2  # (P, P) at a time: two such arrays at most
    d2 += np.subtract.outer(y, y) ** 2
    off = r > 0
    if not np.all(np.abs(np.sqrt(d2[off]) - r[off]) <= PLANAR_REST_TOLERANCE * r[off]):
        return None
    return np.stack([x, y], axis=1)


def planar_bound(rest_distances: Any) -> PlanarBound | None:
    """A :class:`PlanarBound` of ``rest_distances`` (float64), or None where they are not the
    distances of points in a plane (within ``PLANAR_REST_TOLERANCE``) or do not triangulate."""
    from scipy.spatial import Delaunay, QhullError

    r = np.asarray(rest_distances, dtype=np.float64)
    q = _rest_plane(r)
    if q is None:
        return None
    try:
        tri = np.asarray(Delaunay(q).simplices, dtype=np.int64)
    except QhullError:
        return None
    m = np.stack([q[tri[:, 1]] - q[tri[:, 0]], q[tri[:, 2]] - q[tri[:, 0]]], axis=-1)  # (T, 2, 2)
    keep = np.abs(np.linalg.det(m)) > 1e-12 * float(r.max()) ** 2
    tri, m = tri[keep], m[keep]  # slivers cover no area (a segment on one lies on others)
    if len(tri) == 0:
        return None
    edges = np.unique(
        np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [0, 2]]]), 1), axis=0
    )
    return PlanarBound(
        triangles=jnp.asarray(tri),
        rest_inverse=jnp.asarray(np.linalg.inv(m)),
        edges=jnp.asarray(edges),
        edge_rest=jnp.asarray(r[edges[:, 0], edges[:, 1]]),
    )


def _rows(p: Array, idx: Array) -> Array:
    """``p[idx]`` for indices known to lie in range (the bound's own): ``jnp.take``'s "fill"
    gather, which XLA's CPU backend ran 2.8x faster than indexing's clamped one (P = 1 500,
    2 842 rows; measured)."""
    return jnp.take(p, idx, axis=0, mode="fill")


def planar_sigma_max(points: Float[Array, "P 3"], bound: PlanarBound) -> Float[Array, ""]:
    """max over the triangles of the largest singular value of the linear map from the rest
    triangle onto the current one (pure; see :class:`PlanarBound`). Written elementwise: XLA's
    CPU batched 3 x 2 by 2 x 2 products cost several times the rest of the bound."""
    p, _ = _centred(points)
    t = bound.triangles
    pa = _rows(p, t[:, 0])
    u, v = _rows(p, t[:, 1]) - pa, _rows(p, t[:, 2]) - pa  # (T, 3): current edges from vertex a
    m = bound.rest_inverse.astype(p.dtype)
    f0 = u * m[:, 0, 0, None] + v * m[:, 1, 0, None]  # F = [u v] M, column by column
    f1 = u * m[:, 0, 1, None] + v * m[:, 1, 1, None]
    c11 = jnp.sum(f0 * f0, axis=1)
    c22 = jnp.sum(f1 * f1, axis=1)
    c12 = jnp.sum(f0 * f1, axis=1)
    lam = 0.5 * (c11 + c22 + jnp.sqrt((c11 - c22) ** 2 + 4.0 * c12**2))  # F^T F's largest
    return jnp.sqrt(jnp.max(lam))


def planar_edge_ratio(points: Float[Array, "P 3"], bound: PlanarBound) -> Float[Array, ""]:
    """The largest |p_i - p_j| / rest[i, j] over the triangles' edges (pure)."""
    p = jnp.asarray(points)
    d = _rows(p, bound.edges[:, 0]) - _rows(p, bound.edges[:, 1])
    return jnp.sqrt(jnp.max(jnp.sum(d * d, axis=1) / bound.edge_rest.astype(p.dtype) ** 2))


@pytree_dataclass
class StretchScreen:
    """The squared rest distances in float32, for deciding Eq. 11's ``gamma > gamma_s`` from
    half the memory (:func:`stretch_exceeds_core`); made from the object's float64 rest
    distances by :func:`stretch_screen`, and only valid beside them. For a flat object also its
    :class:`PlanarBound`, which decides most states from O(P) work before the screen runs."""

    rest_squared: Float[Array, "P P"]  # float32
    rest_squared_max: Float[Array, ""]  # float64, the largest entry before rounding
    planar: PlanarBound | None = None


def stretch_screen(rest_distances: Any) -> StretchScreen | None:
    """A :class:`StretchScreen` of ``rest_distances`` (float64, symmetric), or None where the
    screen does not apply (fewer than ``SCREEN_MIN_POINTS`` points, more than the triangle
    loop's ``MAX_TRIANGLE_BLOCKS`` blocks of 256, float32 input, or a non-zero rest distance
    below 1e-15 m, whose square float32 would flush to zero)."""
    r = np.asarray(rest_distances)
    num = r.shape[0]
    if r.dtype != np.float64 or num < SCREEN_MIN_POINTS or -(-num // 256) > MAX_TRIANGLE_BLOCKS:
        return None
    nonzero = r[r > 0]
    if nonzero.size and nonzero.min() < 1e-15:
        return None
    r2 = r * r
    return StretchScreen(
        rest_squared=jnp.asarray(r2.astype(np.float32)),
        rest_squared_max=jnp.asarray(r2.max(), jnp.float64),
        planar=planar_bound(r),
    )


def _screen_margin(
    points: Float[Array, "P 3"], screen: StretchScreen, gamma_s: float, chunk: int = 256
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """``m``, the float32 maximum of ``|p_i - p_j|^2 - gamma_s^2 rest_ij^2`` over the pairs
    i < j, and ``delta``, a bound on its rounding error: the exact maximum lies in
    ``[m - delta, m + delta]``.

    The bound, in units of u = 2^-24 and S = max_i |p_i|^2 (p centred in float64, so every
    |p_i - p_j|^2 <= 4 S): rounding p to float32 moves a squared distance by at most 8 u S;
    each |p_i|^2 and p_i . p_j of three products carries at most 3 u S (6 u S for the two
    squares, 6 u S for twice the product); the two sums of terms up to 4 S add 4 u S each;
    the rounding of rest^2 and gamma_s^2 to float32 and their product 3 u gamma_s^2 R
    (R = max rest^2), and the final difference u (4 S + gamma_s^2 R): in all at most
    ``30 u S + 4 u gamma_s^2 R``. ``delta`` is 64 u (4 S + gamma_s^2 R), over 8x that.
    """
    p64, sq64 = _centred(points)
    p = p64.astype(jnp.float32)
    sq = jnp.sum(p * p, axis=1)
    g2 = float(gamma_s) ** 2
    best = []
    for a, b, d2 in _triangle_squares(p, sq, chunk):
        r2 = screen.rest_squared[a:b, a:]
        best.append(jnp.max(jnp.where(r2 > 0, d2 - np.float32(g2) * r2, -jnp.inf)))
    m = jnp.max(jnp.stack(best)).astype(p64.dtype)
    big = jnp.max(sq64)
    delta = 64.0 * _U32 * (4.0 * big + g2 * screen.rest_squared_max.astype(p64.dtype))
    return m, delta


def stretch_exceeds_core(
    points: Float[Array, "P 3"],
    rest_distances: Float[Array, "P P"],
    screen: StretchScreen,
    gamma_s: float,
) -> Bool[Array, ""]:
    """``stretch_ratio_core(points, rest_distances) > gamma_s``, the same answer from O(P) work
    where the screen's planar bounds decide it, else from half the memory where float32 decides
    it (pure, no checks; ``gamma_s`` static).

    A flat object's :class:`PlanarBound` decides first wherever its bounds clear ``gamma_s``
    (cloth 30 x 50: 0.23 against 0.68 ms for the screen alone, measured). Otherwise the float32
    margin of :func:`_screen_margin` decides wherever it lies farther than its rounding bound
    from zero; within it (a pair within about 1e-5 of ``gamma_s``'s ratio) the exact float64
    test runs instead, through ``lax.cond``. Under ``vmap`` over states the conditions are
    batched and every branch runs.
    """

    def screened() -> Bool[Array, ""]:
        m, delta = _screen_margin(points, screen, gamma_s)
        return jax.lax.cond(
            jnp.abs(m) <= delta,
            lambda: stretch_ratio_core(points, rest_distances) > gamma_s,
            lambda: m > 0,
        )

    if screen.planar is None:
        return screened()
    # A flat object: the planar bound proves gamma <= gamma_s, or one edge proves gamma >
    # gamma_s, each with a margin far above its rounding; between the two the screen decides.
    g = float(gamma_s)
    slack = planar_sigma_max(points, screen.planar) <= g / (
        1.0 + PLANAR_REST_TOLERANCE + PLANAR_MARGIN
    )
    stretched = planar_edge_ratio(points, screen.planar) > g * (1.0 + PLANAR_MARGIN)
    return jax.lax.cond(slack | stretched, lambda: stretched, screened)


_stretch_ratio_jit = jax.jit(stretch_ratio_core, static_argnames=("chunk",))
_soft_stretch_ratio_jit = jax.jit(soft_stretch_ratio_core, static_argnames=("chunk",))


def _stretch_inputs(points: Any, rest_distances: Any, chunk: Any) -> tuple[Any, Any, int]:
    dims: dict[str, int] = {}
    p = _checks.array("points", points, ("P", 3), dims)
    r = _checks.rest_distances("rest_distances", rest_distances, dims)
    c = _checks.integer_setting("chunk", chunk, 1)
    if dims["P"] < 2:
        raise ValueError(f"points: expected at least 2 points, got {dims['P']}")
    return p, r, c


def stretch_ratio(points: Any, rest_distances: Any, chunk: int = 256) -> jax.Array:
    """Stretch ratio gamma of Eq. 11: the largest ratio of current to rest distance over pairs.

    Args:
        points: (P, 3) current positions (m).
        rest_distances: (P, P) geodesic rest distances (m), symmetric, zero only on the diagonal.
        chunk: rows per block (memory O(chunk * P)); an integer >= 1.

    Returns:
        A scalar in the dtype of ``points``. Differentiable (see :func:`stretch_ratio_core`);
        works under ``jit``/``vmap``/``grad`` (value checks step aside when traced).
    """
    p, r, c = _stretch_inputs(points, rest_distances, chunk)
    return _stretch_ratio_jit(p, r, chunk=c)


def soft_stretch_ratio(
    points: Any,
    rest_distances: Any,
    temperature: float = SOFT_STRETCH_TEMPERATURE,
    chunk: int = 256,
) -> jax.Array:
    """Log-sum-exp smooth maximum of the pair ratios (see :func:`soft_stretch_ratio_core`).

    ``temperature`` > 0 (ratio units): the result exceeds Eq. 11's gamma by at most
    ``temperature * log(P (P - 1))``.
    """
    p, r, c = _stretch_inputs(points, rest_distances, chunk)
    t = _checks.setting("temperature", temperature, 0.0, strict=True)
    return _soft_stretch_ratio_jit(p, r, t, chunk=c)


# ----------------------------------------------------------------------------------------------
# Stretching-avoidance vectors (Eq. 12-13; docs/controllers.md)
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
    dims: dict[str, int] = {}
    x = np.asarray(_checks.array("rest_positions", rest_positions, ("P", 3), dims, convert=False))
    rest = np.asarray(_checks.rest_distances("rest_distances", rest_distances, dims))
    g = np.asarray(_checks.grasp("grasp", grasp, dims))
    num_g = g.shape[0]  # one gripper: no pairs (M = 0)
    if edge_length is not None:
        edge_length = _checks.setting("edge_length", edge_length, 0.0, strict=True)
    if edge_length is None:
        pos = rest[rest > 0]
        edge_length = float(pos.min()) if pos.size else 0.0
    predecessors = None
    if edges is not None:
        _, predecessors = scipy.sparse.csgraph.shortest_path(
            _edge_graph(x, _edges(edges, len(x))),
            method="D",
            directed=False,
            return_predecessors=True,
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


def check_pairs(pairs: StretchingPairs, grasp: Any) -> None:
    """Cross-check ``pairs`` against an object's (G, P) grasp: indices in range, every anchor
    held by its gripper. Raises ``ValueError`` naming ``pairs`` (pairs from another object)."""
    if not isinstance(pairs, StretchingPairs):
        raise ValueError(f"pairs: expected StretchingPairs, got {type(pairs).__name__}")
    g = np.asarray(grasp, dtype=bool)
    num_g, num_p = g.shape
    cols = {f: np.asarray(getattr(pairs, f)) for f in ("gripper", "other", "anchor", "neighbour")}
    m = cols["gripper"].shape
    if any(c.shape != m or c.ndim != 1 for c in cols.values()):
        raise ValueError("pairs: expected four index vectors of one length (M,)")
    if m[0] != num_g * (num_g - 1):
        raise ValueError(
            f"pairs: expected {num_g * (num_g - 1)} ordered gripper pairs for G = {num_g} "
            f"grippers, got {m[0]} (pairs built for another object?)"
        )
    for f, limit in (("gripper", num_g), ("other", num_g), ("anchor", num_p), ("neighbour", num_p)):
        c = cols[f]
        if c.size and (c.min() < 0 or c.max() >= limit):
            raise ValueError(
                f"pairs.{f}: indices must lie in [0, {limit}) for this object, got "
                f"[{int(c.min())}, {int(c.max())}] (pairs built for another object?)"
            )
    if np.any(cols["gripper"] == cols["other"]):
        raise ValueError("pairs: a pair joins a gripper with itself")
    if not np.all(g[cols["gripper"], cols["anchor"]]):
        raise ValueError(
            "pairs.anchor: every anchor must be a point held by its gripper in this object's grasp "
            "(pairs built for another object?)"
        )


def stretching_avoidance_vectors(
    points: Float[Array, "P 3"], pairs: StretchingPairs
) -> Float[Array, "M 3"]:
    """u_g^k for each ordered pair in ``pairs``: unit vector from I_g to its geodesic neighbour."""
    p = jnp.asarray(points)
    return safe_normalize(p[pairs.neighbour] - p[pairs.anchor])
