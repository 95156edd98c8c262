"""Batched candidate scoring: one jitted call scores N candidate gripper motions against a desired
motion and the feasible set, without materialising their (N, P, 3) predictions.

For a control step, :func:`make_problem` gathers everything that does not depend on the
candidate motion -- per point and gripper the influence theta, the slackness term beta, the
rotation weight w_r, the unit vectors toward c(i, g) and the lever arms; the feasible set C; and
the points that could meet an obstacle within the step -- into a :class:`ScoringProblem`
pytree. :func:`score` then evaluates, per candidate twist (G, 6):

* the Eq. 1 objective ``e(qdot)`` of the directional-rigidity model with the Eq. 9 obstacle
  projection (equal to :func:`~dirigid_jax.controllers.controller_objective`);
* the violation of every constraint of C (velocity balls, collision half-spaces, stretching
  cones while active) and whether the candidate is feasible;
* the best feasible candidate.

Candidates are processed ``chunk`` at a time (memory O(chunk * P)); on several devices
:func:`score_sharded` splits them over a device mesh with the same code.

The obstacle projection is only evaluated for the points within ``reach`` of an obstacle, where
``reach`` bounds how far each point can move in one step under a twist inside the velocity ball
(:func:`~dirigid_jax.models.reach_bound` x dt, the bound of the new controller's near-point
sets). A candidate outside the ball is infeasible; its objective then ignores obstacles farther
than that reach.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from dirigid_jax import _checks
from dirigid_jax._math import cast_floats, safe_norm
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.constraints import ConstraintSet, build_constraints_core, violations
from dirigid_jax.controllers import NewControllerSpec, screened_stretch
from dirigid_jax.models import DIRECTION_EPS, ObjectState, check_state, reach_bound
from dirigid_jax.obstacles import (
    Plane,
    _may_reach,
    as_primitives,
    point_terms,
    project_given,
    project_given_planes,
)

__all__ = [
    "DEFAULT_KERNEL",
    "FEASIBLE_TOL",
    "KERNELS",
    "Scores",
    "ScoringProblem",
    "arithmetic_flops",
    "default_chunk",
    "make_problem",
    "near_points",
    "problem_core",
    "score",
    "score_sharded",
]

FEASIBLE_TOL = 1e-9  # velocity units: a candidate is feasible when every violation is below


@pytree_dataclass
class ScoringProblem:
    """The candidate-independent terms of one control step (build it with :func:`make_problem`)."""

    points: Float[Array, "P 3"]
    desired: Float[Array, "P 3"]
    weights: Float[Array, " P"]
    dhat: Float[Array, "G P 3"]  # unit vector from p_i toward p_c(i,g); 0 where |d| <= eps
    dvalid: Bool[Array, "G P"]
    rho: Float[Array, "G P"]
    trans: Float[Array, "G P"]  # theta * beta
    rot: Float[Array, "G P"]  # theta * w_r
    lever: Float[Array, "G P 3"]  # p_i - x_g
    gripper_rot: Float[Array, "G 3 3"]
    rot_map: Float[Array, "3 3G P"]  # omega (stacked, gripper frames) -> rotational velocity
    #   components x, y, z (one (3G, P) matrix each)
    k_g: Float[Array, ""]
    near: Int[Array, " K"]  # points that may meet an obstacle within one step (padded with -1)
    near_inside: Bool[Array, " K"]  # Eq. 9's candidate-independent terms of the near points
    near_normal: Float[Array, "K 3"]
    far_weights: Float[Array, " P"]  # the weights with the (valid) near points zeroed
    constraints: ConstraintSet
    obstacles: tuple[Any, ...]
    dt: float = static_field(default=0.01)


@pytree_dataclass
class Scores:
    """Scores of N candidates: objective e (m/s), largest violation, feasibility, and the best."""

    objective: Float[Array, " N"]
    max_violation: Float[Array, " N"]
    feasible: Bool[Array, " N"]
    best: Int[Array, ""]  # index of the feasible candidate of least objective (-1: none)
    best_objective: Float[Array, ""]


@jax.jit
def _near_mask(spec: NewControllerSpec, state: ObjectState) -> Bool[Array, " P"]:
    """Which points may reach an obstacle within one step under a twist of the velocity ball:
    the union's signed distance against each point's own bound of its displacement
    (:func:`~dirigid_jax.models.reach_bound` x dt, with the new controller's margins), in one
    compiled program."""
    dtype = state.points.dtype
    prims = cast_floats(tuple(as_primitives(spec.obstacles)), dtype)
    sdf = jnp.min(jnp.stack([jax.vmap(p.sdf)(state.points) for p in prims]), axis=0)
    speed = spec.settings.radius * (1.0 + 1e-3) + FEASIBLE_TOL
    reach = reach_bound(spec.params, spec.obj, state, speed) * spec.settings.dt
    return _may_reach(sdf, reach)


def make_problem(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Any,
    weights: Any = None,
) -> ScoringProblem:
    """Precompute the candidate-independent terms of one control step (validated).

    ``spec`` is a :class:`~dirigid_jax.controllers.NewControllerSpec` (object, parameters,
    obstacles, settings), e.g. ``NewController(...).spec``; ``desired`` (P, 3) m/s and
    ``weights`` (P,) as for the controller.
    """
    if not isinstance(spec, NewControllerSpec):
        raise ValueError(f"spec: expected a NewControllerSpec, got {type(spec).__name__}")
    obj = spec.obj
    check_state(obj, state)
    num_p = obj.rest_distances.shape[0]
    dims: dict[str, Any] = {"P": num_p, "@sources": {"P": "the object"}}
    # Host arrays go to the program as they are (it converts them on entry; jnp.asarray first
    # cost 40-90 us per array on the project's CPU with jax 0.10).
    pd = _checks.array("desired", desired, ("P", 3), dims, convert=False)
    w = (
        np.ones(num_p, np.dtype(pd.dtype))
        if weights is None
        else _checks.array("weights", weights, ("P",), dims, convert=False)
    )
    if not isinstance(w, jax.core.Tracer) and _checks.any_negative(np.asarray(w)):
        raise ValueError("weights: expected non-negative per-point weights")
    return _problem_core_jit(spec, state, pd, w, near_points(spec, state))


def near_points(spec: NewControllerSpec, state: ObjectState, minimum: int = 0) -> Any:
    """Indices of the points that may reach an obstacle within one step under a twist of the
    velocity ball (host side; padded with -1 to a power of two, and to at least ``minimum``
    entries or all points, so few sizes compile; no obstacles: an empty array).

    A point is near when its signed distance to the obstacles is at most its own bound of the
    step's displacement, :func:`~dirigid_jax.models.reach_bound` x dt (the bound of the new
    controller's near-point sets, :func:`~dirigid_jax.obstacles.near_points`). Called inside a
    caller's ``jit``, ``vmap`` or ``grad`` (a traced state, or any call while tracing), every
    point is listed: the scores are then the same up to rounding, Eq. 9 run on all points."""
    if not as_primitives(spec.obstacles):
        return np.zeros(0, dtype=np.int32)
    num_p = state.points.shape[0]
    mask = _near_mask(spec, state)
    if isinstance(mask, jax.core.Tracer):
        # Inside a caller's jit, vmap or grad the list cannot be read on the host: every point
        # (Eq. 9 on all of them, exact for every candidate).
        return np.arange(num_p, dtype=np.int32)
    idx = np.flatnonzero(np.asarray(mask)).astype(np.int32)
    size = 1 << int(np.ceil(np.log2(idx.size))) if idx.size else 0  # few sizes compile
    size = max(min(size, num_p), min(minimum, num_p))
    return np.concatenate([idx, np.full(size - idx.size, -1, dtype=np.int32)])


def problem_core(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Array,
    weights: Array,
    near: Any,
) -> ScoringProblem:
    """The pure part of :func:`make_problem` (jit-compatible; ``near`` from :func:`near_points`)."""
    obj = spec.obj
    num_p = obj.rest_distances.shape[0]
    dtype = state.points.dtype
    params = cast_floats(spec.params, dtype)
    geo = cast_floats(obj.geometry, dtype)
    p = state.points
    d = p[geo.closest.T] - p[None, :, :]  # (G, P, 3)
    nd = safe_norm(d)
    valid = nd > DIRECTION_EPS
    dhat = jnp.where(valid[..., None], d / jnp.where(valid, nd, 1.0)[..., None], 0.0)
    rho = geo.rho.T
    held = rho < 1e-5
    tau = jnp.minimum(nd / jnp.where(held, 1.0, rho), 1.0)
    tiny = jnp.finfo(dtype).tiny
    beta = jnp.where(held, 1.0, jnp.exp(params.k_D * jnp.log(jnp.maximum(tau, tiny))))
    w_r = jnp.exp(-params.k_r * rho)
    theta = geo.theta.T
    lever = p[None, :, :] - state.gripper_pos[:, None, :]
    c = build_constraints_core(
        spec.settings,
        p,
        state.gripper_pos,
        obj.rest_distances,
        spec.pairs,
        cast_floats(spec.gripper_obstacles, dtype),
        stretched=screened_stretch(spec, state),
    )
    prims = tuple(cast_floats(as_primitives(spec.obstacles), dtype))
    # u_i = sum_g rot_ig (R_g omega_g) x r_ig = sum_g rot_ig [-r_ig]_x R_g omega_g: linear in omega.
    rx, ry, rz = lever[..., 0], lever[..., 1], lever[..., 2]
    zero = jnp.zeros_like(rx)
    skew = jnp.stack(
        [
            jnp.stack([zero, -rz, ry], -1),
            jnp.stack([rz, zero, -rx], -1),
            jnp.stack([-ry, rx, zero], -1),
        ],
        -2,
    )  # (G, P, 3, 3) = [r]_x
    blocks = -(theta * w_r)[..., None, None] * jnp.einsum("gpij,gjk->gpik", skew, state.gripper_rot)
    # (G, P, 3 out, 3 in) -> (3 out, G, 3 in, P) -> (3 out, 3G, P)
    rot_map = jnp.transpose(blocks, (2, 0, 3, 1)).reshape(3, 3 * blocks.shape[0], num_p)
    near = jnp.asarray(near, dtype=jnp.int32)
    idx = jnp.maximum(near, 0)
    keep = near >= 0
    w = jnp.asarray(weights).astype(dtype)
    if prims and near.shape[0]:
        inside, normal = jax.vmap(point_terms, in_axes=(None, 0))(prims, p[idx])
        # The near points' objective terms come from their projected velocities: zero their
        # weights here (a max-scatter: the -1 padding maps to index 0 too, and must not
        # overwrite a valid entry there).
        far_w = jnp.where(jnp.zeros(num_p, bool).at[idx].max(keep), 0.0, w)
    else:  # nothing is projected (:func:`_chunk` skips Eq. 9): every point counts as far
        inside, normal = jnp.zeros(near.shape, bool), jnp.zeros((near.shape[0], 3), dtype)
        far_w = w
    return ScoringProblem(
        points=p,
        desired=jnp.asarray(desired).astype(dtype),
        weights=w,
        dhat=dhat,
        dvalid=valid,
        rho=rho,
        trans=theta * beta,
        rot=theta * w_r,
        lever=lever,
        gripper_rot=state.gripper_rot,
        rot_map=rot_map,
        k_g=jnp.asarray(params.k_g, dtype),
        near=near,
        near_inside=inside,
        near_normal=normal,
        far_weights=far_w,
        constraints=c,
        obstacles=prims,
        dt=spec.settings.dt,
    )


KERNELS = ("fused", "cpu")


# The kernel :func:`score` uses when given none, on every backend. "cpu" was written for XLA's CPU
# backend, whose reductions over short axes are slow; on one H200 it also beat "fused" at 2^20
# candidates (64k chunks: 1.11-1.24x, rope 39 and cloth 30 x 50 with and without a table; one
# 2^20 chunk: 0.99-1.14x; stop 28, docs/library.md). Both are tested against the controller.
DEFAULT_KERNEL = "cpu"


CPU_CHUNK = 256  # candidates per chunk on the CPU
CHUNK = 1 << 16  # candidates per chunk on a GPU or TPU


def default_chunk(backend: str | None = None) -> int:
    """The chunk size :func:`score` uses when given none: 256 candidates on the CPU, 65 536 on
    a GPU or TPU. On the project's 2-core CPU, alternating chunk sizes in one process, 256
    scored 1.1-1.24x the candidates per second of 8192 for ropes of 20-100 points without
    obstacles, 1.7-1.9x for cloth 15 x 25 and 30 x 50 with a table under them, 0.8-1.2x without
    (``benchmarks/scoring.py`` records the sweep as ``chunks``). On one H100 (stop 43, 2^20
    float32 candidates, ``benchmarks/results/scoring_h100.json``) 65 536 scored 1.60x the rate
    of 8192 for rope 39 and 1.15x for cloth 30 x 50 without obstacles, 1.57x for the rope with
    every point near a table, but 0.86x for the cloth with the table (stop 42, another card:
    1.38-1.41x and 1.12-1.14x without obstacles; with the table the rope 1.48x the rate of
    16 384 and 1.97x that of 262 144); without obstacles larger chunks
    scored more still (one chunk of 2^20: 1.23-1.37x), but a chunk's (chunk, P) arrays must fit in
    the device's memory. ``backend``: None for :func:`jax.default_backend`."""
    backend = jax.default_backend() if backend is None else backend
    return CPU_CHUNK if backend == "cpu" else CHUNK


def _contract(a: Array, m: Array) -> Array:
    """``a @ m`` for a (C, K) by (K, P) product with a small K (twist components), written as K
    broadcast multiply-adds, which fuse with what follows. (As matrix products: slower on the
    GPU, and in the CPU kernel faster only for rope 39 over a table, by 1.15-1.2x.)"""
    acc = a[:, 0:1] * m[0][None, :]
    for j in range(1, m.shape[0]):
        acc = acc + a[:, j : j + 1] * m[j][None, :]
    return acc


def _velocities(problem: ScoringProblem, twists: Array) -> list[Array]:
    """The model's point velocities (Eq. 1 without the projection) of a chunk of candidates
    (C, G, 6), as three (C, P) component arrays (x, y, z): a trailing axis of 3 defeats the
    CPU's vector units, and the components fuse into a few elementwise loops."""
    pr = problem
    num_g = pr.rho.shape[0]
    omega = twists[:, :, 3:].reshape(twists.shape[0], 3 * num_g)
    comps = [_contract(omega, pr.rot_map[k]) for k in range(3)]  # rotational part
    for g in range(num_g):
        vg = twists[:, g, :3]
        nv = safe_norm(vg)
        dots = _contract(vg, pr.dhat[g].T)  # (C, P)
        ok = pr.dvalid[g][None, :] & (nv > DIRECTION_EPS)[:, None]
        cos = jnp.where(ok, dots / jnp.where(nv > 0, nv, 1.0)[:, None], 1.0)
        a = pr.trans[g][None, :] * jnp.exp(pr.k_g * pr.rho[g][None, :] * (cos - 1.0))
        comps = [comps[k] + a * vg[:, k : k + 1] for k in range(3)]
    return comps


def _sum3(xs: list[Array]) -> Array:
    """x + y + z of the three components, in that order."""
    return xs[0] + xs[1] + xs[2]


def _chunk(
    problem: ScoringProblem, twists: Array, kernel: str | None = None
) -> tuple[Array, Array]:
    """Objective and largest violation of a chunk of candidates (C, G, 6), vectorised over the
    chunk. ``kernel`` (None: ``DEFAULT_KERNEL``, ``"cpu"``):

    * ``"fused"``: weighted sums per component and the constraints' maximum as
      reductions, the projection on (C, K, 3) vectors; a chunk fuses into a few kernels;
    * ``"cpu"``: the squared errors summed over the components, then weighted over the points
      by one matrix-vector product; the constraints' maximum as pairwise ``maximum``; the
      projection on (3, C, K) component arrays. XLA's CPU reductions over short axes are slow:
      against the kernel before it (matrix products for the contractions, reductions as in
      "fused"), rope 39 in float32 scored 1.6-1.9x faster without obstacles and 1.06-1.14x with a
      table under it, cloth 30 x 50 1.9-2.9x and 1.2-1.4x (docs/library.md).
    """
    pr = problem
    if kernel is None:
        kernel = DEFAULT_KERNEL
    if kernel not in KERNELS:
        raise ValueError(f"kernel: expected one of {KERNELS}, got {kernel!r}")
    cpu = kernel == "cpu"
    comps = _velocities(pr, twists)
    if cpu:
        e2 = _sum3([(comps[k] - pr.desired[None, :, k]) ** 2 for k in range(3)]) @ pr.far_weights
    else:
        e2 = _sum3(
            [
                jnp.sum(pr.far_weights[None, :] * (comps[k] - pr.desired[None, :, k]) ** 2, axis=1)
                for k in range(3)
            ]
        )
    if pr.obstacles and pr.near.shape[0]:
        # Eq. 9 on the points within reach only; the rest of the objective used far_weights.
        idx = jnp.maximum(pr.near, 0)
        w_near = jnp.where(pr.near >= 0, pr.weights[idx], 0.0)
        if cpu:
            pd = jnp.stack([comps[k][:, idx] for k in range(3)])  # (3, C, K)
            args = (pr.points[idx].T, pd, pr.dt, pr.near_inside, pr.near_normal.T)
            proj: Any  # three (C, K) components
            if all(isinstance(q, Plane) for q in pr.obstacles):  # tables: elementwise Eq. 9
                proj = project_given_planes(pr.obstacles, *args)
            else:
                one = jax.vmap(project_given, in_axes=(None, 1, 1, None, 0, 1), out_axes=1)
                proj = jax.vmap(one, in_axes=(None, None, 1, None, None, None), out_axes=1)(
                    pr.obstacles, *args
                )
            d_near = pr.desired[idx].T
            e2 = e2 + _sum3([(proj[k] - d_near[k][None, :]) ** 2 for k in range(3)]) @ w_near
        else:
            pd = jnp.stack([comps[k][:, idx] for k in range(3)], axis=-1)  # (C, K, 3)
            one = jax.vmap(project_given, in_axes=(None, 0, 0, None, 0, 0))
            proj = jax.vmap(one, in_axes=(None, None, 0, None, None, None))(
                pr.obstacles, pr.points[idx], pd, pr.dt, pr.near_inside, pr.near_normal
            )
            sq = jnp.sum((proj - pr.desired[idx][None]) ** 2, -1)
            e2 = e2 + jnp.sum(w_near[None, :] * sq, 1)
    flat = twists.reshape(twists.shape[0], -1)
    if cpu:
        each = jax.vmap(violations, in_axes=(0, None))(flat, pr.constraints)  # (C, K)
        viol = functools.reduce(jnp.maximum, [each[:, k] for k in range(each.shape[1])])
    else:
        viol = jax.vmap(lambda t: jnp.max(violations(t, pr.constraints)))(flat)
    return jnp.sqrt(jnp.maximum(e2, 0.0)), viol


def _score_core(
    problem: ScoringProblem, candidates: Array, chunk: int, kernel: str | None = None
) -> Scores:
    n = candidates.shape[0]
    chunk = max(1, min(chunk, n))
    pad = (-n) % chunk
    padded = jnp.concatenate(
        [candidates, jnp.zeros((pad, *candidates.shape[1:]), candidates.dtype)]
    )
    blocks = padded.reshape(-1, chunk, *candidates.shape[1:])
    obj, viol = jax.lax.map(lambda b: _chunk(problem, b, kernel), blocks)
    obj, viol = obj.reshape(-1)[:n], viol.reshape(-1)[:n]
    return _best(obj, viol)


def _best(obj: Array, viol: Array) -> Scores:
    feasible = viol <= FEASIBLE_TOL
    masked = jnp.where(feasible, obj, jnp.inf)
    best = jnp.argmin(masked)
    any_ok = jnp.any(feasible)
    return Scores(
        objective=obj,
        max_violation=viol,
        feasible=feasible,
        best=jnp.where(any_ok, best, -1).astype(jnp.int32),
        best_objective=jnp.where(any_ok, masked[best], jnp.inf),
    )


_score_jit = jax.jit(_score_core, static_argnames=("chunk", "kernel"))
# One compiled program instead of ~150 operations dispatched (and on first use compiled) one by
# one: a fresh process's first make_problem took 8.3 s that way, its later calls 0.22 s.
_problem_core_jit = jax.jit(problem_core)


def _candidates(problem: ScoringProblem, candidates: Any) -> Any:
    g = problem.rho.shape[0]
    c = candidates
    if not hasattr(c, "shape"):
        c = np.asarray(c, dtype=float)
    if c.ndim == 2 and c.shape[1] == 6 * g:
        c = c.reshape(c.shape[0], g, 6)
    _checks.array("candidates", c, ("N", g, 6), convert=False, values=isinstance(c, np.ndarray))
    return jnp.asarray(c, problem.points.dtype)


def score(
    problem: ScoringProblem, candidates: Any, chunk: int | None = None, kernel: str | None = None
) -> Scores:
    """Score N candidate twists (N, G, 6) (or (N, 6G)) in one jitted call (see the module).

    ``chunk``: candidates evaluated at a time (memory O(chunk * P)); None: :func:`default_chunk`.
    ``kernel``: how a chunk is evaluated, ``"cpu"`` (the default, on every backend) or
    ``"fused"``; both give the same scores to rounding."""
    if not isinstance(problem, ScoringProblem):
        raise ValueError(f"problem: expected a ScoringProblem, got {type(problem).__name__}")
    if kernel is not None and kernel not in KERNELS:
        raise ValueError(f"kernel: expected None or one of {KERNELS}, got {kernel!r}")
    c = _candidates(problem, candidates)
    if chunk is None:
        chunk = default_chunk()
    ch = _checks.integer_setting("chunk", chunk, 1)
    return _score_jit(problem, c, chunk=ch, kernel=kernel)


def score_sharded(
    problem: ScoringProblem, candidates: Any, mesh: Any = None, chunk: int | None = None
) -> Scores:
    """:func:`score` with the candidates split over the devices of ``mesh`` (a 1-D
    ``jax.sharding.Mesh``; all local devices by default). The problem is replicated; the
    result equals the unsharded one. ``chunk`` per device, as for :func:`score`."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if mesh is None:
        mesh = Mesh(np.asarray(jax.devices()), ("candidates",))
    c = _candidates(problem, candidates)
    ndev = mesh.devices.size
    n = c.shape[0]
    pad = (-n) % ndev
    if pad:
        c = jnp.concatenate([c, jnp.zeros((pad, *c.shape[1:]), c.dtype)])
    axis = mesh.axis_names[0]
    c = jax.device_put(c, NamedSharding(mesh, PartitionSpec(axis)))
    prob = jax.device_put(problem, NamedSharding(mesh, PartitionSpec()))
    if chunk is None:
        chunk = default_chunk(mesh.devices.flat[0].platform)
    fn = _sharded_fn(mesh, _checks.integer_setting("chunk", chunk, 1))
    obj, viol = fn(prob, c)
    return _best(obj[:n], viol[:n])


@functools.lru_cache(maxsize=16)
def _sharded_fn(mesh: Any, chunk: int) -> Any:
    """The jitted shard_map of one mesh and chunk size (built once, so repeated calls reuse the
    compiled program)."""
    from jax.sharding import PartitionSpec

    axis = mesh.axis_names[0]

    def local(pr: ScoringProblem, cands: Array) -> tuple[Array, Array]:
        ch = max(1, min(chunk, cands.shape[0]))
        pad_l = (-cands.shape[0]) % ch
        padded = jnp.concatenate([cands, jnp.zeros((pad_l, *cands.shape[1:]), cands.dtype)])
        blocks = padded.reshape(-1, ch, *cands.shape[1:])
        o, v = jax.lax.map(lambda b: _chunk(pr, b), blocks)
        return o.reshape(-1)[: cands.shape[0]], v.reshape(-1)[: cands.shape[0]]

    return jax.jit(
        jax.shard_map(
            local,
            mesh=mesh,
            in_specs=(PartitionSpec(), PartitionSpec(axis)),
            out_specs=(PartitionSpec(axis), PartitionSpec(axis)),
        )
    )


def arithmetic_flops(num_points: int, num_grippers: int, num_near: int = 0) -> int:
    """Floating-point operations to score one candidate (an estimate for roofline bounds):
    per point and gripper ~30 for the direction cosine, alpha (one exp counted as 10) and the
    rigid terms, ~9 per point for the objective; the obstacle projection of the near points
    (~150 each per primitive) comes on top."""
    return int(num_points * (30 * num_grippers + 9) + 150 * num_near)
