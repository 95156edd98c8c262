"""Receding-horizon control by differentiable rollouts of the directional-rigidity model.

Both controllers of the paper are greedy: one step of the model, one step of motion. Here the
model is rolled forward over ``H`` plan steps and the whole twist sequence is optimised by
gradient through the rollout; the first step is executed and the plan is re-optimised at the
next control step, warm-started from the previous plan shifted by one step.

**Rollout** (:func:`rollout`). Plan step ``t`` lasts ``h = substeps * dt``. From the state
``(P_t, x_t, R_t)`` and the raw twist ``u_t``:

1. ``q_t = feasible_twist(u_t)``: each gripper's twist mapped into its velocity ball intersected
   with its collision half-space at the *predicted* gripper position (Eq. 1 bound and Eq. 10,
   the exact Euclidean projection onto ball-and-half-space, in closed form);
2. free points ``P_{t+1} = P_t + phi(q_t, P_t, O) h`` (Eq. 5 with the Eq. 9 projection);
3. grippers on SE(3): ``x_{t+1} = x_t + v h`` (world frame), ``R_{t+1} = R_t exp([omega] h)``
   (gripper frame); held points move rigidly with their gripper.

**Cost** (:func:`plan_cost`), for the predicted points of steps 1..H with weights rising
linearly to the last step: the task cost (:class:`TaskCost`: per cover point a soft minimum, over
a few candidate object points, of the free-space Dijkstra distance interpolated trilinearly from
the voxel field -- or the Euclidean distance for the direct task -- averaged over cover points,
in metres); a smooth stretching penalty ``w_s * relu(gamma_soft - gamma_s)^2`` per step
(log-sum-exp stretch ratio over the pairs most stretched at the start of the call, or over all
pairs); a motion-effort term ``w_e * |q|^2``.

**Constraints**. The velocity balls and the collision half-spaces hold at every plan step by
construction (step 1). The stretching cones (Eq. 12-13) are not imposed along the plan -- the
penalty stands in for them -- but the executed first step is projected onto the full feasible
set C of the current state (balls, collision, cones while active), exactly as the new
controller's command, so every executed command lies in C.

**Optimiser** (:func:`plan`): the best of a few seed plans (zero, the shifted previous plan,
constant twists sampled in C) by rollout cost, then ``iterations`` Adam steps on the raw twists
with ``jax.value_and_grad`` through the rollout; all of it in one jit.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from dirigid_jax import _checks
from dirigid_jax._compile import CPU_COMPILE_OPTIONS, _cpu_backend, call_with_cpu_options
from dirigid_jax._math import cast_floats, safe_norm, safe_sqrt
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.constraints import build_constraints_core, max_violation
from dirigid_jax.controllers import NewController, NewControllerSpec, screened_stretch
from dirigid_jax.geometry import soft_stretch_ratio_core
from dirigid_jax.models import ObjectState, check_state, predict_velocities
from dirigid_jax.obstacles import as_primitives, distance_and_normal
from dirigid_jax.options import VelocityBound
from dirigid_jax.projection import LOOP_PROJECTOR, project_in_jit
from dirigid_jax.results import Status
from dirigid_jax.sampling import sample_feasible
from dirigid_jax.tasks import CORNERS, DIRECT, FIXED, corner_weight, field_grid, trilinear_cell

__all__ = [
    "HorizonController",
    "HorizonInfo",
    "HorizonSettings",
    "Rollout",
    "TaskCost",
    "feasible_twist",
    "field_values",
    "make_task_cost",
    "plan",
    "plan_cost",
    "resolved_unroll",
    "rollout",
    "so3_exp",
    "task_candidates",
    "task_cost",
    "tracking_cost",
    "watched_pairs",
]


@pytree_dataclass
class HorizonSettings:
    """Static settings of the horizon controller.

    Attributes:
        horizon: plan steps H >= 1. substeps: control steps per plan step (>= 1).
        iterations: Adam steps per replanning call (>= 0). learning_rate: Adam step (m/s;
            0.003 since 0.03 left the warm-started plan unimproved in 55-60 % of the task
            scenes' calls, see docs/horizon.md).
        num_samples: sampled constant-twist seed plans (>= 0).
        stretch_weight: weight of ``relu(gamma_soft - gamma_s)^2`` per step (m).
        effort_weight: weight of ``|q|^2`` per step (m s^2 / m^2).
        temperature: soft-minimum temperature of the task cost (m).
        stretch_temperature: temperature of the soft stretch ratio (ratio units).
        candidates: candidate object points per cover point in the task cost.
        stretch_pairs: the pairs the stretching penalty watches along the plan: the
            ``stretch_pairs`` pairs of the largest ratio at the start of the call (0: all
            pairs, O(P^2) per plan step).
        precision: ``"float32"`` (default: a plan needs no more, and it is 2-3x faster on the
            CPU) or ``"float64"``: the dtype :class:`HorizonController` plans in.
        unroll: rollout steps per iteration of the compiled loop (``lax.scan``'s ``unroll``;
            >= 0). 0 (default): chosen by :func:`resolved_unroll` -- the whole horizon on a GPU
            or TPU, where the rolled loop's per-step launches dominate, 1 on the CPU. Values
            only change by rounding.
    """

    horizon: int = static_field(default=10)
    substeps: int = static_field(default=5)
    iterations: int = static_field(default=10)
    learning_rate: float = static_field(default=0.003)
    num_samples: int = static_field(default=8)
    stretch_weight: float = static_field(default=50.0)
    effort_weight: float = static_field(default=1e-3)
    temperature: float = static_field(default=0.01)
    stretch_temperature: float = static_field(default=0.005)
    candidates: int = static_field(default=4)
    stretch_pairs: int = static_field(default=256)
    precision: str = static_field(default="float32")
    unroll: int = static_field(default=0)

    def __post_init__(self) -> None:
        if self.precision not in ("float32", "float64"):
            raise ValueError(f"precision: expected 'float32' or 'float64', got {self.precision!r}")
        for name, lo in (
            ("stretch_pairs", 0),
            ("horizon", 1),
            ("substeps", 1),
            ("iterations", 0),
            ("num_samples", 0),
            ("candidates", 1),
            ("unroll", 0),
        ):
            object.__setattr__(self, name, _checks.integer_setting(name, getattr(self, name), lo))
        for name, strict in (
            ("learning_rate", True),
            ("stretch_weight", False),
            ("effort_weight", False),
            ("temperature", True),
            ("stretch_temperature", True),
        ):
            v = _checks.setting(name, getattr(self, name), 0.0, strict=strict)
            object.__setattr__(self, name, v)


# ----------------------------------------------------------------------------------------------
# Task cost
# ----------------------------------------------------------------------------------------------


FIELD, DIRECT_MODE, TRACKING = "field", "direct", "tracking"


@pytree_dataclass
class TaskCost:
    """A differentiable task cost of predicted points (:func:`make_task_cost`,
    :func:`tracking_cost`). Three modes:

    * ``"field"``: ``candidates`` (C, K) are the object points each cover point may be matched
      to; their distance is the cover point's Dijkstra field (``grid`` (C, nx, ny, nz),
      interpolated trilinearly; blended into the straight-line distance to the cover point
      ``targets`` within two grid steps of it); the cost is the mean over cover points of the
      soft minimum over candidates (m);
    * ``"direct"``: the same with the Euclidean distance to the cover points ``targets``;
    * ``"tracking"``: ``sum_i w_i |p_i(t) - (anchor_i + desired_i t)|^2`` (m^2), the paper's
      desired velocities held over the horizon -- with H = 1 this is ``dt^2`` times the square
      of Eq. 1's objective.
    """

    grid: Float[Array, "C nx ny nz"]
    origin: Float[Array, " 3"]
    targets: Float[Array, "C 3"]
    candidates: Int[Array, "C K"]
    desired: Float[Array, "P 3"]
    weights: Float[Array, " P"]
    anchor: Float[Array, "P 3"]
    step: float = static_field(default=0.05)
    temperature: float = static_field(default=0.01)
    mode: str = static_field(default=FIELD)


def field_values(
    grid: Float[Array, "C nx ny nz"],
    origin: Float[Array, " 3"],
    step: float,
    cover: Int[Array, " M"],
    x: Float[Array, "M 3"],
) -> Float[Array, " M"]:
    """Trilinear interpolation of field ``cover[m]`` at ``x[m]`` for each m (differentiable in
    ``x``; outside the grid the nearest face's value), in the dtype of ``x``. Agrees with
    :func:`dirigid_jax.tasks.trilinear` entry by entry (the same corners, weights and sum).

    The eight corners of a cell come from one gather of its 2 x 2 x 2 window (the lowest corner
    is at most n - 2 on every axis, so the window is always inside the grid): on a large grid
    the cost is memory latency, and eight separate gathers fetched each cell eight times."""
    i0, f = trilinear_cell(grid.shape[1:], origin, step, x)
    start = jnp.concatenate([cover[:, None].astype(jnp.int32), i0], axis=1)  # (M, 4)
    window = jax.lax.gather(
        grid,
        start,
        jax.lax.GatherDimensionNumbers(
            offset_dims=(1, 2, 3), collapsed_slice_dims=(0,), start_index_map=(0, 1, 2, 3)
        ),
        slice_sizes=(1, 2, 2, 2),
        mode=jax.lax.GatherScatterMode.CLIP,  # in bounds already; clip guards a grid axis < 2
    )  # (M, 2, 2, 2)
    out = jnp.zeros(x.shape[0], dtype=x.dtype)
    for d in CORNERS:
        out = out + corner_weight(f, d) * window[:, d[0], d[1], d[2]].astype(x.dtype)
    return out


def task_cost(tc: TaskCost, points: Float[Array, "P 3"], time: Any = 0.0) -> Float[Array, ""]:
    """The task cost of points predicted ``time`` seconds ahead (see :class:`TaskCost`)."""
    dtype = points.dtype
    if tc.mode == TRACKING:
        target = tc.anchor.astype(dtype) + tc.desired.astype(dtype) * time
        return jnp.sum(tc.weights.astype(dtype) * jnp.sum((points - target) ** 2, axis=-1))
    num_c, k = tc.candidates.shape
    x = points[tc.candidates.reshape(-1)]  # (C K, 3)
    euclid = safe_norm(x.reshape(num_c, k, 3) - tc.targets.astype(dtype)[:, None, :])
    if tc.mode == FIELD:
        cover = jnp.repeat(jnp.arange(num_c), k)
        # The grid stays in its own dtype (float32: casting it would copy C x nx x ny x nz
        # values per evaluation); positions and weights are in the points' dtype.
        field = field_values(tc.grid, tc.origin.astype(dtype), tc.step, cover, x).reshape(num_c, k)
        # Within one grid step the straight-line distance (as the task's own correspondence
        # distance), beyond two the field, a smoothstep between: the coarse grid would
        # otherwise blur the minimum away from the cover point.
        u = jnp.clip(euclid / tc.step - 1.0, 0.0, 1.0)
        s = u * u * (3.0 - 2.0 * u)
        d = (1.0 - s) * euclid + s * field
    else:
        d = euclid
    t = jnp.asarray(tc.temperature, dtype)
    soft = -t * jax.nn.logsumexp(-d / t, axis=1) + t * jnp.log(jnp.asarray(k, dtype))
    return jnp.mean(soft)


def _empty(num_p: int) -> dict[str, Any]:
    return {
        "desired": jnp.zeros((num_p, 3)),
        "weights": jnp.zeros(num_p),
        "anchor": jnp.zeros((num_p, 3)),
    }


def tracking_cost(points: Any, desired: Any, weights: Any = None) -> TaskCost:
    """The ``"tracking"`` :class:`TaskCost`: follow the desired point velocities (P, 3) m/s
    from the current points, weighted by ``weights`` (P,) (default ones)."""
    p = jnp.asarray(points)
    d = jnp.asarray(desired, p.dtype)
    w = jnp.ones(p.shape[0], p.dtype) if weights is None else jnp.asarray(weights, p.dtype)
    if d.shape != p.shape or w.shape != (p.shape[0],):
        raise ValueError(
            f"desired, weights: expected shapes {p.shape} and ({p.shape[0]},), got "
            f"{d.shape} and {w.shape}"
        )
    return TaskCost(
        grid=jnp.zeros((1, 1, 1, 1)),
        origin=jnp.zeros(3),
        targets=jnp.zeros((1, 3)),
        candidates=jnp.zeros((1, 1), jnp.int32),
        desired=d,
        weights=w,
        anchor=p,
        mode=TRACKING,
    )


_ARGMIN_K = 16  # up to this many candidates: k passes of argmin instead of a partition


def _nearest_k(d: np.ndarray, k: int) -> np.ndarray:
    """Per row of ``d`` the indices of its ``k`` smallest entries, nearest first, ties to the
    lower index: the first ``k`` of a stable sort of each row. For k <= 16, k passes of
    ``argmin``, each masking the entry found with inf (the row's own infinite distances, of
    unreachable points, are first lowered to the largest float, so a masked entry is never
    found again); the horizon's whole candidate search on the (441, 400) two-cylinder
    distances, k = 4, took 3.4-4.4 ms against 4.5-6.4 ms with the partial partition before it,
    alternated in two runs, identical indices (stop 28). Beyond 16 a partial partition, then a
    sort of those k only (the full sort of every row took twice as long); ties at the k-th
    value then fall either way."""
    if k >= d.shape[1]:
        return np.argsort(d, axis=1, kind="stable")
    if k <= _ARGMIN_K:
        work = np.minimum(np.asarray(d, dtype=float), np.finfo(float).max)  # a fresh array
        rows = np.arange(d.shape[0])
        out = np.empty((d.shape[0], k), dtype=np.intp)
        for j in range(k):
            out[:, j] = i = np.argmin(work, axis=1)  # the first minimum: ties to the lower index
            work[rows, i] = np.inf
        return out
    idx = np.argpartition(d, k - 1, axis=1)[:, :k]
    order = np.argsort(np.take_along_axis(d, idx, axis=1), axis=1, kind="stable")
    return np.take_along_axis(idx, order, axis=1)


def make_task_cost(
    task: Any, points: Any, candidates: int = 4, temperature: float = 0.01, grid: Any = None
) -> TaskCost:
    """The :class:`TaskCost` of a :class:`~dirigid_jax.tasks.Task` at the current points (host).

    Candidates: for the fixed correspondence the cover point's own object point; otherwise the
    ``candidates`` object points nearest to the cover point by the task's correspondence
    distance now. ``grid`` (from :func:`dirigid_jax.tasks.field_grid`) may be passed to reuse it.
    """
    template = _task_cost_template(task, np.asarray(points).shape[0], temperature, grid)
    cand = task_candidates(task, points, candidates)
    return dataclasses.replace(template, candidates=jnp.asarray(cand, dtype=jnp.int32))


def _task_cost_template(task: Any, num_p: int, temperature: float, grid: Any) -> TaskCost:
    """Everything of :func:`make_task_cost` but the candidates (which depend on the points):
    device arrays that a controller builds once instead of once per call."""
    s = task.spec
    use_field = s.correspondence != DIRECT
    if use_field:
        g = field_grid(task, fill="extend") if grid is None else grid
    else:
        g = np.zeros((s.num_cover, 1, 1, 1), dtype=np.float32)
    return TaskCost(
        grid=g if isinstance(g, jax.Array) else jnp.asarray(g),
        origin=jnp.asarray(task.graph.origin),
        targets=jnp.asarray(s.cover),
        candidates=jnp.zeros((s.num_cover, 1), jnp.int32),
        **_empty(num_p),
        step=float(task.graph.step),
        temperature=float(temperature),
        mode=FIELD if use_field else DIRECT_MODE,
    )


def task_candidates(task: Any, points: Any, candidates: int = 4) -> np.ndarray:
    """(C, K) int32 (host): the candidate object points of every cover point -- the part of
    :func:`make_task_cost` that depends on the points, and the host work of every
    :class:`HorizonController` call (its other task-cost arrays are built once).

    Args:
        task: a :class:`~dirigid_jax.tasks.Task`.
        points: (P, 3) current object points (m).
        candidates: K >= 1, how many nearest object points per cover point (by the task's
            correspondence distance; the fixed correspondence keeps its one point).
    """
    if (
        isinstance(candidates, bool)
        or not isinstance(candidates, (int, np.integer))
        or candidates < 1
    ):
        raise ValueError(f"candidates: expected an integer >= 1, got {candidates!r}")
    s = task.spec
    if s.correspondence == FIXED:  # no read of the points (on a GPU a device-to-host copy)
        return np.arange(s.num_cover, dtype=np.int32)[:, None]
    p = np.asarray(points, dtype=float)
    k = min(int(candidates), p.shape[0])
    return _nearest_k(task.correspondence_distances(p), k).astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Rollout
# ----------------------------------------------------------------------------------------------


def so3_exp(omega: Float[Array, " 3"], h: Any) -> Float[Array, "3 3"]:
    """``exp([omega]_x h)`` by Rodrigues' formula, with a series near zero (finite derivatives
    at omega = 0)."""
    w = omega * h
    th2 = jnp.sum(w * w)
    small = th2 < 1e-8
    safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / safe)
    z = jnp.zeros_like(w[0])
    k = jnp.stack(
        [jnp.stack([z, -w[2], w[1]]), jnp.stack([w[2], z, -w[0]]), jnp.stack([-w[1], w[0], z])]
    )
    eye = jnp.eye(3, dtype=w.dtype)
    # [w]^2 = w w^T - |w|^2 I, elementwise (a 3 x 3 matrix product is a GPU kernel of its own).
    return eye + a * k + b * (w[:, None] * w[None, :] - th2 * eye)


def _ball_halfspace(x: Array, radius: Array, a: Array, b: Array) -> Array:
    """Exact Euclidean projection of x (6,) onto {|y| <= r} ∩ {a . y <= b} (|a| = 1, or a = 0).
    If the set is empty (b < -r), the point of the ball deepest into the half-space."""
    na = safe_norm(a)
    has = na > 0
    a_hat = jnp.where(has, a / jnp.where(has, na, 1.0), 0.0)
    s = jnp.sum(a_hat * x)
    y_half = x - jnp.maximum(s - b, 0.0) * a_hat
    n_x = safe_norm(x)
    y_ball = jnp.where(n_x > radius, x * (radius / jnp.where(n_x > 0, n_x, 1.0)), x)
    ok_half = safe_norm(y_half) <= radius
    ok_ball = (jnp.sum(a_hat * y_ball) <= b) | ~has
    # Both constraints active: the nearest point of the circle {|y| = r, a . y = b}.
    bb = jnp.clip(b, -radius, radius)
    perp = x - s * a_hat
    n_p = safe_norm(perp)
    # safe_sqrt, not sqrt(max(., 0)): with b >= r the argument is 0 up to rounding, and sqrt's
    # infinite derivative there would turn this (then unselected) branch's zero cotangent into NaN.
    ring = safe_sqrt(radius**2 - bb**2)
    unit = jnp.where(n_p > 1e-12, perp / jnp.where(n_p > 1e-12, n_p, 1.0), 0.0)
    y_both = bb * a_hat + ring * unit
    return jnp.where(ok_half, y_half, jnp.where(ok_ball, y_ball, y_both))


def feasible_twist(
    spec: NewControllerSpec, gripper_pos: Float[Array, "G 3"], u: Float[Array, "G 6"], h: Any
) -> Float[Array, "G 6"]:
    """Each gripper's twist projected onto its velocity ball and its collision half-space
    ``n . v h >= l_c - l`` at ``gripper_pos`` (the per-gripper sets of C; plan step ``h``)."""
    s = spec.settings
    dtype = u.dtype
    radius = jnp.asarray(s.radius, dtype)
    # In the plan's dtype: float64 obstacles in a float32 plan were float64 arithmetic (and
    # float64 matrix products, each a kernel of its own on a GPU) at every plan step.
    prims = as_primitives(cast_floats(spec.gripper_obstacles, dtype))
    if not prims:
        return jax.vmap(lambda x: _ball_halfspace(x, radius, jnp.zeros(6, dtype), jnp.inf))(u)

    def one(x: Array, pos: Array) -> Array:
        dist, normal = distance_and_normal(prims, pos)
        a = jnp.concatenate([-normal.astype(dtype), jnp.zeros(3, dtype)])
        b = ((dist - s.l_c) / h).astype(dtype)
        return _ball_halfspace(x, radius, a, b)

    # One vmap over the grippers (not a Python loop): half the operations in the rollout's loop.
    return jax.vmap(one)(u, gripper_pos)


@pytree_dataclass
class Rollout:
    """Predicted trajectory: H + 1 states (the start first) and the H feasible twists."""

    points: Float[Array, "H1 P 3"]
    gripper_pos: Float[Array, "H1 G 3"]
    gripper_rot: Float[Array, "H1 G 3 3"]
    twist: Float[Array, "H G 6"]


def resolved_unroll(settings: HorizonSettings, backend: str | None = None) -> int:
    """The ``unroll`` a plan compiles with: ``settings.unroll`` if set, else the whole horizon
    on an accelerator and 1 on the CPU (``backend``: JAX's default backend if None). Measured on
    an H200 (``benchmarks/horizon_timing.py``): unrolled, 21 ms instead of 39 ms per rope call
    and 29 instead of 53 ms per cloth call; on the CPU unrolling did not pay."""
    if settings.unroll:
        return settings.unroll
    backend = jax.default_backend() if backend is None else backend
    return 1 if backend == "cpu" else settings.horizon


def rollout(
    spec: NewControllerSpec,
    state: ObjectState,
    raw_plan: Float[Array, "H G 6"],
    h: Any,
    unroll: int = 1,
) -> Rollout:
    """Roll the model forward over the plan (module docstring; pure, vmappable over plans).
    ``unroll``: steps per iteration of the compiled loop (values change only by rounding).
    One compiled program also when called outside ``jit`` (eagerly the step loop, a closure,
    was compiled again on every call: 1.5-2 s for a 39-point rope over 10 steps)."""
    return _rollout_jit(spec, state, raw_plan, h, unroll)


def _rollout(
    spec: NewControllerSpec,
    state: ObjectState,
    raw_plan: Float[Array, "H G 6"],
    h: Any,
    unroll: int = 1,
) -> Rollout:
    dtype = state.points.dtype
    params = cast_floats(spec.params, dtype)
    grasp = spec.obj.grasp
    held = jnp.any(grasp, axis=0)
    owner = jnp.argmax(grasp, axis=0)  # the (first) gripper holding each point
    # One-hot (P, G) selection instead of indexing by ``owner``: the same values, and under
    # reverse mode a small matrix product instead of a scatter-add (slow on the CPU).
    pick = jax.nn.one_hot(owner, grasp.shape[0], dtype=dtype) * held[:, None]

    def step(carry: tuple[Array, Array, Array], u: Array) -> Any:
        p, x, r = carry
        q = feasible_twist(spec, x, u, h)
        st = ObjectState(points=p, gripper_pos=x, gripper_rot=r)
        pdot = predict_velocities(params, spec.obj, st, q, spec.obstacles, h)
        x_new = x + q[:, :3] * h
        r_new = jnp.einsum("gij,gjk->gik", r, jax.vmap(lambda w: so3_exp(w, h))(q[:, 3:]))
        r_own = jnp.einsum("pg,gij->pij", pick, r)
        local = jnp.einsum("pji,pj->pi", r_own, p - pick @ x)  # R^T (p - x)
        rigid = pick @ x_new + jnp.einsum("pg,gij,pj->pi", pick, r_new, local)
        p_new = jnp.where(held[:, None], rigid, p + pdot * h)
        return (p_new, x_new, r_new), (p_new, x_new, r_new, q)

    start = (state.points, state.gripper_pos, state.gripper_rot)
    _, (ps, xs, rs, qs) = jax.lax.scan(step, start, raw_plan.astype(dtype), unroll=unroll)
    return Rollout(
        points=jnp.concatenate([state.points[None], ps]),
        gripper_pos=jnp.concatenate([state.gripper_pos[None], xs]),
        gripper_rot=jnp.concatenate([state.gripper_rot[None], rs]),
        twist=qs,
    )


_rollout_jit = jax.jit(_rollout, static_argnames=("unroll",))


def watched_pairs(
    points: Float[Array, "P 3"], rest_distances: Float[Array, "P P"], k: int
) -> Int[Array, "K 2"]:
    """The ``k`` pairs (i < j) of the largest current ratio |p_i - p_j| / rest_ij (pure)."""
    num_p = points.shape[0]
    d = safe_norm(points[:, None, :] - points[None, :, :])
    rest = rest_distances.astype(points.dtype)
    upper = jnp.triu(jnp.ones((num_p, num_p), bool), 1) & (rest > 0)
    ratio = jnp.where(upper, d / jnp.where(upper, rest, 1.0), -jnp.inf).reshape(-1)
    k = min(k, num_p * (num_p - 1) // 2)
    _, flat = jax.lax.top_k(ratio, k)
    return jnp.stack([flat // num_p, flat % num_p], axis=1).astype(jnp.int32)


def _soft_ratio(points: Array, rest: Array, pairs: Array, temperature: float) -> Array:
    d = safe_norm(points[pairs[:, 0]] - points[pairs[:, 1]])
    ratio = d / rest[pairs[:, 0], pairs[:, 1]]
    return temperature * jax.nn.logsumexp(ratio / temperature)


@functools.partial(jax.jit, static_argnames=("settings",))
def plan_cost(
    spec: NewControllerSpec,
    settings: HorizonSettings,
    tc: TaskCost,
    state: ObjectState,
    raw_plan: Float[Array, "H G 6"],
    pairs: Int[Array, "K 2"] | None = None,
) -> Float[Array, ""]:
    """The horizon objective of a raw plan (module docstring), in metres. ``pairs`` (K, 2)
    restricts the stretching penalty to those pairs (:func:`watched_pairs`); None: all pairs.
    Jitted (``settings`` static), so one compiled program also when called outside ``jit``."""
    return _plan_cost_and_final_task(spec, settings, tc, state, raw_plan, pairs)[0]


def _plan_cost_and_final_task(
    spec: NewControllerSpec,
    settings: HorizonSettings,
    tc: TaskCost,
    state: ObjectState,
    raw_plan: Float[Array, "H G 6"],
    pairs: Int[Array, "K 2"] | None,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """:func:`plan_cost` and, beside it, the task cost after the last plan step."""
    h = settings.substeps * spec.settings.dt
    ro = _rollout(spec, state, raw_plan, h, resolved_unroll(settings))
    horizon = raw_plan.shape[0]
    dtype = state.points.dtype
    w = jnp.arange(1, horizon + 1, dtype=dtype)
    w = w / jnp.sum(w)
    times = h * jnp.arange(1, horizon + 1, dtype=dtype)
    task = jax.vmap(lambda p, t: task_cost(tc, p, t))(ro.points[1:], times)
    rest = spec.obj.rest_distances.astype(dtype)
    if settings.stretch_weight > 0:
        temp = settings.stretch_temperature
        if pairs is None:
            gamma = jax.vmap(lambda p: soft_stretch_ratio_core(p, rest, temp))(ro.points[1:])
        else:
            gamma = jax.vmap(lambda p: _soft_ratio(p, rest, pairs, temp))(ro.points[1:])
        stretch = settings.stretch_weight * jnp.maximum(gamma - spec.settings.gamma_s, 0.0) ** 2
    else:
        stretch = jnp.zeros(horizon, dtype)
    effort = settings.effort_weight * jnp.sum(ro.twist**2, axis=(1, 2))
    total = jnp.sum(w * task) + jnp.sum(stretch) / horizon + jnp.sum(effort) / horizon
    return total, task[-1]


@pytree_dataclass
class HorizonInfo:
    """What one replanning call did: costs of the seed chosen and the optimised plan, the
    executed command's projection status and constraint violation, the seed index (0: zero
    plan, 1: warm start, 2..: samples), the predicted task cost after H steps and how many Adam
    iterations met a non-finite gradient (its non-finite entries were replaced by 0 for that
    step; 0 in a healthy call)."""

    cost_start: Float[Array, ""]
    cost_end: Float[Array, ""]
    seed: Int[Array, ""]
    status: Int[Array, ""]
    max_violation: Float[Array, ""]
    stretching_active: Any
    predicted_task_cost: Float[Array, ""]
    nonfinite_gradients: Int[Array, ""]
    iterations: int = static_field(default=0)


@functools.partial(jax.jit, static_argnames=("settings",))
def plan(
    spec: NewControllerSpec,
    settings: HorizonSettings,
    tc: TaskCost,
    state: ObjectState,
    warm: Float[Array, "H G 6"],
    key: Array,
) -> tuple[Float[Array, "G 6"], Float[Array, "H G 6"], HorizonInfo]:
    """One replanning call (pure): the command to execute now, the optimised raw plan (for the
    next warm start) and a :class:`HorizonInfo`. Jitted (``settings`` static), so one compiled
    program also when called outside ``jit`` (the one :class:`HorizonController` runs)."""
    import optax

    dtype = state.points.dtype
    num_g = state.gripper_pos.shape[0]
    horizon = settings.horizon
    warm = warm.astype(dtype)
    c = build_constraints_core(
        spec.settings,
        state.points,
        state.gripper_pos,
        spec.obj.rest_distances,
        spec.pairs,
        cast_floats(spec.gripper_obstacles, dtype),
        stretched=screened_stretch(spec, state),
    )

    pairs = (
        watched_pairs(state.points, spec.obj.rest_distances, settings.stretch_pairs)
        if settings.stretch_pairs
        else None
    )

    def f(x: Array) -> tuple[Array, Array]:
        return _plan_cost_and_final_task(spec, settings, tc, state, x, pairs)

    seeds = [jnp.zeros_like(warm), warm]
    if settings.num_samples:
        samples = sample_feasible(key, c, settings.num_samples).reshape(-1, num_g, 6)
        const = jnp.broadcast_to(samples[:, None], (settings.num_samples, horizon, num_g, 6))
        seeds_arr = jnp.concatenate([jnp.stack(seeds), const.astype(dtype)])
    else:
        seeds_arr = jnp.stack(seeds)
    costs, finals = jax.vmap(f)(seeds_arr)
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
    best = jnp.argmin(costs)
    x0 = seeds_arr[best]
    opt = optax.adam(settings.learning_rate)

    # The best plan evaluated so far is carried with its cost and its final task cost (the
    # prediction reported in the info), so no extra rollout is needed after the loop.
    def body(carry: Any, _: Any) -> Any:
        x, st, bx, bf, bt, bad = carry
        (val, fin), g = jax.value_and_grad(f, has_aux=True)(x)
        finite = jnp.isfinite(g)
        bad = bad + (~jnp.all(finite)).astype(jnp.int32)  # counted, reported in the info
        g = jnp.where(finite, g, 0.0)
        better = val < bf
        bx = jnp.where(better, x, bx)
        bf = jnp.where(better, val, bf)
        bt = jnp.where(better, fin, bt)
        upd, st = opt.update(g, st, x)
        return (optax.apply_updates(x, upd), st, bx, bf, bt, bad), val

    init = (x0, opt.init(x0), x0, costs[best], finals[best], jnp.zeros((), jnp.int32))
    (x_last, _, bx, bf, bt, bad), _ = jax.lax.scan(body, init, None, length=settings.iterations)
    f_last, t_last = f(x_last)
    use_last = f_last < bf
    x_best = jnp.where(use_last, x_last, bx)
    f_best = jnp.where(use_last, f_last, bf)
    h = settings.substeps * spec.settings.dt
    first = feasible_twist(spec, state.gripper_pos, x_best[0], h)
    res = project_in_jit(first.reshape(-1), c, spec.backend, LOOP_PROJECTOR)
    ok = (res.status == Status.SOLVED) | (res.status == Status.FALLBACK)
    cmd = jnp.where(ok, res.x, 0.0).reshape(num_g, 6)
    info = HorizonInfo(
        cost_start=costs[best],
        cost_end=f_best,
        seed=best.astype(jnp.int32),
        status=res.status,
        max_violation=max_violation(cmd.reshape(-1), c),
        stretching_active=c.cone_active,
        predicted_task_cost=jnp.where(use_last, t_last, bt),
        nonfinite_gradients=bad,
        iterations=settings.iterations,
    )
    return cmd, x_best, info


def _shift(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x[1:], x[-1:]])


def _within_speed_bound(cmd: np.ndarray, settings: Any) -> np.ndarray:
    """The command in float64, shrunk by at most a rounding error so that it satisfies the speed
    bound ``|q_dot| dt <= dq_max`` (per gripper or joint) in float64 too: a float32 plan that lies
    on the ball's surface can exceed it by one float32 ulp once widened."""
    limit = float(settings.dq_max) / float(settings.dt)
    if VelocityBound(settings.velocity_bound) == VelocityBound.JOINT:
        norms = np.full(cmd.shape[0], np.linalg.norm(cmd))
    else:
        norms = np.linalg.norm(cmd, axis=-1)
    scale = np.where(norms > limit, limit / np.maximum(norms, 1e-300), 1.0)
    return cmd * scale[:, None]


_INFO_FIELDS = (
    "cost_start",
    "cost_end",
    "seed",
    "status",
    "max_violation",
    "stretching_active",
    "predicted_task_cost",
    "nonfinite_gradients",
)


def _pack_state(points: Any, gripper_pos: Any, gripper_rot: Any, warm: Any, dtype: Any) -> Any:
    """The call's float inputs as one flat host vector in ``dtype`` (NumPy), which the compiled
    call moves in one transfer. Off the CPU backend, device arrays among them are read together
    (``jax.device_get``: one synchronisation); on it NumPy reads them in place, without that
    pytree walk (~35 us per call here)."""
    parts: Any = (points, gripper_pos, gripper_rot, warm)
    if not _cpu_backend():
        parts = jax.device_get(parts)
    return np.concatenate([np.ravel(np.asarray(x, dtype=np.dtype(dtype))) for x in parts])


def _unpack_state(flat: Any, num_p: int, num_g: int, horizon: int) -> tuple[Array, ...]:
    sizes = (num_p * 3, num_g * 3, num_g * 9, horizon * num_g * 6)
    shapes = ((num_p, 3), (num_g, 3), (num_g, 3, 3), (horizon, num_g, 6))
    offsets = np.cumsum((0, *sizes))
    return tuple(
        flat[o : o + n].reshape(sh) for o, n, sh in zip(offsets, sizes, shapes, strict=False)
    )


def _pack_reply(cmd: Array, new_plan: Array, info: HorizonInfo) -> Array:
    """The command, the plan and the info's scalars as one vector in the plan's dtype (its
    integers are small, exact in float32): one device-to-host read per call, where a pytree
    of ten leaves was ten (on a GPU each a synchronisation of its own)."""
    dtype = new_plan.dtype
    scalars = jnp.stack([jnp.asarray(getattr(info, f)).astype(dtype) for f in _INFO_FIELDS])
    return jnp.concatenate([cmd.reshape(-1).astype(dtype), new_plan.reshape(-1), scalars])


def _unpack_reply(
    flat: np.ndarray, num_g: int, horizon: int, iterations: int
) -> tuple[np.ndarray, np.ndarray, HorizonInfo]:
    n_cmd, n_plan = num_g * 6, horizon * num_g * 6
    cmd = flat[:n_cmd].reshape(num_g, 6)
    new_plan = flat[n_cmd : n_cmd + n_plan].reshape(horizon, num_g, 6)
    vals = dict(zip(_INFO_FIELDS, flat[n_cmd + n_plan :], strict=True))
    for f in ("seed", "status", "nonfinite_gradients"):
        vals[f] = np.int32(round(float(vals[f])))
    vals["stretching_active"] = np.bool_(vals["stretching_active"] != 0)
    return cmd, new_plan, HorizonInfo(**vals, iterations=iterations)


def _replan_impl(
    spec: NewControllerSpec,
    settings: HorizonSettings,
    tc: TaskCost,
    flat_state: Array,
    key: Array,
    calls: Any,
) -> Array:
    """:func:`plan` at a state given as one flat vector (:func:`_pack_state`: points, gripper
    positions and rotations, warm plan), with the call's key ``fold_in(key, calls)``; the reply
    packed by :func:`_pack_reply`: the controller's one compiled call per replanning step."""
    num_g, num_p = spec.obj.grasp.shape
    points, pos, rot, warm = _unpack_state(flat_state, num_p, num_g, settings.horizon)
    state = ObjectState(points=points, gripper_pos=pos, gripper_rot=rot)
    cmd, new_plan, info = plan(spec, settings, tc, state, warm, jax.random.fold_in(key, calls))
    return _pack_reply(cmd, new_plan, info)


_replan = jax.jit(_replan_impl, static_argnames=("settings",))


# On the CPU the replanning call (rollouts and their gradients) is compiled without YNNPACK
# fusions (:mod:`dirigid_jax._compile`): 0.84x per call on the rope zig path, 0.82x on the
# two-cylinder cloth (alternated in one process).
_replan_cpu = jax.jit(
    _replan_impl, static_argnames=("settings",), compiler_options=CPU_COMPILE_OPTIONS
)


class HorizonController:
    """The receding-horizon controller in the closed loop (a ``LoopController``).

    ``HorizonController(new_controller, task, settings)``: ``new_controller`` supplies the
    object, model parameters, obstacles and the feasible set's settings (``NewController``);
    ``task`` is the :class:`~dirigid_jax.tasks.Task` whose cost the plan lowers (None: track
    the desired velocities passed to each call, :func:`tracking_cost`). Each call
    builds the :class:`TaskCost` at the current points, replans (warm start: the previous plan,
    shifted by one plan step every ``substeps`` calls) and returns the command with a dict for
    the log; ``last_info`` keeps the last call's :class:`HorizonInfo` (host values). On the CPU
    backend the replanning call is compiled with ``dirigid_jax._compile.CPU_COMPILE_OPTIONS``.
    """

    def __init__(
        self,
        controller: NewController,
        task: Any,
        settings: HorizonSettings | None = None,
        seed: int = 0,
        name: str = "horizon",
    ) -> None:
        if not isinstance(controller, NewController):
            raise ValueError(
                f"controller: expected a NewController, got {type(controller).__name__}"
            )
        self.controller = controller
        self.task = task
        self.settings = settings or HorizonSettings()
        self.name = name
        use_grid = task is not None and task.spec.correspondence != DIRECT
        # Built once and kept on the device (the largest input of every replanning call).
        self._grid = jnp.asarray(field_grid(task, fill="extend")) if use_grid else None
        g = controller.obj.num_grippers
        self._plan = np.zeros((self.settings.horizon, g, 6))
        self._key = jax.random.PRNGKey(_checks.integer_setting("seed", seed, 0))
        self._calls = 0
        self._template: tuple[float, TaskCost] | None = None  # (temperature, its cost)
        self.last_info: HorizonInfo | None = None

    def reset(self) -> None:
        self._plan[:] = 0.0
        self._calls = 0

    def _task_cost(self, points: Any) -> TaskCost:
        """The task cost at ``points``: the arrays that do not change between calls built once
        (on the device; again only if ``settings.temperature`` changes), the candidates now."""
        temperature = float(self.settings.temperature)
        if self._template is None or self._template[0] != temperature:
            num_p = self.controller.obj.rest_distances.shape[0]
            self._template = (
                temperature,
                _task_cost_template(self.task, num_p, temperature, self._grid),
            )
        cand = task_candidates(self.task, points, self.settings.candidates)
        return dataclasses.replace(self._template[1], candidates=cand)

    def __call__(
        self, state: ObjectState, desired: Any = None, weights: Any = None, obs: Any = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        spec = self.controller.spec
        check_state(spec.obj, state)
        s = self.settings
        dt = jnp.float32 if s.precision == "float32" else jnp.float64
        if dt == jnp.float64 and jnp.asarray(0.0, jnp.float64).dtype != jnp.float64:
            raise ValueError("precision: 'float64' needs jax_enable_x64")
        # No eager device operation: the state is read to the host (once, where it lives on a
        # device), packed there with the warm plan and moved with the one compiled call, which
        # derives the key; eager conversions, zeros and fold_in were each a device operation of
        # their own, and on a GPU each a launch or a transfer.
        flat = _pack_state(state.points, state.gripper_pos, state.gripper_rot, self._plan, dt)
        num_g, num_p = spec.obj.grasp.shape
        points = _unpack_state(flat, num_p, num_g, s.horizon)[0]  # the points in plan precision
        if self.task is None:
            if desired is None:
                raise ValueError("desired: a horizon controller without a task needs it")
            tc = tracking_cost(points, desired, weights)
        else:
            tc = self._task_cost(points)  # candidates searched in the plan's precision
        out = call_with_cpu_options(_replan_cpu, _replan, spec, s, tc, flat, self._key, self._calls)
        # One device-to-host read for the command, the plan and the info's scalars.
        cmd, new_plan, host = _unpack_reply(np.asarray(out), num_g, s.horizon, s.iterations)
        cmd = _within_speed_bound(np.asarray(cmd, dtype=float), spec.settings)
        self._calls += 1
        self._plan = np.asarray(new_plan, dtype=float)
        if self._calls % s.substeps == 0:
            self._plan = _shift(self._plan)
        self.last_info = host
        return cmd, {
            "status": int(host.status),
            "iterations": s.iterations,
            "model_evals": (s.num_samples + 2 + 2 * s.iterations + 1) * s.horizon,
            "objective_start": float(host.cost_start),
            "objective_end": float(host.cost_end),
            "iteration_cap": False,
            "stretching_active": bool(host.stretching_active),
            "nonfinite_gradients": int(host.nonfinite_gradients),
        }
