"""Controllers: the paper's constrained projected-gradient controller and the Berenson 2013
benchmark, as pure jitted functions over frozen specs, with thin validating wrappers.

* :func:`new_control` (wrapped by :class:`NewController`) minimises the Eq. 1 objective
  ``e(qdot) = sqrt(sum_i w_i |pdot_i(qdot) - pdot_d,i|^2)`` (:func:`controller_objective`, with
  the directional-rigidity model and the Eq. 9 obstacle projection) over the feasible set C
  (:mod:`dirigid_jax.constraints`) by projected gradient descent (:mod:`dirigid_jax.optimize`):
  exact ``jax.grad`` gradient (or the paper's central differences), normalised; step
  ``dq_max / (2 dt)`` shrunk by 0.7 up to 12 times until e decreases; a trial step that leaves C
  is replaced by its nearest point of C (:mod:`dirigid_jax.projection`).
* :func:`benchmark_control` (wrapped by :class:`BenchmarkController`) is Berenson 2013 as the
  authors' code ran it: the stretching-corrected desired motion, weighted damped least squares
  with the diminishing-rigidity Jacobian, the authors' weighted per-gripper clamp, and null-space
  obstacle avoidance.

The specs (:class:`NewControllerSpec`, :class:`BenchmarkSpec`) hold the object, pairs,
parameters and obstacles as pytree data and the settings as static fields: one compiled function
serves every instance with equal settings, and a spec can be traced (vmapped over parameters or
obstacles). Desired motions are point *velocities* (m/s) with per-point weights; commands are
twists (G, 6), ``[v (m/s, world), omega (rad/s, gripper frame)]``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from dirigid_jax import _checks
from dirigid_jax._compile import (
    CPU_COMPILE_OPTIONS,
    CPU_SEQUENTIAL_OPTIONS,
    call_with_cpu_options,
    cpu_options_apply,
)
from dirigid_jax._math import cast_floats, safe_norm, safe_normalize, safe_sqrt
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.constraints import (
    ConstraintSet,
    ConstraintSettings,
    active_constraints,
    build_constraints,
    build_constraints_core,
    max_violation,
)
from dirigid_jax.geometry import (
    StretchingPairs,
    StretchScreen,
    check_pairs,
    stretch_exceeds_core,
    stretch_screen,
)
from dirigid_jax.models import (
    DeformableObject,
    DiminishingRigidity,
    DirectionalRigidity,
    ObjectState,
    check_state,
    component_predict,
    diminishing_jacobian_of,
    reach_bound,
)
from dirigid_jax.obstacles import (
    NearPoints,
    as_primitives,
    component_point_terms,
    distance_and_normal,
    near_points,
)
from dirigid_jax.optimize import OptimizerSettings, projected_gradient
from dirigid_jax.options import Backend, resolve
from dirigid_jax.projection import FEASIBILITY_TOL, LOOP_PROJECTOR, project_in_jit
from dirigid_jax.results import BenchmarkInfo, ControlInfo, Status

__all__ = [
    "AUTHORS_WORLD_SCALE",
    "BenchmarkController",
    "BenchmarkSettings",
    "BenchmarkSpec",
    "NewController",
    "NewControllerSpec",
    "OptimizerSettings",
    "benchmark_control",
    "benchmark_desired_motion",
    "clamp_weighted",
    "controller_objective",
    "loop_objective2",
    "new_control",
    "screened_stretch",
    "stretching_correction",
]

# The authors ran their Bullet world scaled x20 (lengths only; time and angles unscaled).
AUTHORS_WORLD_SCALE = 20.0


# ----------------------------------------------------------------------------------------------
# The new controller (Eq. 1)
# ----------------------------------------------------------------------------------------------


@pytree_dataclass
class NewControllerSpec:
    """Everything the new controller needs besides the state and the desired motion.

    ``obstacles`` are what the model sees (Eq. 9: the contact surfaces as the object's points
    meet them); ``gripper_obstacles`` are what the collision constraint (Eq. 10) keeps ``l_c``
    away from (the bare surfaces). Settings are static.
    """

    obj: DeformableObject
    pairs: StretchingPairs
    params: DirectionalRigidity
    obstacles: tuple[Any, ...]
    gripper_obstacles: tuple[Any, ...]
    settings: ConstraintSettings = static_field(default=ConstraintSettings())
    optimizer: OptimizerSettings = static_field(default=OptimizerSettings())
    backend: Backend = static_field(default=Backend.JAX)
    # The float32 screen of obj's rest distances for Eq. 11's test (geometry.stretch_screen;
    # NewController makes it for objects of 256 points or more). It must be that of ``obj``:
    # a spec changed by hand with another object must drop it (None: the exact test alone).
    stretch_screen: StretchScreen | None = None


def controller_objective(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Float[Array, "P 3"],
    weights: Float[Array, " P"] | None,
    twist: Float[Array, "G 6"],
) -> Float[Array, ""]:
    """The Eq. 1 objective ``e(qdot) = sqrt(sum_i w_i |pdot_i(qdot) - pdot_d,i|^2)`` (m/s).

    Pure and differentiable in every argument (twist, state, desired motion, weights, the
    model parameters in ``spec.params``): the documented entry point for gradients of the
    controller's objective. At e = 0 its gradient is 0 (a subgradient of the norm there).
    ``twist`` may be (G, 6) or (6G,); ``weights`` None means ones.
    """
    x = jnp.reshape(twist, (-1,))
    if weights is None:
        weights = jnp.ones(state.points.shape[0], state.points.dtype)
    # safe_sqrt: at e = 0 (a kink of the norm) the gradient is the subgradient 0, not NaN.
    return safe_sqrt(_objective2(spec, state, desired, weights, x))


def _objective2(
    spec: NewControllerSpec, state: ObjectState, desired: Array, weights: Array, x: Array
) -> Array:
    return _objective2_t(spec, state, state.points.T, desired.T, weights, x)


def _objective2_t(
    spec: NewControllerSpec,
    state: ObjectState,
    points_t: Array,
    desired_t: Array,
    weights: Array,
    x: Array,
    point_terms: tuple[Array, ...] | None = None,
    near: NearPoints | None = None,
) -> Array:
    """e(x)^2 on component-major (3, P) arrays: the transposes of the points and the desired
    velocities, and the points' obstacle terms of Eq. 9 and those near an obstacle, made once
    per call by :func:`new_control`, outside its loops."""
    pdot_t = component_predict(
        spec.params,
        spec.obj,
        state,
        x.reshape(-1, 6),
        spec.obstacles,
        spec.settings.dt,
        points_t,
        point_terms,
        near=near,
    )
    return jnp.sum(weights * jnp.sum((pdot_t - desired_t) ** 2, axis=0))


def loop_objective2(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Float[Array, "P 3"],
    weights: Float[Array, " P"],
    radius: Any,
) -> Callable[[Array], Array]:
    """``x -> e(x)^2`` as :func:`new_control`'s search evaluates it (inputs already cast to the
    points' dtype): what depends on the state only is made here, once, outside the loops -- the
    transposes of the points and the desired velocities, the points' Eq. 9 terms, and which
    points can reach an obstacle within ``dt`` under a twist of the velocity ball of ``radius``
    (:func:`~dirigid_jax.obstacles.near_points`: Eq. 9 runs on those alone, none if none can,
    exactly). The same values as :func:`controller_objective` squared, for every ``x`` in that
    ball."""
    points_t, desired_t = state.points.T, desired.T
    terms = near = None
    if spec.obstacles:
        terms = component_point_terms(points_t, spec.obstacles)
        near = near_points(points_t, terms, _search_reach(spec, state, radius))

    def f2(x: Array) -> Array:
        return _objective2_t(spec, state, points_t, desired_t, weights, x, terms, near)

    return f2


def _cast_spec(spec: NewControllerSpec, dtype: Any) -> NewControllerSpec:
    """``spec`` with its parameters and obstacles in ``dtype`` (the points' dtype, in which
    :func:`loop_objective2` and the controller's search compute)."""
    return dataclasses.replace(
        spec,
        params=cast_floats(spec.params, dtype),
        obstacles=cast_floats(spec.obstacles, dtype),
        gripper_obstacles=cast_floats(spec.gripper_obstacles, dtype),
    )


def _search_reach(spec: NewControllerSpec, state: ObjectState, radius: Any) -> Array:
    """(P,) metres: how far each point can move in one step (``dt``) under any twist the new
    controller's search evaluates (:func:`~dirigid_jax.models.reach_bound`). Every such twist
    lies in C up to the feasibility tolerance and a central difference's step, so no gripper
    6-vector is faster than the velocity ball's ``radius`` plus those."""
    speed = radius * (1.0 + 1e-3) + 2.0 * spec.optimizer.fd_step + FEASIBILITY_TOL
    return reach_bound(spec.params, spec.obj, state, speed) * spec.settings.dt


@jax.custom_jvp
def _not_differentiable(x: Any) -> Any:
    return x


@_not_differentiable.defjvp
def _not_differentiable_jvp(primals: Any, tangents: Any) -> Any:
    raise ValueError(
        "new_control / NewController: the command is the result of an iterative constrained "
        "search (line search, projections) and is not differentiable; differentiate "
        "dirigid_jax.controller_objective (the Eq. 1 objective) instead"
    )


def screened_stretch(spec: NewControllerSpec, state: ObjectState) -> Array | None:
    """Eq. 11's ``gamma > gamma_s`` through the spec's float32 screen where it has one and the
    state is float64 (:func:`~dirigid_jax.geometry.stretch_exceeds_core`: the same answer);
    None otherwise (the constraints then compute gamma exactly)."""
    if spec.stretch_screen is None or state.points.dtype != jnp.float64:
        return None
    return stretch_exceeds_core(
        state.points,
        spec.obj.rest_distances,  # float64: the screen exists only beside float64 rest distances
        spec.stretch_screen,
        spec.settings.gamma_s,
    )


def _new_control_core(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Any,
    weights: Any,
    warm_start: Any,
    stretched: Any = None,
) -> tuple[Array, ControlInfo]:
    """:func:`new_control`'s body; ``stretched`` (optional) is Eq. 11's ``gamma > gamma_s``
    decided beforehand (by :func:`screened_stretch`, in a program of its own)."""
    state, desired, weights = _not_differentiable((state, desired, weights))
    dtype = state.points.dtype
    spec = _cast_spec(spec, dtype)
    desired, weights, x_init = cast_floats((desired, weights, warm_start), dtype)
    # None (the wrapper's defaults): made in the program, so that the validated call makes and
    # transfers no host arrays for them. The barrier keeps XLA from folding the constants into
    # the objective, so the program computes bit for bit what it computes for passed arrays.
    if weights is None:
        weights = jax.lax.optimization_barrier(jnp.ones(state.points.shape[0], dtype))
    if x_init is None:
        x_init = jax.lax.optimization_barrier(jnp.zeros(6 * state.gripper_pos.shape[0], dtype))
    c = build_constraints_core(
        spec.settings,
        state.points,
        state.gripper_pos,
        spec.obj.rest_distances,
        spec.pairs,
        spec.gripper_obstacles,
        stretched=screened_stretch(spec, state) if stretched is None else stretched,
    )

    f2 = loop_objective2(spec, state, desired, weights, c.radius)

    def project(x: Array) -> tuple[Array, Array]:
        res = project_in_jit(x, c, spec.backend, LOOP_PROJECTOR)
        return res.x, res.status

    def feasible(x: Array) -> Array:
        return max_violation(x, c) <= FEASIBILITY_TOL

    step0 = c.radius / 2.0  # dq_max / (2 dt)
    s = projected_gradient(f2, x_init, project, feasible, step0, spec.optimizer)
    ok = (s.status == Status.SOLVED) | (s.status == Status.FALLBACK)
    status = jnp.where(ok, jnp.where(s.fallback, Status.FALLBACK, Status.SOLVED), s.status)
    x = jnp.where(ok, s.x, jnp.zeros_like(s.x))
    e_zero = jnp.sqrt(jnp.maximum(f2(jnp.zeros_like(x)), 0.0))
    info = ControlInfo(
        iterations=s.iteration,
        model_evals=s.model_evals + 1,
        gradient_evals=s.gradient_evals,
        projections=s.projections,
        objective_start=e_zero,
        objective_end=jnp.where(ok, s.f, e_zero),
        status=status.astype(jnp.int32),
        stretching_active=c.cone_active,
        iteration_cap=ok & ~s.done,
        active=active_constraints(x, c),
        max_violation=max_violation(x, c),
    )
    return x.reshape(-1, 6), info


@jax.jit
def new_control(
    spec: NewControllerSpec,
    state: ObjectState,
    desired: Float[Array, "P 3"],
    weights: Float[Array, " P"] | None = None,
    warm_start: Float[Array, " n"] | None = None,
) -> tuple[Float[Array, "G 6"], ControlInfo]:
    """One call of the paper's controller (pure; jit and vmap it; not differentiable).

    Args:
        spec: object, pairs, parameters, obstacles and settings.
        state: current points and gripper poses.
        desired: (P, 3) desired point velocities (m/s).
        weights: (P,) non-negative weights; None means ones (made inside the program).
        warm_start: (6G,) starting twist; None means zeros, the paper's start at qdot = 0
            (made inside the program); used only if it is no worse than 0.

    Returns:
        The command (G, 6) and a :class:`~dirigid_jax.results.ControlInfo`. An empty feasible
        set gives status ``INFEASIBLE`` and zero motion.

    Jitted, so one compiled program also when called outside ``jit`` (eagerly, its loops over
    fresh closures were traced and compiled again on every call: ~6.5 s per call for a 39-point
    rope); under a caller's ``jit`` or ``vmap`` it is inlined.
    """
    return _new_control_core(spec, state, desired, weights, warm_start)


# The CPU split for large objects (NewController's validated call): Eq. 11's float32 screen in a
# program of its own (a large reduction, fast through XLA's YNNPACK fusions) and the rest of the
# call in a program compiled without them (:mod:`dirigid_jax._compile`: its many small
# reductions are faster as XLA's own fused loops). Cloth 30 x 50: 0.73x / 0.76x the one-program
# call (slack / stretched, alternated in one process); cloth 20 x 20 0.98-1.14x and the rope
# 0.93-1.02x, hence only from SPLIT_MIN_POINTS points on. The commands differ from the one
# program's in the last bits only (reduction order).
SPLIT_MIN_POINTS = 1000
_screen_jit = jax.jit(screened_stretch)
_new_control_cpu = jax.jit(_new_control_core, compiler_options=CPU_COMPILE_OPTIONS)
_new_control_default = jax.jit(_new_control_core)

# Small objects (NewController's validated call on the CPU): the one program, scheduled one
# operation after another (:data:`~dirigid_jax._compile.CPU_SEQUENTIAL_OPTIONS`; the same
# operations, so the same commands to the last bit). Up to SEQUENTIAL_MAX_POINTS points, where
# the call is a few hundred tiny operations and handing them between XLA's worker threads cost
# more than they do (rope 29, alternated in one process: see docs/library.md); a 400-point cloth
# is faster with XLA's default, concurrent order.
SEQUENTIAL_MAX_POINTS = 200
_new_control_sequential = jax.jit(_new_control_core, compiler_options=CPU_SEQUENTIAL_OPTIONS)


def _untraced(state: ObjectState, *arrays: Any) -> bool:
    """No argument is traced: the call is not inside a caller's ``jit``/``vmap``/``grad``,
    where a program of one's own (compile options) cannot be used. ``arrays``: the call's other
    array arguments (or None). The state's three arrays are named rather than found by a walk
    of the pytree, which cost a rope's call a few microseconds."""
    leaves = (state.points, state.gripper_pos, state.gripper_rot, *arrays)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def _split_applies(spec: NewControllerSpec, state: ObjectState, *args: Any) -> bool:
    """Whether the CPU split applies to this call (``args``: its other array arguments)."""
    p = state.points
    return (
        spec.stretch_screen is not None
        and p.shape[0] >= SPLIT_MIN_POINTS
        and p.dtype == np.float64
        and cpu_options_apply()  # two programs only where the second gets the options
        and _untraced(state, *args)
    )


def _sequential_applies(state: ObjectState, *args: Any) -> bool:
    """Whether the sequentially scheduled program applies (``args``: the call's other arrays)."""
    return (
        state.points.shape[0] <= SEQUENTIAL_MAX_POINTS
        and cpu_options_apply()
        and _untraced(state, *args)
    )


def _motion(
    obj: DeformableObject, desired: Any, weights: Any, ones: bool = True
) -> tuple[Any, Any]:
    """Validate desired velocities (P, 3) and weights (P,), without eager JAX operations;
    weights None become ones (or stay None with ``ones=False``, for a callee that makes them)."""
    dims: dict[str, Any] = {"P": obj.rest_distances.shape[0], "@sources": {"P": "the object"}}
    pd = _checks.array("desired_velocity", desired, ("P", 3), dims, convert=False)
    if weights is None:
        return pd, (np.ones(dims["P"], dtype=np.dtype(pd.dtype)) if ones else None)
    w = _checks.array("weights", weights, ("P",), dims, convert=False)
    if not isinstance(w, jax.core.Tracer) and _checks.any_negative(np.asarray(w)):
        raise ValueError("weights: expected non-negative per-point weights")
    return pd, w


def _as_twist(name: str, x: Any, num_g: int) -> Any:
    """A (G, 6) or (6G,) twist as a flat (6G,) vector (shape always, finite when concrete)."""
    if x is None:
        raise ValueError(f"{name}: expected a (G, 6) twist, got None")
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        t = x
    else:
        try:
            t = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{name}: expected a (G, 6) array of floats, got {x!r:.60}") from e
    if tuple(t.shape) not in ((num_g, 6), (6 * num_g,)):
        raise ValueError(
            f"{name}: expected shape (G, 6) = ({num_g}, 6) or (6G,) = ({6 * num_g},), "
            f"got {tuple(t.shape)}"
        )
    return _checks.array(name, t.reshape(-1), (6 * num_g,), convert=False)


def _settings(name: str, value: Any, cls: type) -> Any:
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise ValueError(f"{name}: expected {cls.__name__}, got {type(value).__name__}")
    return value


class NewController:
    """The paper's controller (Eq. 1): constrained projected gradient on the directional model.

    ``controller(state, desired_velocity, weights=None, warm_start=None)`` returns
    ``(twist (G, 6), ControlInfo)``; it is a validating wrapper over the jitted pure function
    :func:`new_control` on :attr:`spec`. The controller is immutable: :meth:`replace` returns
    one with other obstacles, parameters or settings.

    Args:
        obj: the object (:meth:`~dirigid_jax.DeformableObject.create`).
        pairs: stretching-avoidance pairs of this object (:func:`~dirigid_jax.stretching_pairs`).
        params: :class:`~dirigid_jax.DirectionalRigidity` (paper defaults if None).
        obstacles: what the model sees (Eq. 9), a primitive, a union or a sequence.
        settings: :class:`~dirigid_jax.ConstraintSettings` (dt, dq_max, l_c, gamma_s, s_s).
        optimizer: :class:`~dirigid_jax.OptimizerSettings`.
        backend: projection backend, ``"jax"`` (in the same jit: the exact closed form while
            no stretching cone is active, Dykstra's sweeps otherwise; Clarabel fallback),
            ``"dykstra"`` (the same without the fallback: no host callback, so JAX's persistent
            compilation cache can keep the compiled call) or ``"clarabel"`` (Clarabel through
            a host callback).
        gripper_obstacles: what the grippers keep ``l_c`` from (Eq. 10); ``obstacles`` if None.
    """

    def __init__(
        self,
        obj: DeformableObject,
        pairs: StretchingPairs,
        params: DirectionalRigidity | None = None,
        obstacles: Any = None,
        settings: ConstraintSettings | None = None,
        optimizer: OptimizerSettings | None = None,
        backend: Backend | str = Backend.JAX,
        gripper_obstacles: Any = None,
    ) -> None:
        if not isinstance(obj, DeformableObject):
            raise ValueError(f"obj: expected a DeformableObject, got {type(obj).__name__}")
        check_pairs(pairs, np.asarray(obj.grasp))
        if params is not None and not isinstance(params, DirectionalRigidity):
            raise ValueError(f"params: expected DirectionalRigidity, got {type(params).__name__}")
        model_obs = tuple(as_primitives(obstacles))
        grip_obs = (
            model_obs if gripper_obstacles is None else tuple(as_primitives(gripper_obstacles))
        )
        self._spec = NewControllerSpec(
            obj=obj,
            pairs=pairs,
            params=params or DirectionalRigidity(),
            obstacles=model_obs,
            gripper_obstacles=grip_obs,
            settings=_settings("settings", settings, ConstraintSettings),
            optimizer=_settings("optimizer", optimizer, OptimizerSettings),
            backend=resolve(Backend, backend, "backend"),
            stretch_screen=stretch_screen(obj.rest_distances),
        )

    @property
    def spec(self) -> NewControllerSpec:
        return self._spec

    @property
    def obj(self) -> DeformableObject:
        return self._spec.obj

    @property
    def pairs(self) -> StretchingPairs:
        return self._spec.pairs

    @property
    def params(self) -> DirectionalRigidity:
        return self._spec.params

    @property
    def obstacles(self) -> tuple[Any, ...]:
        return self._spec.obstacles

    @property
    def settings(self) -> ConstraintSettings:
        return self._spec.settings

    @property
    def optimizer(self) -> OptimizerSettings:
        return self._spec.optimizer

    @property
    def backend(self) -> Backend:
        return self._spec.backend

    def replace(self, **changes: Any) -> NewController:
        """A copy with some constructor arguments changed (e.g. ``obstacles=...``)."""
        s = self._spec
        args: dict[str, Any] = {
            "obj": s.obj,
            "pairs": s.pairs,
            "params": s.params,
            "obstacles": s.obstacles,
            "settings": s.settings,
            "optimizer": s.optimizer,
            "backend": s.backend,
            "gripper_obstacles": s.gripper_obstacles,
        }
        unknown = set(changes) - set(args)
        if unknown:
            raise ValueError(f"replace: unknown argument(s) {sorted(unknown)}")
        shared = s.gripper_obstacles is s.obstacles
        if "obstacles" in changes and "gripper_obstacles" not in changes and shared:
            args["gripper_obstacles"] = None
        args.update(changes)
        return NewController(**args)

    def constraints(self, state: ObjectState) -> ConstraintSet:
        """The feasible set C the controller would use in ``state``."""
        check_state(self.obj, state)
        s = self._spec
        return build_constraints(
            s.settings,
            state.points,
            state.gripper_pos,
            s.obj.rest_distances,
            s.pairs,
            s.gripper_obstacles,
        )

    def objective(self, state: ObjectState, desired_velocity: Any, weights: Any, twist: Any) -> Any:
        """e(twist) of Eq. 1 in ``state`` (see :func:`controller_objective`)."""
        check_state(self.obj, state)
        pd, w = _motion(self.obj, desired_velocity, weights)
        t = _as_twist("twist", twist, self.obj.grasp.shape[0])
        return controller_objective(self._spec, state, jnp.asarray(pd), jnp.asarray(w), t)

    def __call__(
        self, state: ObjectState, desired_velocity: Any, weights: Any = None, warm_start: Any = None
    ) -> tuple[Array, ControlInfo]:
        """Command (G, 6) and :class:`~dirigid_jax.results.ControlInfo` for one control step.

        Args:
            state: current points and gripper poses of this object.
            desired_velocity: (P, 3) desired point velocities (m/s).
            weights: (P,) non-negative weights (ones if None).
            warm_start: (G, 6) or (6G,) starting twist (e.g. the previous command).
        """
        check_state(self.obj, state)
        pd, w = _motion(self.obj, desired_velocity, weights, ones=False)
        x0 = None
        if warm_start is not None:
            x0 = _as_twist("warm_start", warm_start, self.obj.grasp.shape[0])
        if _split_applies(self._spec, state, pd, w, x0):
            stretched = _screen_jit(self._spec, state)
            return call_with_cpu_options(
                _new_control_cpu, _new_control_default, self._spec, state, pd, w, x0, stretched
            )
        if _sequential_applies(state, pd, w, x0):
            return call_with_cpu_options(
                _new_control_sequential, new_control, self._spec, state, pd, w, x0
            )
        return new_control(self._spec, state, pd, w, x0)


# ----------------------------------------------------------------------------------------------
# Benchmark: Berenson 2013, as the authors' code ran it
# ----------------------------------------------------------------------------------------------


@pytree_dataclass
class BenchmarkSettings:
    """Settings of the Berenson 2013 benchmark controller (static), in real units.

    Attributes:
        dt: control step (s). dq_max: largest gripper motion per step (m).
        gamma_s: an edge longer than ``gamma_s * rest`` gets a stretching correction.
        damping: lambda of the damped least squares, > 0.
        beta_c: obstacle severity decay (1/m), ``severity = min(1, exp(-beta_c (l - offset)))``.
        avoid_offset: severity is 1 below this gripper-obstacle distance (m).
        correction_gain: the authors' 0.5 in ``0.5 (dist - rest)(p_j - p_i)``.
        world_scale: the authors' world scale (20); the correction is evaluated in that world.
        stretch_weight: the authors' weight factor, ``weight = 2000 (dist - rest)`` in their
            world, i.e. ``2000 (dist - rest)`` in metres here relative to task weights in metres.
        rotation_weight: metres per radian in the per-gripper clamp norm
            ``sqrt(|v|^2 + (rotation_weight |omega|)^2) <= dq_max / dt``; the authors' weight 1/20
            in their x20 world is 1/400 m/rad in real units.
    """

    dt: float = static_field(default=0.01)
    dq_max: float = static_field(default=0.002)
    gamma_s: float = static_field(default=1.10)
    damping: float = static_field(default=1e-4)
    beta_c: float = static_field(default=200.0)
    avoid_offset: float = static_field(default=0.005)
    correction_gain: float = static_field(default=0.5)
    world_scale: float = static_field(default=AUTHORS_WORLD_SCALE)
    stretch_weight: float = static_field(default=2000.0)
    rotation_weight: float = static_field(default=1.0 / AUTHORS_WORLD_SCALE**2)

    def __post_init__(self) -> None:
        for name, minimum, strict in (
            ("dt", 0.0, True),
            ("dq_max", 0.0, True),
            ("gamma_s", 1.0, False),
            ("damping", 0.0, True),
            ("beta_c", 0.0, False),
            ("avoid_offset", 0.0, False),
            ("correction_gain", 0.0, False),
            ("world_scale", 0.0, True),
            ("stretch_weight", 0.0, False),
            ("rotation_weight", 0.0, False),
        ):
            v = _checks.setting(name, getattr(self, name), minimum, strict=strict)
            object.__setattr__(self, name, v)


@pytree_dataclass
class BenchmarkSpec:
    """Data of the benchmark controller: object, parameters, mesh edges, gripper obstacles."""

    obj: DeformableObject
    params: DiminishingRigidity
    edges: Int[Array, "E 2"]
    rest_lengths: Float[Array, " E"]
    obstacles: tuple[Any, ...]
    settings: BenchmarkSettings = static_field(default=BenchmarkSettings())


def stretching_correction(
    points: Float[Array, "P 3"],
    edges: Int[Array, "E 2"],
    rest_lengths: Float[Array, " E"],
    settings: BenchmarkSettings,
) -> tuple[Float[Array, "P 3"], Float[Array, " P"], Int[Array, ""]]:
    """The authors' per-edge stretching correction, as a velocity (m/s), with its weights.

    For every edge (i, j) with ``dist > gamma_s * rest`` and ``delta = dist - rest``, the
    authors move the ends toward each other by ``0.5 delta' (p'_j - p'_i)`` per step in their
    x20 world (primes: lengths scaled by s = 20; the direction is *not* normalised). In real
    metres that displacement is ``0.5 s delta (p_j - p_i)`` per step, so the velocity is
    ``0.5 s delta (p_j - p_i) / dt``. Each point's weight is the largest ``2000 delta`` over its
    stretched edges (the authors' ``2000 delta'`` divided by s, as are the task weights).

    Returns the correction velocity (P, 3), the weights (P,) and the number of stretched edges.
    """
    s = settings
    pi = points[edges[:, 0]]
    pj = points[edges[:, 1]]
    diff = pj - pi
    dist = safe_norm(diff)
    over = dist > s.gamma_s * rest_lengths
    delta = jnp.where(over, dist - rest_lengths, 0.0)
    step = (s.correction_gain * s.world_scale * delta)[:, None] * diff  # metres per step
    corr = jnp.zeros_like(points).at[edges[:, 0]].add(step).at[edges[:, 1]].add(-step) / s.dt
    w_edge = s.stretch_weight * delta
    num_p = points.shape[0]
    w = jnp.zeros(num_p, points.dtype).at[edges[:, 0]].max(w_edge).at[edges[:, 1]].max(w_edge)
    return corr, w, jnp.sum(over).astype(jnp.int32)


def benchmark_desired_motion(
    task: Float[Array, "P 3"],
    task_weights: Float[Array, " P"],
    correction: Float[Array, "P 3"],
    correction_weights: Float[Array, " P"],
) -> tuple[Float[Array, "P 3"], Float[Array, " P"]]:
    """The authors' combination: the stretching correction plus the part of the task motion
    perpendicular to it, per point; weights summed and normalised by their maximum."""
    s_hat = safe_normalize(correction)
    perp = task - jnp.sum(task * s_hat, axis=1, keepdims=True) * s_hat
    w = task_weights + correction_weights
    top = jnp.max(w)
    return correction + perp, jnp.where(top > 0, w / jnp.where(top > 0, top, 1.0), w)


def clamp_weighted(
    q: Float[Array, "G 6"], vmax: Any, rotation_weight: float
) -> tuple[Float[Array, "G 6"], Any]:
    """Scale each gripper's twist so ``sqrt(|v|^2 + (w |omega|)^2) <= vmax`` (the authors'
    weighted SE(3) clamp, ``ClampGripperPoseDeltas``); returns the twists and which were scaled."""
    w = jnp.concatenate([jnp.ones(3, q.dtype), jnp.full(3, rotation_weight, q.dtype)])
    n = safe_norm(q * w[None, :])
    over = n > vmax
    return jnp.where(over[:, None], q * (vmax / jnp.where(over, n, 1.0))[:, None], q), over


def _benchmark_control_core(
    spec: BenchmarkSpec,
    state: ObjectState,
    desired: Array,
    weights: Array | None = None,
) -> tuple[Array, BenchmarkInfo]:
    """:func:`benchmark_control`'s body."""
    dtype = state.points.dtype
    s = spec.settings
    params, obstacles, rest_lengths = cast_floats(
        (spec.params, spec.obstacles, spec.rest_lengths), dtype
    )
    desired, weights = cast_floats((desired, weights), dtype)
    if weights is None:  # made in the program, as in _new_control_core (the same bits)
        weights = jax.lax.optimization_barrier(jnp.ones(state.points.shape[0], dtype))
    num_g = state.gripper_pos.shape[0]
    corr, corr_w, n_over = stretching_correction(state.points, spec.edges, rest_lengths, s)
    pd, w = benchmark_desired_motion(desired, weights, corr, corr_w)
    jac = diminishing_jacobian_of(params, spec.obj, state)
    wv = jnp.repeat(w, 3)
    jtw = jac.T * wv[None, :]
    lhs = jtw @ jac + s.damping * jnp.eye(6 * num_g, dtype=dtype)
    q = jnp.linalg.solve(lhs, jtw @ pd.reshape(-1)).reshape(num_g, 6)
    vmax = s.dq_max / s.dt
    q, clamped = clamp_weighted(q, vmax, s.rotation_weight)
    prims = as_primitives(obstacles)
    if prims:
        dist, normal = jax.vmap(lambda x: distance_and_normal(prims, x))(state.gripper_pos)
        severity = jnp.minimum(1.0, jnp.exp(-s.beta_c * (dist - s.avoid_offset)))
        # Null-space blend with the point Jacobian J_c = [I 0] of the gripper centre: the
        # avoidance motion sets v_g, the null space keeps omega_g.
        v_avoid = normal * vmax
        v = severity[:, None] * v_avoid + (1.0 - severity[:, None]) * q[:, :3]
        q = jnp.concatenate([v, q[:, 3:]], axis=1)
        q, clamped2 = clamp_weighted(q, vmax, s.rotation_weight)
        clamped = clamped | clamped2
    else:
        severity = jnp.zeros(num_g, dtype)
    ok = jnp.all(jnp.isfinite(q))
    info = BenchmarkInfo(
        stretched_edges=n_over,
        severity=severity,
        clamped=clamped,
        status=jnp.where(ok, Status.SOLVED, Status.SOLVER_ERROR).astype(jnp.int32),
    )
    return jnp.where(ok, q, jnp.zeros_like(q)), info


@jax.jit
def benchmark_control(
    spec: BenchmarkSpec,
    state: ObjectState,
    desired: Float[Array, "P 3"],
    weights: Float[Array, " P"] | None = None,
) -> tuple[Float[Array, "G 6"], BenchmarkInfo]:
    """Berenson 2013 (pure; vmap it). Returns the twist (G, 6) and the info. ``weights`` None
    means ones (made inside the program). Jitted, so one compiled program also when called
    outside ``jit``."""
    return _benchmark_control_core(spec, state, desired, weights)


# Small objects on the CPU, as the new controller (:data:`SEQUENTIAL_MAX_POINTS`): the same
# program scheduled one operation after another (rope 29: 0.67x the bare call, the same command).
_benchmark_control_sequential = jax.jit(
    _benchmark_control_core, compiler_options=CPU_SEQUENTIAL_OPTIONS
)


class BenchmarkController:
    """Berenson 2013 benchmark controller; a validating wrapper over :func:`benchmark_control`.

    Args:
        obj: the object. edges: (E, 2) rest-mesh edges (integer point indices).
        rest_positions: (P, 3) rest shape (edge rest lengths are measured on it).
        params: :class:`~dirigid_jax.DiminishingRigidity` (10 rope / 14 cloth).
        obstacles: what the grippers avoid (null-space blend).
        settings: :class:`BenchmarkSettings`.
    """

    def __init__(
        self,
        obj: DeformableObject,
        edges: Any,
        rest_positions: Any,
        params: DiminishingRigidity | None = None,
        obstacles: Any = None,
        settings: BenchmarkSettings | None = None,
    ) -> None:
        if not isinstance(obj, DeformableObject):
            raise ValueError(f"obj: expected a DeformableObject, got {type(obj).__name__}")
        num_p = obj.rest_distances.shape[0]
        e = np.asarray(edges)
        if e.ndim != 2 or e.shape[1] != 2 or e.shape[0] == 0 or e.dtype.kind not in "iu":
            raise ValueError(f"edges: expected an integer array of shape (E, 2), got {e.shape}")
        if e.min() < 0 or e.max() >= num_p:
            raise ValueError(f"edges: indices must lie in [0, {num_p}) for this object")
        x = np.asarray(
            _checks.array("rest_positions", rest_positions, (num_p, 3), convert=False), dtype=float
        )
        lengths = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
        if not np.all(lengths > 0):
            raise ValueError("edges: every edge must join two distinct rest positions")
        if params is not None and not isinstance(params, DiminishingRigidity):
            raise ValueError(f"params: expected DiminishingRigidity, got {type(params).__name__}")
        self._spec = BenchmarkSpec(
            obj=obj,
            params=params or DiminishingRigidity(),
            edges=jnp.asarray(e, dtype=jnp.int32),
            rest_lengths=jnp.asarray(lengths),
            obstacles=tuple(as_primitives(obstacles)),
            settings=_settings("settings", settings, BenchmarkSettings),
        )

    @property
    def spec(self) -> BenchmarkSpec:
        return self._spec

    @property
    def obj(self) -> DeformableObject:
        return self._spec.obj

    @property
    def settings(self) -> BenchmarkSettings:
        return self._spec.settings

    def __call__(
        self, state: ObjectState, desired_velocity: Any, weights: Any = None
    ) -> tuple[Array, BenchmarkInfo]:
        """Command (G, 6) and :class:`~dirigid_jax.results.BenchmarkInfo` for one step."""
        check_state(self.obj, state)
        pd, w = _motion(self.obj, desired_velocity, weights, ones=False)
        if _sequential_applies(state, pd, w):
            return call_with_cpu_options(
                _benchmark_control_sequential, benchmark_control, self._spec, state, pd, w
            )
        return benchmark_control(self._spec, state, pd, w)
