"""Nearest feasible twist: ``argmin |x - x0|^2  s.t.  x in C`` -- the one solver boundary.

Three backends (:class:`~dirigid_jax.options.Backend`) behind :func:`project`:

* ``"clarabel"``: Clarabel's direct API (an SOCP with one non-negative cone for the collision
  half-spaces, one second-order cone per velocity ball, one per stretching cone). A
  :class:`ClarabelProjector` keeps a persistent solver per cone structure; while the constraints
  stay the same (every projection of one controller call) it only updates ``q``. Its
  interior-point answer is refined by :func:`polish` (Newton steps on the active set's KKT
  system). It runs on the host; inside ``jit`` it is reached through :func:`jax.pure_callback`
  (:func:`project_clarabel_in_jit`) -- the documented jit boundary.
* ``"jax"``: entirely in ``jit``. Where :func:`separable` holds (no active stretching cone, each
  gripper's ball cut by at most one half-space of its own: the controllers' sets while the
  object is slack) the exact answer in closed form (:func:`project_ball_halfspace`); otherwise
  Dykstra's alternating projections onto the balls, the half-spaces and the cones, a
  bounded number of sweeps. If they do not reach the tolerance it reports
  so and falls back to Clarabel through the same callback (status ``FALLBACK``).
* ``"dykstra"``: the same without the fallback (``NOT_CONVERGED`` where ``"jax"`` would
  fall back): no host callback, so the programs that use it can be kept by JAX's persistent
  compilation cache and serialized by ``jax.export``.

Solver status is data (:class:`~dirigid_jax.results.Status`, an ``int32`` in the result), never
an exception. An empty feasible set gives ``INFEASIBLE`` and the safe command x = 0.

The persistent solvers are a cache, not state that changes answers: a solver is reused only for
the very same constraint data (then only the linear cost changes), and rebuilt otherwise.
"""

from __future__ import annotations

import threading
from typing import Any

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
from jaxtyping import Array, Float

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm, safe_normalize
from dirigid_jax.constraints import ConstraintSet, max_violation
from dirigid_jax.options import Backend, VelocityBound, resolve
from dirigid_jax.results import ProjectionResult, Status

__all__ = [
    "DEFAULT_PROJECTOR",
    "DYKSTRA_STEP_TOL",
    "DYKSTRA_SWEEPS",
    "FEASIBILITY_TOL",
    "LOOP_PROJECTOR",
    "RETRY_TOL",
    "ClarabelProjector",
    "polish",
    "project",
    "project_ball_halfspace",
    "project_clarabel_host",
    "project_clarabel_in_jit",
    "project_dykstra",
    "project_in_jit",
    "separable",
]

# Feasibility tolerance of a projection (velocity units, m/s or rad/s). Clarabel is run at
# 1e-14 gap/feasibility tolerances (an interior-point solution of a strongly convex QP is
# accurate to about sqrt(tol) in x: 1e-10 left 1e-6 errors, 1e-14 leaves about 1e-8); Dykstra
# stops when every constraint holds within this and a sweep moves x by less than 1e-11.
FEASIBILITY_TOL = 1e-9
DYKSTRA_SWEEPS = 500
# Clarabel's tolerance for the one retry of a solve that stopped on a numerical error.
RETRY_TOL = 1e-10
DYKSTRA_STEP_TOL = 1e-11


def _balls(n: int, per_gripper: bool) -> list[np.ndarray]:
    """Column index sets of the velocity balls: one per gripper's 6-vector, or all of x."""
    if per_gripper:
        return [np.arange(6 * g, 6 * g + 6) for g in range(n // 6)]
    return [np.arange(n)]


# ----------------------------------------------------------------------------------------------
# Clarabel (host)
# ----------------------------------------------------------------------------------------------


def _problem(
    x0: np.ndarray,
    radius: float,
    a: np.ndarray,
    b: np.ndarray,
    cone_g: np.ndarray,
    cone_u: np.ndarray,
    cone_cos: float,
    per_gripper: bool,
) -> tuple[scipy.sparse.csc_matrix, np.ndarray, np.ndarray, list[Any]]:
    """Clarabel data: A (explicit sparsity pattern), b, q and the cones."""
    n = x0.shape[0]
    h = a.shape[0]
    m = cone_g.shape[0]
    balls = _balls(n, per_gripper)
    ball_rows = sum(len(cols) + 1 for cols in balls)
    rows = h + ball_rows + 4 * m
    dense = np.zeros((rows, n))
    mask = np.zeros((rows, n), dtype=bool)
    bb = np.zeros(rows)
    dense[:h] = a
    mask[:h] = True
    bb[:h] = b
    # Each ball: s = [r; x_B] in SOC(|B| + 1)  <=>  A = [0; -I_B], b = [r; 0].
    r0 = h
    for cols in balls:
        bb[r0] = radius
        dense[r0 + 1 + np.arange(len(cols)), cols] = -1.0
        mask[r0 + 1 + np.arange(len(cols)), cols] = True
        r0 += len(cols) + 1
    # Cones: s = [u . v_g; s_s v_g] in SOC(4)  <=>  s_s |v_g| <= u . v_g.
    for k in range(m):
        r0 = h + ball_rows + 4 * k
        cols = 6 * int(cone_g[k]) + np.arange(3)
        dense[r0, cols] = -cone_u[k]
        mask[r0, cols] = True
        dense[r0 + 1 + np.arange(3), cols] = -cone_cos
        mask[r0 + 1 + np.arange(3), cols] = True
    # CSC with the structural pattern kept (explicit zeros too), so later updates fit.
    col_idx, row_idx = np.nonzero(mask.T)
    data = dense[row_idx, col_idx]
    indptr = np.concatenate([[0], np.cumsum(np.bincount(col_idx, minlength=n))])
    amat = scipy.sparse.csc_matrix((data, row_idx, indptr), shape=(rows, n))
    cones: list[Any] = []
    if h:
        cones.append(clarabel.NonnegativeConeT(h))
    cones.extend(clarabel.SecondOrderConeT(len(cols) + 1) for cols in balls)
    cones.extend(clarabel.SecondOrderConeT(4) for _ in range(m))
    return amat, bb, -x0, cones


def _clarabel_settings(tol: float, max_iter: int) -> Any:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.presolve_enable = False
    s.input_sparse_dropzeros = False
    s.tol_gap_abs = tol
    s.tol_gap_rel = tol
    s.tol_feas = tol
    s.max_iter = max_iter
    # Measured on random projections: with the default regularisation (1e-8) and kt-ratio
    # tolerance the solution was up to 5e-6 off the exact projection (Dykstra fixed points);
    # these settings bring the worst case to about 5e-7.
    s.tol_ktratio = 1e-12
    s.static_regularization_constant = 1e-12
    s.iterative_refinement_reltol = 1e-15
    s.iterative_refinement_abstol = 1e-15
    return s


def _fresh_solver(settings: Any, x0: np.ndarray, *problem: Any) -> Any:
    """A new Clarabel solver for the projection of ``x0``; ``problem`` as :func:`_problem`'s
    arguments after ``x0``."""
    amat, bb, q, cones = _problem(x0, *problem)
    p = scipy.sparse.identity(x0.shape[0], format="csc")
    return clarabel.DefaultSolver(p, q, amat, bb, cones, settings)


class ClarabelProjector:
    """Persistent Clarabel solvers, one per cone structure, updated in place between calls."""

    def __init__(self, tol: float = 1e-14, max_iter: int = 100, polish: bool = True) -> None:
        # ``polish``: Newton-refine every solution (exact to ~1e-8 instead of ~5e-6; ~0.2 ms more).
        self.polish = polish
        self._solvers: dict[tuple[int, ...], tuple[Any, tuple[Any, ...]]] = {}
        self._lock = threading.Lock()
        self._settings = _clarabel_settings(tol, max_iter)
        # At 1e-14 Clarabel stops with NumericalError or InsufficientProgress on a few
        # projections (13 of 400 random ball-and-half-space sets, measured); the same problem at
        # 1e-10 is solved ("AlmostSolved" in all 13): such a solve is retried once at that
        # tolerance by a fresh solver, then polished.
        self._retry_settings = _clarabel_settings(max(tol, RETRY_TOL), max_iter)
        self.solves = 0
        self.retries = 0

    @property
    def cached_structures(self) -> int:
        """How many cone structures have a persistent solver (the cache's size)."""
        return len(self._solvers)

    def solve(
        self,
        x0: Any,
        radius: Any,
        a: Any,
        b: Any,
        cone_g: Any,
        cone_u: Any,
        cone_cos: float,
        cone_active: bool,
        per_gripper: bool = True,
    ) -> tuple[np.ndarray, int, int]:
        """Project ``x0`` (n,) onto C given as raw arrays; returns (x, status, iterations)."""
        x0 = np.asarray(x0, dtype=float)
        n = x0.shape[0]
        a = np.asarray(a, dtype=float).reshape(-1, n)
        b = np.asarray(b, dtype=float).reshape(-1)
        if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            return np.zeros(n), int(Status.SOLVER_ERROR), 0
        if cone_active:
            cg = np.asarray(cone_g, dtype=int).reshape(-1)
            cu = np.asarray(cone_u, dtype=float).reshape(-1, 3)
        else:
            cg = np.zeros(0, dtype=int)
            cu = np.zeros((0, 3))
        # A half-space that excludes the whole ball: C is empty (cheap exact test).
        if a.shape[0] and np.any(b < -np.linalg.norm(a, axis=1) * float(radius)):
            return np.zeros(n), int(Status.INFEASIBLE), 0
        key = (n, a.shape[0], bool(per_gripper), *map(int, cg))
        raw = (float(radius), a, b, cu, float(cone_cos))
        problem = (float(radius), a, b, cg, cu, float(cone_cos), bool(per_gripper))
        with self._lock:
            cached = self._solvers.get(key)
            if cached is not None and _same(cached[1], raw):
                # Same constraints (every projection of one controller call): only q changes.
                solver = cached[0]
                solver.update(q=-x0)
            else:
                # New constraints: a fresh solver. Updating A and b in place (Clarabel 0.11)
                # converged to solutions 1e-6 off the true projection; updating q alone did not.
                solver = _fresh_solver(self._settings, x0, *problem)
                self._solvers[key] = (solver, (raw[0], a.copy(), b.copy(), cu.copy(), raw[4]))
            sol = solver.solve()
            self.solves += 1
            retried = str(sol.status) in ("NumericalError", "InsufficientProgress")
            if retried:
                sol = _fresh_solver(self._retry_settings, x0, *problem).solve()
                self.retries += 1
        status = str(sol.status)
        x = np.asarray(sol.x, dtype=float)
        if status in ("Solved", "AlmostSolved"):
            if self.polish or retried:
                x = polish(x0, x, float(radius), a, b, cg, cu, float(cone_cos), per_gripper)
            return x, int(Status.SOLVED), int(sol.iterations)
        if "Infeasible" in status and "Dual" not in status:
            return np.zeros(n), int(Status.INFEASIBLE), int(sol.iterations)
        if status in ("MaxIterations", "MaxTime"):
            return np.zeros(n), int(Status.NOT_CONVERGED), int(sol.iterations)
        return np.zeros(n), int(Status.SOLVER_ERROR), int(sol.iterations)


def _constraint_terms(
    x: np.ndarray,
    radius: float,
    a: np.ndarray,
    b: np.ndarray,
    cg: np.ndarray,
    cu: np.ndarray,
    cos: float,
    per_gripper: bool,
) -> tuple[np.ndarray, list[np.ndarray], list[np.ndarray | None]]:
    """Values g_k(x) (<= 0 feasible), gradients and Hessians (None = 0) of every constraint.

    Order: the velocity balls, the half-spaces, the cones (as :func:`constraints.violations`).
    """
    n = x.shape[0]
    vals, grads, hess = [], [], []
    for cols in _balls(n, per_gripper):
        xb = x[cols]
        nx = float(np.linalg.norm(xb))
        vals.append(nx - radius)
        gb = np.zeros(n)
        hb = None
        if nx > 0:
            xh = xb / nx
            gb[cols] = xh
            hb = np.zeros((n, n))
            hb[np.ix_(cols, cols)] = (np.eye(len(cols)) - np.outer(xh, xh)) / nx
        grads.append(gb)
        hess.append(hb)
    for h in range(a.shape[0]):
        vals.append(float(a[h] @ x - b[h]))
        grads.append(a[h])
        hess.append(None)
    for k in range(cg.shape[0]):
        sl = slice(6 * int(cg[k]), 6 * int(cg[k]) + 3)
        v = x[sl]
        nv = float(np.linalg.norm(v))
        vals.append(cos * nv - float(cu[k] @ v))
        g = np.zeros(n)
        hk = np.zeros((n, n))
        if nv > 0:
            vh = v / nv
            g[sl] = cos * vh - cu[k]
            hk[sl, sl] = cos * (np.eye(3) - np.outer(vh, vh)) / nv
        else:
            g[sl] = -cu[k]
        grads.append(g)
        hess.append(hk)
    return np.asarray(vals), grads, hess


def polish(
    x0: np.ndarray,
    x: np.ndarray,
    radius: float,
    a: np.ndarray,
    b: np.ndarray,
    cg: np.ndarray,
    cu: np.ndarray,
    cos: float,
    per_gripper: bool = True,
    iterations: int = 6,
) -> np.ndarray:
    """Refine an interior-point projection with Newton steps on the KKT system of its active set.

    Clarabel stops 1e-7 to 5e-6 (measured) short of the exact nearest point; a few Newton steps on
    ``x - x0 + sum lambda_k grad g_k = 0, g_k = 0 (k active)`` reach machine precision. The
    polished point is kept only if it is feasible, its multipliers are non-negative and it is no
    farther from x0; otherwise (apex of a cone, degenerate active set) the input is returned.
    """
    n = x.shape[0]
    nballs = len(_balls(n, per_gripper))
    vals, grads, _ = _constraint_terms(x, radius, a, b, cg, cu, cos, per_gripper)
    active = np.flatnonzero(vals > -1e-6 * max(radius, 1.0))
    if active.size == 0 or active.size >= n:
        return x
    for k in active:
        if k < nballs and vals[k] + radius < 1e-8:  # a ball at its centre: no normal
            return x
        if k >= nballs + a.shape[0]:  # a cone: its Hessian is singular at the apex
            g = int(cg[k - nballs - a.shape[0]])
            if np.linalg.norm(x[6 * g : 6 * g + 3]) < 1e-8:
                return x
    jac = np.stack([grads[k] for k in active])
    lam, *_ = np.linalg.lstsq(jac.T, -(x - x0), rcond=None)
    y = x.copy()
    try:
        for _ in range(iterations):
            vals, grads, hess = _constraint_terms(y, radius, a, b, cg, cu, cos, per_gripper)
            jac = np.stack([grads[k] for k in active])
            hmat = np.eye(n)
            for w, k in zip(lam, active, strict=True):
                if hess[k] is not None:
                    hmat = hmat + w * hess[k]
            kkt = np.block([[hmat, jac.T], [jac, np.zeros((active.size, active.size))]])
            rhs = -np.concatenate([y - x0 + jac.T @ lam, vals[active]])
            step = np.linalg.solve(kkt, rhs)
            y = y + step[:n]
            lam = lam + step[n:]
            if np.abs(step).max() < 1e-15:
                break
    except np.linalg.LinAlgError:
        return x
    vals, _, _ = _constraint_terms(y, radius, a, b, cg, cu, cos, per_gripper)
    ok = (
        np.all(np.isfinite(y))
        and vals.max() <= 1e-13
        and lam.min() >= -1e-12
        and np.linalg.norm(y - x0) <= np.linalg.norm(x - x0) + 1e-12
        and np.linalg.norm(y - x) < 1e-3 * max(radius, 1.0)
    )
    return y if ok else x


def _same(old: tuple[Any, ...], new: tuple[Any, ...]) -> bool:
    return (
        old[0] == new[0]
        and old[4] == new[4]
        and all(
            x.shape == y.shape and np.array_equal(x, y)
            for x, y in zip(old[1:4], new[1:4], strict=True)
        )
    )


# The persistent-solver caches. DEFAULT_PROJECTOR polishes every answer (public project());
# LOOP_PROJECTOR does not: inside the controller's loop a projection only has to be feasible (the
# interior point guarantees it) and near-optimal; the polish would cost ~0.2 ms for 1e-6 in x.
DEFAULT_PROJECTOR = ClarabelProjector()
LOOP_PROJECTOR = ClarabelProjector(polish=False)


def _host_args(c: ConstraintSet) -> tuple[Any, Any, Any, Any, Any]:
    return (c.radius, c.halfspace_normal, c.halfspace_offset, c.cone_gripper, c.cone_axis)


def project_clarabel_host(
    x0: Any, c: ConstraintSet, projector: ClarabelProjector | None = None
) -> ProjectionResult:
    """Clarabel projection from the host (NumPy in, NumPy out wrapped as a result)."""
    proj = projector or DEFAULT_PROJECTOR
    x, status, it = proj.solve(
        x0,
        *_host_args(c),
        c.cone_cos,
        bool(c.cone_active),
        c.bound is VelocityBound.PER_GRIPPER,
    )
    dtype = jnp.asarray(x0).dtype
    return ProjectionResult(
        jnp.asarray(x, dtype), jnp.asarray(status, jnp.int32), jnp.asarray(it, jnp.int32)
    )


def project_clarabel_in_jit(
    x0: Float[Array, " n"],
    c: ConstraintSet,
    projector: ClarabelProjector | None = None,
    needed: Any = True,
) -> ProjectionResult:
    """The jit boundary: Clarabel reached through ``jax.pure_callback`` from traced code.

    ``needed`` (a traced bool) lets the host skip the solve: under ``vmap`` both branches of a
    ``lax.cond`` run, so the Dykstra fallback passes whether it is really needed.
    """
    proj = projector or DEFAULT_PROJECTOR
    cos = c.cone_cos
    per_gripper = c.bound is VelocityBound.PER_GRIPPER

    def host(x0, radius, a, b, cg, cu, active, need):  # type: ignore[no-untyped-def]
        if not bool(need):
            return np.zeros_like(np.asarray(x0)), np.int32(Status.SOLVED), np.int32(0)
        x, status, it = proj.solve(x0, radius, a, b, cg, cu, cos, bool(active), per_gripper)
        return x.astype(np.asarray(x0).dtype), np.int32(status), np.int32(it)

    shapes = (
        jax.ShapeDtypeStruct(x0.shape, x0.dtype),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    x, status, it = jax.pure_callback(
        host,
        shapes,
        x0,
        *_host_args(c),
        c.cone_active,
        jnp.asarray(needed),
        vmap_method="sequential",
    )
    return ProjectionResult(x, status, it)


# ----------------------------------------------------------------------------------------------
# Dykstra (in jit)
# ----------------------------------------------------------------------------------------------


def _proj_balls(x: Array, radius: Array, c: ConstraintSet) -> Array:
    """Projection onto the velocity balls: per gripper's 6-vector, or the whole vector (exact:
    the per-gripper balls act on disjoint coordinates)."""
    blocks = x.reshape(c.num_balls, -1)
    n = safe_norm(blocks)[:, None]
    out = jnp.where(n > radius, blocks * (radius / jnp.where(n > 0, n, 1.0)), blocks)
    return out.reshape(x.shape)


def _proj_halfspace(x: Array, a: Array, b: Array) -> Array:
    aa = jnp.dot(a, a)
    excess = jnp.dot(a, x) - b
    return jnp.where((excess > 0) & (aa > 0), x - excess / jnp.where(aa > 0, aa, 1.0) * a, x)


def _proj_cone(v: Array, u: Array, cos: float) -> Array:
    """Projection of v (3,) onto {s |v| <= u . v} (u unit, s = cos of the half-angle)."""
    sin = float(np.sqrt(1.0 - cos * cos))
    along = jnp.dot(u, v)
    w = v - along * u
    rho = safe_norm(w)
    inside = cos * safe_norm(v) <= along
    e = cos * u + sin * safe_normalize(w)
    e = jnp.where(rho > 0, e, cos * u)  # on the axis: any generator gives the same answer
    out = jnp.maximum(along * cos + rho * sin, 0.0) * e
    return jnp.where(inside, v, out)


def _empty(c: ConstraintSet) -> Array:
    """Exact emptiness test for the common case: a half-space that excludes its gripper's ball
    (each half-space acts on one gripper's v, whose ball has the same radius in both modes)."""
    if not c.halfspace_normal.shape[0]:
        return jnp.asarray(False)
    norms = safe_norm(c.halfspace_normal)
    return jnp.any(c.halfspace_offset < -norms * c.radius)


def separable(c: ConstraintSet) -> Array | bool:
    """Whether C is, gripper by gripper, a velocity ball cut by at most one half-space of that
    gripper alone, with no active stretching cone: the case :func:`project_ball_halfspace`
    solves exactly. ``False`` when the shapes rule it out (decided at trace time), else a
    boolean array: the half-space rows off their own ball's block are checked, and the cones'
    ``cone_active``."""
    num_h, n = c.halfspace_normal.shape
    num_b = c.num_balls
    if num_h not in (0, num_b) or (num_h and num_b != c.num_grippers):
        return False
    ok = ~c.cone_active if c.cone_gripper.shape[0] else jnp.asarray(True)
    if num_h:
        own = np.kron(np.eye(num_b, dtype=bool), np.ones((1, n // num_b), dtype=bool))
        ok = ok & jnp.all(jnp.where(own, True, c.halfspace_normal == 0))
    return ok


def project_ball_halfspace(x0: Float[Array, " n"], c: ConstraintSet) -> ProjectionResult:
    """Exact nearest point of C where :func:`separable` holds, in closed form (pure, no loop).

    Each ball's block y of ``x0`` is projected onto ``B = {|z| <= r}`` cut by its half-space
    ``H = {a . z <= b}``: y itself if it lies in both; else ``P_H(y)`` if that lies in B, or
    ``P_B(y)`` if that lies in H (either is then the nearest point of the smaller set B ∩ H);
    else the nearest point of the circle where both boundaries meet: the centre ``b a / |a|^2``
    plus ``sqrt(r^2 - b^2 / |a|^2)`` along the part of y orthogonal to a. An empty C (a
    half-space that excludes its ball) gives ``INFEASIBLE`` and zero, as Dykstra's sweeps do.
    """
    dtype = x0.dtype
    num_b = c.num_balls
    r = c.radius.astype(dtype)
    y = x0.reshape(num_b, -1)
    p_ball = _proj_balls(x0, r, c).reshape(y.shape)
    if c.halfspace_normal.shape[0]:
        k = y.shape[1]
        a = c.halfspace_normal.astype(dtype).reshape(num_b, num_b, k)[
            jnp.arange(num_b), jnp.arange(num_b)
        ]  # each row's own block: (B, k)
        b = c.halfspace_offset.astype(dtype)[:, None]
        p_half = jax.vmap(_proj_halfspace)(y, a, b[:, 0])
        aa = jnp.sum(a * a, axis=1, keepdims=True)
        aa_safe = jnp.where(aa > 0, aa, 1.0)
        ay = jnp.sum(a * y, axis=1, keepdims=True)
        half_in_ball = safe_norm(p_half)[:, None] <= r
        ball_in_half = (jnp.sum(a * p_ball, axis=1, keepdims=True) <= b) | (aa == 0)
        centre = b / aa_safe * a
        rho = jnp.sqrt(jnp.maximum(r * r - b * b / aa_safe, 0.0))
        w = y - ay / aa_safe * a
        circle = centre + rho * safe_normalize(w)
        out = jnp.where(half_in_ball, p_half, jnp.where(ball_in_half, p_ball, circle))
    else:
        out = p_ball
    x = out.reshape(x0.shape)
    empty = _empty(c)
    status = jnp.where(empty, Status.INFEASIBLE, Status.SOLVED).astype(jnp.int32)
    return ProjectionResult(
        jnp.where(empty, jnp.zeros_like(x), x), status, jnp.asarray(0, jnp.int32)
    )


def project_dykstra(
    x0: Float[Array, " n"],
    c: ConstraintSet,
    sweeps: int = DYKSTRA_SWEEPS,
    tol: float = FEASIBILITY_TOL,
) -> ProjectionResult:
    """Dykstra's alternating projections (exact nearest point in the limit), bounded sweeps."""
    num_h = c.halfspace_normal.shape[0]
    num_m = c.cone_gripper.shape[0]
    num_sets = 1 + num_h + num_m
    n = x0.shape[0]
    dtype = x0.dtype
    radius = c.radius.astype(dtype)

    def one_set(k: int, x: Array) -> Array:
        if k == 0:
            return _proj_balls(x, radius, c)
        if k <= num_h:
            return _proj_halfspace(
                x, c.halfspace_normal[k - 1].astype(dtype), c.halfspace_offset[k - 1].astype(dtype)
            )
        m = k - 1 - num_h
        g = c.cone_gripper[m]
        v = jax.lax.dynamic_slice(x, (6 * g,), (3,))
        pv = _proj_cone(v, c.cone_axis[m].astype(dtype), c.cone_cos)
        return jnp.where(c.cone_active, jax.lax.dynamic_update_slice(x, pv, (6 * g,)), x)

    def sweep(state):  # type: ignore[no-untyped-def]
        x, incr, it, _ = state
        x_start = x
        new_incr = []
        for k in range(num_sets):
            y = one_set(k, x + incr[k])
            new_incr.append(x + incr[k] - y)
            x = y
        new = jnp.stack(new_incr)
        # Dykstra's fixed points are exact projections: stop only when x *and* the increments
        # have stopped moving (a small step in x alone can hide slow progress).
        step = safe_norm(x - x_start) + jnp.sum(safe_norm(new - incr))
        return x, new, it + 1, step

    # float32 cannot resolve 1e-11 steps: scale the stopping tolerances with the precision.
    eps_scale = float(jnp.finfo(dtype).eps / jnp.finfo(jnp.float64).eps)
    step_tol = DYKSTRA_STEP_TOL * max(1.0, eps_scale)
    feas_tol = tol * max(1.0, eps_scale)

    def cond(state):  # type: ignore[no-untyped-def]
        x, _, it, step = state
        done = (max_violation(x, c) <= feas_tol) & (step <= step_tol)
        return (it < sweeps) & ~done

    init = (
        x0,
        jnp.zeros((num_sets, n), dtype),
        jnp.asarray(0, jnp.int32),
        jnp.asarray(jnp.inf, dtype),
    )
    x, _, it, step = jax.lax.while_loop(cond, sweep, init)
    ok = (max_violation(x, c) <= feas_tol) & (step <= step_tol)
    empty = _empty(c)
    status = jnp.where(empty, Status.INFEASIBLE, jnp.where(ok, Status.SOLVED, Status.NOT_CONVERGED))
    x = jnp.where(empty, jnp.zeros_like(x), x)
    return ProjectionResult(x, status.astype(jnp.int32), it)


def project_in_jit(
    x0: Float[Array, " n"],
    c: ConstraintSet,
    backend: Backend | str = Backend.JAX,
    projector: ClarabelProjector | None = None,
) -> ProjectionResult:
    """Projection usable inside jit: ``"jax"`` (the closed form where :func:`separable` holds,
    else Dykstra; Clarabel fallback), ``"dykstra"`` (the same without the fallback: no host
    callback) or ``"clarabel"``."""
    b = resolve(Backend, backend, "backend")
    if b is Backend.CLARABEL:
        return project_clarabel_in_jit(x0, c, projector)
    closed = separable(c)
    if closed is False:
        res = project_dykstra(x0, c)
    else:
        # The controllers' common case (no active cone; each gripper's ball cut by its own
        # collision half-space) in closed form: exact, where the sweeps stop at 1e-11 or at
        # their cap. A rope-29 call of the new controller runs 2 040 kernels instead of 3 370
        # (XLA's profile) and takes 0.955x the time, the 1 500-point cloth's 0.98x (the same
        # commands; probes alternated in one process).
        res = jax.lax.cond(
            closed, lambda x: project_ball_halfspace(x, c), lambda x: project_dykstra(x, c), x0
        )
    if b is Backend.DYKSTRA:
        return res
    need = res.status == Status.NOT_CONVERGED

    def fallback(_: Any) -> ProjectionResult:
        r = project_clarabel_in_jit(x0, c, projector, need)
        st = jnp.where(r.status == Status.SOLVED, Status.FALLBACK, r.status).astype(jnp.int32)
        return ProjectionResult(r.x, st, res.iterations + r.iterations)

    return jax.lax.cond(need, fallback, lambda _: res, None)


def project(
    x0: Any,
    constraints: ConstraintSet,
    backend: Backend | str = Backend.CLARABEL,
    projector: ClarabelProjector | None = None,
) -> ProjectionResult:
    """Nearest point of C to ``x0`` (6G,): ``argmin |x - x0|^2 s.t. x in C``.

    Args:
        x0: (6G,) stacked twist.
        constraints: the feasible set (:func:`~dirigid_jax.constraints.build_constraints`).
        backend: ``"clarabel"`` (default here: Newton-polished, exact to ~1e-8), ``"jax"``
            (the closed form where :func:`separable` holds, else Dykstra, Clarabel where it
            does not converge) or ``"dykstra"`` (the same without Clarabel).
        projector: a :class:`ClarabelProjector` (solver cache); the module default otherwise.

    Returns:
        :class:`~dirigid_jax.results.ProjectionResult` in the dtype of ``x0``; an empty C gives
        status ``INFEASIBLE`` and x = 0.
    """
    if not isinstance(constraints, ConstraintSet):
        raise ValueError(f"constraints: expected a ConstraintSet, got {type(constraints).__name__}")
    b = resolve(Backend, backend, "backend")
    x = _checks.array("x0", x0, (constraints.dim,))
    if b is Backend.CLARABEL:
        if isinstance(x, jax.core.Tracer):
            return project_clarabel_in_jit(x, constraints, projector or DEFAULT_PROJECTOR)
        return project_clarabel_host(x, constraints, projector)
    return _project_jax_jit(x, constraints, b)


_project_jax_jit = jax.jit(project_in_jit, static_argnums=(2,))
