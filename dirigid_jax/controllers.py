"""Controllers: the paper's constrained projected-gradient controller and the Berenson 2013
benchmark (DESIGN §5).

:class:`NewController` minimises ``e(qdot) = sqrt(sum_i w_i |pdot_i(qdot) - pdot_d,i|^2)`` with the
directional-rigidity model and obstacle projection, over the feasible set C
(:mod:`dirigid_jax.constraints`), by projected gradient descent: exact ``jax.grad`` gradient
(or, for timing comparisons only, the paper's central differences), normalised; step
``dq_max / (2 dt)`` shrunk by 0.7 up to 12 times until e decreases; a trial step that leaves C is
replaced by its nearest point of C (:mod:`dirigid_jax.projection`); stop on a relative decrease
below 1e-6 or an iteration cap. The whole loop is one jitted function.

:class:`BenchmarkController` is Berenson 2013 as the authors' code ran it: stretching-corrected
desired motion, weighted damped least squares with the diminishing-rigidity Jacobian, a
per-gripper clamp, and null-space obstacle avoidance.

Desired motions are point *velocities* (m/s), weights are per point; commands are twists (G, 6)
in the DESIGN §3 convention.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm, safe_normalize
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.constraints import (
    ConstraintSet,
    ConstraintSettings,
    active_constraints,
    build_constraints,
    max_violation,
)
from dirigid_jax.geometry import StretchingPairs
from dirigid_jax.models import (
    DeformableObject,
    DiminishingRigidity,
    DirectionalRigidity,
    ObjectState,
    diminishing_jacobian_of,
    predict_velocities,
)
from dirigid_jax.obstacles import as_primitives, distance_and_normal
from dirigid_jax.projection import (
    FEASIBILITY_TOL,
    ClarabelProjector,
    Status,
    project_in_jit,
)


@pytree_dataclass
class OptimizerSettings:
    """Projected-gradient settings (static)."""

    max_iterations: int = static_field(default=50)
    max_backtracks: int = static_field(default=12)
    shrink: float = static_field(default=0.7)
    rel_tol: float = static_field(default=1e-6)
    gradient: str = static_field(default="autodiff")  # or "central" (the paper's, timing only)
    fd_step: float = static_field(default=1e-6)  # central-difference step (velocity units)

    def __post_init__(self) -> None:
        if self.gradient not in ("autodiff", "central"):
            raise ValueError(f"gradient: expected 'autodiff' or 'central', got {self.gradient!r}")
        if isinstance(self.max_iterations, int) and self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")
        if isinstance(self.shrink, float) and not 0.0 < self.shrink < 1.0:
            raise ValueError(f"shrink: expected a factor in (0, 1), got {self.shrink}")


@pytree_dataclass
class ControlInfo:
    """What one controller call did. ``status`` holds a :class:`~dirigid_jax.projection.Status`."""

    iterations: Int[Array, ""]
    model_evals: Int[Array, ""]  # objective evaluations (line search + numerical gradient)
    gradient_evals: Int[Array, ""]  # autodiff gradient evaluations (one forward + backward each)
    projections: Int[Array, ""]
    objective_start: Float[Array, ""]  # e(0)
    objective_end: Float[Array, ""]
    status: Int[Array, ""]
    stretching_active: Bool[Array, ""]
    active: Bool[Array, " K"]  # ball, half-spaces (one per gripper), cones
    max_violation: Float[Array, ""]


def _objective(
    params: DirectionalRigidity,
    obj: DeformableObject,
    state: ObjectState,
    obstacles: Any,
    dt: float,
    desired: Array,
    weights: Array,
    x: Array,
) -> Array:
    """Squared objective e(qdot)^2 (its gradient is finite everywhere; e = sqrt of it)."""
    pdot = predict_velocities(params, obj, state, x.reshape(-1, 6), obstacles, dt)
    return jnp.sum(weights * jnp.sum((pdot - desired) ** 2, axis=1))


def _central_gradient(f: Any, x: Array, h: float) -> Array:
    """The paper's numerical gradient: 2 * n sequential objective evaluations."""
    eye = jnp.eye(x.shape[0], dtype=x.dtype)

    def one(e: Array) -> Array:
        return (f(x + h * e) - f(x - h * e)) / (2.0 * h)

    return jax.lax.map(one, eye)


def optimize(
    params: DirectionalRigidity,
    obj: DeformableObject,
    state: ObjectState,
    obstacles: Any,
    c: ConstraintSet,
    desired: Float[Array, "P 3"],
    weights: Float[Array, " P"],
    x_init: Float[Array, " n"],
    dt: float,
    opt: OptimizerSettings,
    backend: str = "jax",
    projector: ClarabelProjector | None = None,
) -> tuple[Float[Array, " n"], ControlInfo]:
    """Projected gradient descent on e over C (pure; jit it). Returns the twist and the info."""
    n = c.dim
    dtype = desired.dtype

    def f2(x: Array) -> Array:
        return _objective(params, obj, state, obstacles, dt, desired, weights, x)

    def e(x: Array) -> Array:
        return jnp.sqrt(jnp.maximum(f2(x), 0.0))

    def feasible(x: Array) -> Array:
        return max_violation(x, c) <= FEASIBILITY_TOL

    def to_c(x: Array) -> tuple[Array, Array]:
        res = project_in_jit(x, c, backend, projector)
        return res.x, res.status

    zero = jnp.zeros(n, dtype)
    e_zero = e(zero)
    # Start: 0 (or the warm start), moved into C if it lies outside.
    x0 = x_init
    x0_in = feasible(x0)
    x0p, st0 = jax.lax.cond(x0_in, lambda x: (x, jnp.asarray(Status.SOLVED, jnp.int32)), to_c, x0)
    start_ok = (st0 == Status.SOLVED) | (st0 == Status.FALLBACK)
    f_start = e(x0p)
    # Keep the better of the projected start and 0 when 0 is feasible (guarantees e <= e(0)).
    zero_ok = feasible(zero)
    use_zero = zero_ok & (e_zero <= f_start)
    x0p = jnp.where(use_zero, zero, x0p)
    f_start = jnp.where(use_zero, e_zero, f_start)
    step0 = jnp.asarray(c.radius / 2.0, dtype)  # dq_max / (2 dt)

    grad_f2 = jax.grad(f2)

    def gradient(x: Array) -> tuple[Array, Array, Array]:
        if opt.gradient == "central":
            return (
                _central_gradient(f2, x, opt.fd_step),
                jnp.asarray(2 * n, jnp.int32),
                jnp.asarray(0, jnp.int32),
            )
        return grad_f2(x), jnp.asarray(0, jnp.int32), jnp.asarray(1, jnp.int32)

    def outer_cond(s):  # type: ignore[no-untyped-def]
        return (s["it"] < opt.max_iterations) & ~s["done"]

    def outer_body(s):  # type: ignore[no-untyped-def]
        x, fx = s["x"], s["f"]
        g, fd_evals, g_evals = gradient(x)
        gn = safe_norm(g)
        d = -safe_normalize(g)

        def ls_cond(t):  # type: ignore[no-untyped-def]
            return (t["k"] <= opt.max_backtracks) & ~t["accepted"]

        def ls_body(t):  # type: ignore[no-untyped-def]
            trial = x + t["step"] * d
            inside = feasible(trial)
            proj, st = jax.lax.cond(
                inside, lambda y: (y, jnp.asarray(Status.SOLVED, jnp.int32)), to_c, trial
            )
            good = (st == Status.SOLVED) | (st == Status.FALLBACK)
            f_try = e(proj)
            accepted = good & (f_try < fx)
            return {
                "k": t["k"] + 1,
                "step": t["step"] * opt.shrink,
                "accepted": accepted,
                "x": jnp.where(accepted, proj, t["x"]),
                "f": jnp.where(accepted, f_try, t["f"]),
                "evals": t["evals"] + 1,
                "proj": t["proj"] + (~inside).astype(jnp.int32),
                "fallback": t["fallback"] | (st == Status.FALLBACK),
            }

        t0 = {
            "k": jnp.asarray(0, jnp.int32),
            "step": step0,
            "accepted": jnp.asarray(False),
            "x": x,
            "f": fx,
            "evals": jnp.asarray(0, jnp.int32),
            "proj": jnp.asarray(0, jnp.int32),
            "fallback": jnp.asarray(False),
        }
        t = jax.lax.while_loop(ls_cond, ls_body, t0)
        rel = (fx - t["f"]) / jnp.maximum(fx, jnp.finfo(dtype).tiny)
        done = ~t["accepted"] | (rel < opt.rel_tol) | (gn == 0)
        return {
            "x": t["x"],
            "f": t["f"],
            "it": s["it"] + 1,
            "done": done,
            "evals": s["evals"] + t["evals"] + fd_evals,
            "grads": s["grads"] + g_evals,
            "proj": s["proj"] + t["proj"],
            "fallback": s["fallback"] | t["fallback"],
        }

    s0 = {
        "x": x0p,
        "f": f_start,
        "it": jnp.asarray(0, jnp.int32),
        "done": ~start_ok,
        "evals": jnp.asarray(3, jnp.int32),
        "grads": jnp.asarray(0, jnp.int32),
        "proj": (~x0_in).astype(jnp.int32),
        "fallback": st0 == Status.FALLBACK,
    }
    s = jax.lax.while_loop(outer_cond, outer_body, s0)
    status = jnp.where(
        start_ok, jnp.where(s["fallback"], Status.FALLBACK, Status.SOLVED), st0
    ).astype(jnp.int32)
    x = jnp.where(start_ok, s["x"], zero)
    info = ControlInfo(
        iterations=s["it"],
        model_evals=s["evals"],
        gradient_evals=s["grads"],
        projections=s["proj"],
        objective_start=e_zero,
        objective_end=jnp.where(start_ok, s["f"], e_zero),
        status=status,
        stretching_active=c.cone_active,
        active=active_constraints(x, c),
        max_violation=max_violation(x, c),
    )
    return x, info


def _check_motion(obj: DeformableObject, desired: Any, weights: Any) -> tuple[Any, Any]:
    """Validate desired velocities (P, 3) and weights (P,) on the host (no eager JAX ops)."""
    num_p = obj.num_points
    pd = _host_array("desired_velocity", desired, (num_p, 3), "(P, 3)")
    if weights is None:
        return pd, np.ones(num_p, dtype=pd.dtype)
    w = _host_array("weights", weights, (num_p,), "(P,)")
    if np.any(w < 0):
        raise ValueError("weights: expected non-negative per-point weights")
    return pd, w


def _host_array(name: str, x: Any, shape: tuple[int, ...], sym: str) -> np.ndarray:
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.floating):
        a = a.astype(float)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {sym} = {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return a


class NewController:
    """The paper's controller (Eq. 1): constrained projected gradient on the directional model.

    ``controller(state, desired_velocity, weights=None, warm_start=None)`` returns
    ``(twist (G, 6), ControlInfo)``. ``backend`` selects the projection (``"jax"``: Dykstra in the
    same jit with a Clarabel fallback; ``"clarabel"``: Clarabel through a host callback).
    """

    def __init__(
        self,
        obj: DeformableObject,
        pairs: StretchingPairs,
        params: DirectionalRigidity | None = None,
        obstacles: Any = None,
        settings: ConstraintSettings | None = None,
        optimizer: OptimizerSettings | None = None,
        backend: str = "jax",
    ) -> None:
        if backend not in ("jax", "clarabel"):
            raise ValueError(f"backend: expected 'jax' or 'clarabel', got {backend!r}")
        self.obj = obj
        self.pairs = pairs
        self.params = params or DirectionalRigidity()
        self.obstacles = tuple(as_primitives(obstacles))
        self.settings = settings or ConstraintSettings()
        self.optimizer = optimizer or OptimizerSettings()
        self.backend = backend
        # Inside the loop a projection only has to be feasible (the interior point guarantees it)
        # and near-optimal; the Newton polish would cost ~0.2 ms per projection for 1e-6 in x.
        self.projector = ClarabelProjector(polish=False)
        self._run = jax.jit(self._step)

    def _step(
        self,
        params: DirectionalRigidity,
        obj: DeformableObject,
        state: ObjectState,
        desired: Array,
        weights: Array,
        x_init: Array,
    ) -> tuple[Array, ControlInfo]:
        c = build_constraints(
            self.settings,
            state.points,
            state.gripper_pos,
            obj.rest_distances,
            self.pairs,
            self.obstacles,
        )
        x, info = optimize(
            params,
            obj,
            state,
            self.obstacles,
            c,
            desired,
            weights,
            x_init,
            self.settings.dt,
            self.optimizer,
            self.backend,
            self.projector,
        )
        return x.reshape(-1, 6), info

    def constraints(self, state: ObjectState) -> ConstraintSet:
        return build_constraints(
            self.settings,
            state.points,
            state.gripper_pos,
            self.obj.rest_distances,
            self.pairs,
            self.obstacles,
        )

    def __call__(
        self, state: ObjectState, desired_velocity: Any, weights: Any = None, warm_start: Any = None
    ) -> tuple[Array, ControlInfo]:
        pd, w = _check_motion(self.obj, desired_velocity, weights)
        n = 6 * self.obj.num_grippers
        if warm_start is None:
            x0 = np.zeros(n, pd.dtype)
        else:
            x0 = _host_array("warm_start", np.reshape(np.asarray(warm_start), (-1,)), (n,), "(6G,)")
        return self._run(self.params, self.obj, state, pd, w, x0)


# ----------------------------------------------------------------------------------------------
# Benchmark: Berenson 2013
# ----------------------------------------------------------------------------------------------


@pytree_dataclass
class BenchmarkSettings:
    dt: float = static_field(default=0.01)
    dq_max: float = static_field(default=0.002)
    gamma_s: float = static_field(default=1.10)
    damping: float = static_field(default=1e-4)  # lambda of the damped least squares
    beta_c: float = static_field(default=200.0)  # obstacle severity decay (1/m)
    avoid_offset: float = static_field(default=0.005)  # severity is 1 below this distance (m)
    correction_gain: float = static_field(default=0.5)

    def __post_init__(self) -> None:
        _checks.setting("dt", self.dt, 0.0, strict=True)
        _checks.setting("dq_max", self.dq_max, 0.0, strict=True)
        _checks.setting("gamma_s", self.gamma_s, 1.0)
        _checks.setting("damping", self.damping, 0.0)
        _checks.setting("beta_c", self.beta_c, 0.0)


@pytree_dataclass
class BenchmarkInfo:
    stretched_edges: Int[Array, ""]
    severity: Float[Array, " G"]
    clamped: Bool[Array, " G"]
    status: Int[Array, ""]


def stretching_correction(
    points: Float[Array, "P 3"],
    edges: Int[Array, "E 2"],
    rest_lengths: Float[Array, " E"],
    gamma_s: float,
    gain: float = 0.5,
) -> tuple[Float[Array, "P 3"], Int[Array, ""]]:
    """For every edge longer than gamma_s * rest: move each end toward the other by
    ``gain * (dist - rest)`` along the unit edge direction (a displacement, metres)."""
    pi = points[edges[:, 0]]
    pj = points[edges[:, 1]]
    dist = safe_norm(pj - pi)
    over = dist > gamma_s * rest_lengths
    mag = jnp.where(over, gain * (dist - rest_lengths), 0.0)
    corr = mag[:, None] * safe_normalize(pj - pi)
    out = jnp.zeros_like(points).at[edges[:, 0]].add(corr).at[edges[:, 1]].add(-corr)
    return out, jnp.sum(over).astype(jnp.int32)


def combine_with_correction(
    task: Float[Array, "P 3"], correction: Float[Array, "P 3"]
) -> Float[Array, "P 3"]:
    """Stretching correction plus the part of the task motion perpendicular to it, per point."""
    s_hat = safe_normalize(correction)
    perp = task - jnp.sum(task * s_hat, axis=1, keepdims=True) * s_hat
    return correction + perp


def benchmark_control(
    params: DiminishingRigidity,
    obj: DeformableObject,
    state: ObjectState,
    edges: Array,
    rest_lengths: Array,
    obstacles: Any,
    desired: Array,
    weights: Array,
    settings: BenchmarkSettings,
) -> tuple[Array, BenchmarkInfo]:
    """Berenson 2013 (pure; jit it). Returns the twist (G, 6) and the info."""
    num_g = state.gripper_pos.shape[0]
    corr, n_over = stretching_correction(
        state.points, edges, rest_lengths, settings.gamma_s, settings.correction_gain
    )
    pd = combine_with_correction(desired, corr / settings.dt)
    jac = diminishing_jacobian_of(params, obj, state)
    wv = jnp.repeat(weights, 3)
    jtw = jac.T * wv[None, :]
    lhs = jtw @ jac + settings.damping * jnp.eye(6 * num_g, dtype=pd.dtype)
    q = jnp.linalg.solve(lhs, jtw @ pd.reshape(-1)).reshape(num_g, 6)
    vmax = settings.dq_max / settings.dt
    q, clamped = _clamp(q, vmax)
    prims = as_primitives(obstacles)
    if prims:
        dist, normal = jax.vmap(lambda x: distance_and_normal(prims, x))(state.gripper_pos)
        severity = jnp.minimum(1.0, jnp.exp(-settings.beta_c * (dist - settings.avoid_offset)))
        # Null-space blend with the point Jacobian J_c = [I 0] of the gripper centre: the
        # avoidance motion sets v_g, the null space keeps omega_g.
        v_avoid = normal * vmax
        v = severity[:, None] * v_avoid + (1.0 - severity[:, None]) * q[:, :3]
        q = jnp.concatenate([v, q[:, 3:]], axis=1)
        q, clamped2 = _clamp(q, vmax)
        clamped = clamped | clamped2
    else:
        severity = jnp.zeros(num_g, pd.dtype)
    info = BenchmarkInfo(
        stretched_edges=n_over,
        severity=severity,
        clamped=clamped,
        status=jnp.asarray(Status.SOLVED, jnp.int32),
    )
    return q, info


def _clamp(q: Array, vmax: float) -> tuple[Array, Array]:
    n = safe_norm(q)
    over = n > vmax
    return jnp.where(over[:, None], q * (vmax / jnp.where(over, n, 1.0))[:, None], q), over


class BenchmarkController:
    """Berenson 2013 benchmark controller (DESIGN §5). ``edges`` are the rest-mesh edges."""

    def __init__(
        self,
        obj: DeformableObject,
        edges: Any,
        rest_positions: Any,
        params: DiminishingRigidity | None = None,
        obstacles: Any = None,
        settings: BenchmarkSettings | None = None,
    ) -> None:
        e = np.asarray(edges)
        if e.ndim != 2 or e.shape[1] != 2:
            raise ValueError(f"edges: expected an integer array of shape (E, 2), got {e.shape}")
        x = np.asarray(rest_positions, dtype=float)
        self.obj = obj
        self.edges = jnp.asarray(e)
        self.rest_lengths = jnp.asarray(np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1))
        self.params = params or DiminishingRigidity()
        self.obstacles = tuple(as_primitives(obstacles))
        self.settings = settings or BenchmarkSettings()
        self._run = jax.jit(
            lambda p, o, s, pd, w: benchmark_control(
                p, o, s, self.edges, self.rest_lengths, self.obstacles, pd, w, self.settings
            )
        )

    def __call__(
        self, state: ObjectState, desired_velocity: Any, weights: Any = None
    ) -> tuple[Array, BenchmarkInfo]:
        pd, w = _check_motion(self.obj, desired_velocity, weights)
        return self._run(self.params, self.obj, state, pd, w)
