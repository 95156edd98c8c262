"""The two Jacobian models: diminishing rigidity (Berenson 2013) and directional rigidity (Eq. 6-8).

Static description and changing state are separate frozen pytrees:

* :class:`DeformableObject` - rest distances, grasp sets and the grasp geometry (c(i, g), rho,
  theta), computed once per object and grasp.
* :class:`ObjectState` - current points and gripper poses.
* :class:`DirectionalRigidity` / :class:`DiminishingRigidity` - model parameters (pytrees, so they
  can be differentiated and fitted).

``predict_velocities`` is the pure, unvalidated function for use inside jitted code;
:func:`predict` and :func:`batch_predict` are the validated, jitted public entry points. The
raw-array functions :func:`directional_rigidity_jacobian` and :func:`diminishing_rigidity_jacobian` build
the explicit (3P, 6G) Jacobians from raw arrays.

Conventions (``docs/conventions.md``): twist[g] = [v, omega], v in the world frame, omega in the gripper frame;
``J_r`` columns are ``R_g[:, n] x r`` with the rigid lever arm ``r = p_i - x_g``, so
``J_r @ omega = (R_g omega) x r``.
"""

from __future__ import annotations

import functools
from typing import Any, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from dirigid_jax import _checks
from dirigid_jax._math import cast_floats, safe_norm
from dirigid_jax._pytree import is_host_value, pytree_dataclass
from dirigid_jax.geometry import HELD_DISTANCE, GraspGeometry, grasp_geometry
from dirigid_jax.obstacles import (
    NearPoints,
    as_primitives,
    project_component_velocities,
    project_velocities,
)
from dirigid_jax.options import Layout, resolve

__all__ = [
    "DIRECTION_EPS",
    "DeformableObject",
    "DiminishingRigidity",
    "DirectionalRigidity",
    "Model",
    "ObjectState",
    "batch_predict",
    "check_state",
    "component_predict",
    "component_velocities",
    "diminishing_jacobian_of",
    "diminishing_rigidity_jacobian",
    "directional_rigidity_jacobian",
    "directional_terms",
    "point_velocities",
    "predict",
    "predict_velocities",
    "reach_bound",
]

# The direction cosine is taken as 1 when |d| or |v| is at most this (metres, m/s).
DIRECTION_EPS = 1e-6


@pytree_dataclass
class DeformableObject:
    """Static description of a grasped object: rest distances, grasp and grasp geometry.

    Build it with :meth:`create`, which validates its arguments and computes c(i, g), rho and
    theta once (conventions: ``docs/conventions.md``).
    """

    rest_distances: Float[Array, "P P"]
    grasp: Bool[Array, "G P"]
    geometry: GraspGeometry

    @staticmethod
    def create(rest_distances: Any, grasp: Any) -> DeformableObject:
        """Validate and describe an object.

        Args:
            rest_distances: (P, P) geodesic rest distances (m): symmetric, zero diagonal,
                positive between distinct points.
            grasp: (G, P) bool, the points each gripper holds (every gripper holds >= 1 point).
        """
        dims: dict[str, int] = {}
        rest = _checks.rest_distances("rest_distances", rest_distances, dims)
        g = _checks.grasp("grasp", grasp, dims)
        return DeformableObject(rest_distances=rest, grasp=g, geometry=grasp_geometry(rest, g))

    @property
    def num_points(self) -> int:
        return int(self.rest_distances.shape[0])

    @property
    def num_grippers(self) -> int:
        return int(self.grasp.shape[0])


@pytree_dataclass
class ObjectState:
    """Changing state: sensed points (P, 3), gripper positions (G, 3) and rotations (G, 3, 3).

    ``gripper_rot[g]`` has the gripper's axes as columns, in the world frame. Build it with
    :meth:`create` (validating) or directly from arrays inside jitted code.
    """

    points: Float[Array, "P 3"]
    gripper_pos: Float[Array, "G 3"]
    gripper_rot: Float[Array, "G 3 3"]

    @staticmethod
    def create(points: Any, gripper_pos: Any, gripper_rot: Any) -> ObjectState:
        """Validate shapes (always) and values (finite, proper rotations; when concrete)."""
        dims: dict[str, int] = {}
        p = _checks.array("points", points, ("P", 3), dims, convert=False)
        x = _checks.array("gripper_pos", gripper_pos, ("G", 3), dims, convert=False)
        r = _checks.array("gripper_rot", gripper_rot, ("G", 3, 3), dims, convert=False)
        _checks.rotations("gripper_rot", r)
        p, x, r = _checks.as_jax(p, x, r)
        return ObjectState(points=p, gripper_pos=x, gripper_rot=r)


def _param(name: str, x: Any) -> Any:
    # Host values become arrays; concrete JAX arrays are checked too (negative or NaN rejected);
    # tracers (fitting under grad) pass unchecked.
    return _checks.scalar(name, x, minimum=0.0, convert=is_host_value(x))


@pytree_dataclass
class DirectionalRigidity:
    """Parameters of the directional-rigidity model (Eq. 8), all >= 0.

    Defaults are the paper's controller experiments: k_g = 4 (motion reducing tension),
    k_D = 10 (slackness), k_r = 20 1/m (rotation). The model-accuracy runs used k_r = 10.
    A pytree: parameters can be traced, differentiated and fitted.
    """

    k_g: Float[Array, ""] = 4.0  # type: ignore[assignment]
    k_D: Float[Array, ""] = 10.0  # type: ignore[assignment]
    k_r: Float[Array, ""] = 20.0  # type: ignore[assignment]

    def __post_init__(self) -> None:
        for f in ("k_g", "k_D", "k_r"):
            object.__setattr__(self, f, _param(f, getattr(self, f)))


@pytree_dataclass
class DiminishingRigidity:
    """Parameters of the diminishing-rigidity benchmark (Berenson 2013), all >= 0 (1/m).

    The authors' defaults: 10 for rope, 14 for cloth (k_trans = k_rot).
    """

    k_trans: Float[Array, ""] = 10.0  # type: ignore[assignment]
    k_rot: Float[Array, ""] = 10.0  # type: ignore[assignment]

    def __post_init__(self) -> None:
        for f in ("k_trans", "k_rot"):
            object.__setattr__(self, f, _param(f, getattr(self, f)))


Model: TypeAlias = DirectionalRigidity | DiminishingRigidity


# ----------------------------------------------------------------------------------------------
# Pure model terms
# ----------------------------------------------------------------------------------------------


def _weights(
    params: DirectionalRigidity, rho: Array, nd: Array, nv: Array, dv: Array
) -> tuple[Array, Array, Array]:
    """alpha, beta, w_r (elementwise, any shape) from rho, |d|, |v| and d . v (Eq. 8; docs/models.md)."""
    valid = (nd > DIRECTION_EPS) & (nv > DIRECTION_EPS)
    cos = jnp.where(valid, dv / jnp.where(valid, nd * nv, 1.0), 1.0)
    alpha = jnp.exp(params.k_g * rho * (cos - 1.0))
    held = rho < HELD_DISTANCE
    tau = jnp.minimum(nd / jnp.where(held, 1.0, rho), 1.0)
    tiny = jnp.finfo(tau.dtype).tiny
    # tau ** k_D written so that it and its derivatives in tau and k_D stay finite at tau = 0.
    beta = jnp.where(held, 1.0, jnp.exp(params.k_D * jnp.log(jnp.maximum(tau, tiny))))
    w_r = jnp.exp(-params.k_r * rho)
    return alpha, beta, w_r


def directional_terms(
    params: DirectionalRigidity,
    geometry: GraspGeometry,
    points: Float[Array, "P 3"],
    twist: Float[Array, "G 6"],
) -> tuple[Float[Array, "P G"], Float[Array, "P G"], Float[Array, "P G"]]:
    """alpha (Eq. 8, motion reducing tension), beta (slackness), w_r (rotation) per point/gripper."""
    d = points[geometry.closest] - points[:, None, :]  # (P, G, 3): p_c(i,g) - p_i
    v = twist[:, :3]
    dv = jnp.einsum("pgk,gk->pg", d, v)
    return _weights(params, geometry.rho, safe_norm(d), safe_norm(v)[None, :], dv)


def component_velocities(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    points_t: Float[Array, "3 P"],
) -> Float[Array, "3 P"]:
    """The model's point velocities, component-major: ``(3, P)``, the transpose of
    :func:`point_velocities` (pure, no validation, no dtype casts: the caller's job).

    The same formulas (Eq. 5-8 and the benchmark's) on (G, P) and (3, G, P) arrays, so that
    the point axis is innermost and contiguous: XLA's CPU code then runs every term as one
    vector loop over the points, where the (P, G, 3) layout's innermost axis of 3 (or 2) does
    not vectorise. For the 1 500-point cloth on the CPU, one evaluation of the controller's
    objective took 0.48x the time of that layout and its value and gradient 0.53x (no obstacles;
    with a table plane, whose Eq. 9 this does not change, 0.47x and 0.69x).
    ``points_t`` is ``state.points.T``, passed so that a caller evaluating many twists at one
    state transposes once.
    """
    geo = obj.geometry
    v = twist[:, :3]
    v_t = v.T[:, :, None]  # (3, G, 1)
    omega = jnp.einsum("gij,gj->ig", state.gripper_rot, twist[:, 3:])[:, :, None]  # (3, G, 1)
    r = points_t[:, None, :] - state.gripper_pos.T[:, :, None]  # (3, G, P): p_i - x_g
    rot = jnp.stack(
        [
            omega[1] * r[2] - omega[2] * r[1],
            omega[2] * r[0] - omega[0] * r[2],
            omega[0] * r[1] - omega[1] * r[0],
        ]
    )  # (R_g omega_g) x (p_i - x_g)
    rho = geo.rho.T  # (G, P)
    if isinstance(params, DirectionalRigidity):
        d = points_t[:, geo.closest.T] - points_t[:, None, :]  # (3, G, P): p_c(i,g) - p_i
        dv = jnp.sum(d * v_t, axis=0)
        alpha, beta, w_r = _weights(params, rho, safe_norm(d, axis=0), safe_norm(v)[:, None], dv)
        theta = geo.theta.T
        return jnp.sum((theta * alpha * beta)[None] * v_t + (theta * w_r)[None] * rot, axis=1)
    wt = jnp.exp(-params.k_trans * rho)
    wr = jnp.exp(-params.k_rot * rho)
    return jnp.sum(wt[None] * v_t + wr[None] * rot, axis=1)


def _fused_velocities(
    params: Model, obj: DeformableObject, state: ObjectState, twist: Array
) -> Array:
    """All grippers at once (:func:`component_velocities`, transposed): lowest latency for one
    twist."""
    return component_velocities(params, obj, state, twist, state.points.T).T


def _per_gripper_velocities(
    params: Model, obj: DeformableObject, state: ObjectState, twist: Array
) -> Array:
    """Gripper by gripper on (P,) arrays: under a ``vmap`` over candidate twists the point axis
    stays innermost, 3-10x faster batches on the CPU than the (P, G, 3) layout (measured)."""
    geo = obj.geometry
    p = state.points
    out = jnp.zeros_like(p)
    for g in range(twist.shape[0]):
        v = twist[g, :3]
        rho = geo.rho[:, g]
        omega_world = state.gripper_rot[g] @ twist[g, 3:]
        rot = jnp.cross(omega_world[None, :], p - state.gripper_pos[g][None, :])
        if isinstance(params, DirectionalRigidity):
            d = p[geo.closest[:, g]] - p
            alpha, beta, w_r = _weights(params, rho, safe_norm(d), safe_norm(v), d @ v)
            theta = geo.theta[:, g]
            out = out + (theta * alpha * beta)[:, None] * v[None, :] + (theta * w_r)[:, None] * rot
        else:
            wt = jnp.exp(-params.k_trans * rho)
            wr = jnp.exp(-params.k_rot * rho)
            out = out + wt[:, None] * v[None, :] + wr[:, None] * rot
    return out


def _working(params: Model, obj: DeformableObject, state: ObjectState, twist: Array, extra: Any):
    """Cast everything floating to the dtype of the points (the library's dtype policy)."""
    dtype = jnp.asarray(state.points).dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.asarray(0.0).dtype
    return cast_floats((params, obj.geometry, state, jnp.asarray(twist), extra), dtype)


def point_velocities(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    layout: Layout | str = Layout.FUSED,
) -> Float[Array, "P 3"]:
    """Model point velocities J(q, qdot, P) qdot without obstacles (pure, no validation).

    ``layout`` only changes how the same formulas are laid out for XLA: ``"fused"`` (one twist,
    lowest latency) or ``"per_gripper"`` (the layout :func:`batch_predict` maps over candidates).
    Computes in the dtype of ``state.points``.
    """
    _check_model(params)
    lay = resolve(Layout, layout, "layout")
    params, geometry, state, twist, _ = _working(params, obj, state, twist, None)
    obj = DeformableObject(rest_distances=obj.rest_distances, grasp=obj.grasp, geometry=geometry)
    if lay is Layout.FUSED:
        return _fused_velocities(params, obj, state, twist)
    return _per_gripper_velocities(params, obj, state, twist)


def predict_velocities(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    obstacles: Any = None,
    dt: Any = 0.01,
    layout: Layout | str = Layout.FUSED,
) -> Float[Array, "P 3"]:
    """phi(q, qdot, P, O) of Eq. 5: model velocities, then the Eq. 9 obstacle projection.

    The pure core of :func:`predict` (no validation; compose it freely with ``jit``, ``vmap``
    and ``grad``). ``dt`` (s) is the step over which Eq. 9 looks for obstacle entries.
    """
    pdot = point_velocities(params, obj, state, twist, layout)
    prims = as_primitives(obstacles)
    if prims:
        prims, step = cast_floats((prims, dt), pdot.dtype)
        pdot = project_velocities(state.points.astype(pdot.dtype), pdot, prims, step)
    return pdot


def component_predict(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    obstacles: Any,
    dt: Any,
    points_t: Float[Array, "3 P"],
    point_terms: tuple[Any, ...] | None = None,
    may_touch: Bool[Array, ""] | None = None,
    near: NearPoints | None = None,
) -> Float[Array, "3 P"]:
    """:func:`predict_velocities` component-major: ``(3, P)``, its transpose (pure, no
    validation). ``points_t`` is ``state.points.T`` and ``point_terms`` (optional) the points'
    :func:`~dirigid_jax.obstacles.component_point_terms` for ``obstacles``: a caller that
    evaluates many twists at one state (the controllers' line searches) makes them once,
    outside its loop. ``may_touch`` (optional, a boolean array): False is the caller's promise
    that Eq. 9 changes no velocity for this twist (no point can reach an obstacle within
    ``dt``; see :func:`reach_bound`), and the projection is skipped at run time. ``near``
    (optional, :func:`~dirigid_jax.obstacles.near_points` under the same promise for each
    point): the projection runs only on the points that may reach an obstacle (``may_touch``
    is then not needed)."""
    _check_model(params)
    params, geometry, state, twist, _ = _working(params, obj, state, twist, None)
    obj = DeformableObject(rest_distances=obj.rest_distances, grasp=obj.grasp, geometry=geometry)
    dtype = state.points.dtype
    points_t = points_t.astype(dtype)
    pdot_t = component_velocities(params, obj, state, twist, points_t)
    prims = as_primitives(obstacles)
    if prims:
        prims, step = cast_floats((prims, dt), dtype)

        def project(v: Array) -> Array:
            return project_component_velocities(points_t, v, prims, step, point_terms)

        if near is not None:
            near = cast_floats(near, dtype)
            pdot_t = project_component_velocities(points_t, pdot_t, prims, step, point_terms, near)
        elif may_touch is None:
            pdot_t = project(pdot_t)
        else:
            pdot_t = jax.lax.cond(may_touch, project, lambda v: v, pdot_t)
    return pdot_t


def reach_bound(
    params: Model, obj: DeformableObject, state: ObjectState, speed: Any
) -> Float[Array, " P"]:
    """An upper bound of every point's model speed |pdot_i| (m/s) over all twists whose every
    gripper 6-vector has norm at most ``speed`` (pure).

    Each gripper adds ``theta (alpha beta v + w_r omega x r)`` (the new model) or
    ``w_t v + w_r omega x r`` (the benchmark), with alpha, beta and the decays in [0, 1], so
    ``|pdot_i| <= speed * sum_g c_ig (1 + |p_i - x_g|)`` with ``c = theta`` or 1: a point
    farther than ``dt`` times this from every obstacle cannot enter one in a step, and Eq. 9
    leaves it unchanged."""
    dtype = state.points.dtype
    lever = safe_norm(state.points[:, None, :] - state.gripper_pos[None, :, :]).astype(dtype)
    c = obj.geometry.theta.astype(dtype) if isinstance(params, DirectionalRigidity) else 1.0
    return jnp.asarray(speed, dtype) * jnp.sum(c * (1.0 + lever), axis=1)


def _checked(fn: Any, host_flag: bool) -> Any:
    """For JAX-array twists off the host (a GPU's): the finiteness check rides along in the same
    compiled call (no extra dispatch, one scalar back). NumPy twists, and JAX twists on the CPU,
    are checked with NumPy after the call is dispatched (see :func:`_run_checked`).

    With ``host_flag`` the program writes the flag into host memory itself
    (``jax.memory.Space.Host``), so reading it waits for the program and for no separate
    device-to-host transfer afterwards (``benchmarks/predict_overhead.py``: ``flag_host``
    against ``flag_read``)."""

    def run(params, obj, state, twist, obstacles, dt):  # type: ignore[no-untyped-def]
        ok = jnp.all(jnp.isfinite(twist))
        if host_flag:
            ok = jax.device_put(ok, jax.memory.Space.Host)
        return fn(params, obj, state, twist, obstacles, dt), ok

    return jax.jit(run)


@functools.cache
def _host_flag_works(platform: str) -> bool:
    """Whether a compiled program on ``platform`` can write its flag into host memory: one tiny
    program compiled and run on the first validated call there (memory spaces are a newer XLA
    feature; where it fails, the flag comes back by an ordinary read)."""
    try:
        device = jax.devices(platform)[0]
        probe = jax.jit(lambda x: jax.device_put(jnp.all(x > 0), jax.memory.Space.Host))
        return bool(np.asarray(probe(jax.device_put(np.ones(2, np.float32), device))))
    except Exception:  # any failure means: use the ordinary read
        return False


@functools.cache
def _host_default() -> bool:
    """Whether JAX's default backend here is the CPU (asked once, on the first validated call
    with a JAX twist; the backend cannot change within a process). Then a concrete twist is read
    by NumPy without asking where it lies: it lies in host memory unless the user has put it on
    another platform's device by hand, and there NumPy's read is a transfer, still correct. It
    saves the placement query (:func:`_placement`), several microseconds of a rope's call in
    situ (``benchmarks/predict_overhead.py``)."""
    return jax.default_backend() == "cpu"


def _placement(x: Any) -> tuple[str, bool]:
    """The platform of a JAX array (the default backend's for an array over several devices)
    and whether the array lies whole on one CPU device, i.e. in host memory."""
    devices = x.sharding.device_set if isinstance(x, jax.Array) else ()
    if len(devices) != 1:
        return jax.default_backend(), False
    platform: str = next(iter(devices)).platform  # type: ignore[attr-defined]
    return platform, platform == "cpu"


def _batched(params, obj, state, twists, obstacles, dt):  # type: ignore[no-untyped-def]
    def one(t: Array) -> Array:
        return predict_velocities(params, obj, state, t, obstacles, dt, Layout.PER_GRIPPER)

    return jax.vmap(one)(twists)


_predict_jit = jax.jit(predict_velocities, static_argnames=("layout",))
_predict_checked_jit = {flag: _checked(predict_velocities, flag) for flag in (True, False)}
_batch_predict_jit = jax.jit(_batched)
_batch_predict_checked_jit = {flag: _checked(_batched, flag) for flag in (True, False)}


def _run_checked(
    name: str,
    plain: Any,
    checked: Any,
    t: Any,
    params: Any,
    obj: Any,
    state: Any,
    obstacles: Any,
    dt: Any,
) -> Any:
    """Call the jitted core, raising ``ValueError`` for a non-finite concrete twist.

    NumPy twists, and JAX twists in host memory (every twist where JAX's default backend is the
    CPU, :func:`_host_default`; elsewhere one that lies whole on a CPU device) are checked on the
    host: NumPy reads a CPU array in place, which costs less than a second output of the
    compiled call and its read-back (``benchmarks/predict_overhead.py``: ``validated`` against
    ``flag_host``). The call is dispatched first and the twist checked after it: where JAX's CPU
    client runs the program asynchronously (larger objects: cloth 30 x 50, the dispatch returns
    after 30 of the call's 110 us) the check overlaps it; small programs run on the calling
    thread before the dispatch returns (rope 39: after 39 of 42 us), so there it follows the
    call. A non-finite twist raises before anything is returned, and its
    result is dropped. A concrete JAX twist elsewhere (a GPU) is checked on the host copy JAX
    keeps on an array once it has been read, where there is one; otherwise inside the same
    compiled call, its flag read back. (Reading an unread twist back before the call instead
    cost 1.21x the bare call on one H100 and 4.3x on another, stop 42, the flag 1.44x and
    1.45x.) Inside an outer ``jit``/``vmap`` the check steps aside. The arguments are
    named, not packed (``*args``): on a rope's call of ~25 us every step of this path shows.
    """
    if isinstance(t, np.ndarray):
        out = plain(params, obj, state, t, obstacles, dt)
        if not _checks.all_finite(t):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return out
    if isinstance(t, jax.core.Tracer):
        return plain(params, obj, state, t, obstacles, dt)
    on_host = _host_default()
    if not on_host:
        platform, on_host = _placement(t)
    if on_host:
        # In host memory NumPy reads the array in place (~2-4 us for a twist), cheaper than a
        # second output of the compiled call and its read-back.
        out = plain(params, obj, state, t, obstacles, dt)
        if not _checks.all_finite(np.asarray(t)):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return out
    cached = getattr(t, "_npy_value", None)  # the host copy JAX keeps after a first read
    if isinstance(cached, np.ndarray):
        # Off the host, a twist read before (by the caller) is checked on its host copy, at no
        # transfer: on one H100 (stop 42, benchmarks/predict_overhead.py, a new twist every
        # call) 1.21-1.29x the bare call, against 1.76-1.87x through the flag.
        if not _checks.all_finite(cached):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return plain(params, obj, state, t, obstacles, dt)
    host_flag = _host_flag_works(platform)
    out, ok = checked[host_flag](params, obj, state, t, obstacles, dt)
    if isinstance(ok, jax.core.Tracer):
        return out
    # Where the platform allows, the flag already lies in host memory (see _checked) and this
    # waits for the program only; elsewhere its transfer is started at once, then waited for.
    if not host_flag:
        ok.copy_to_host_async()
    if not np.asarray(ok):
        raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return out


def _twist(name: str, twist: Any, num_grippers: int, batch: bool = False) -> Any:
    """Shape check (always) and reshape (6G,) -> (G, 6); values are checked by the caller."""
    lead = 1 if batch else 0
    if isinstance(twist, (np.ndarray, jax.Array)) and twist.dtype.kind == "f":
        # The common case, a float array of the right shape (NumPy, JAX or traced), checked
        # without building the messages below: on a rope's call of ~25 us the slow path cost
        # a NumPy twist ~11 us in situ (``benchmarks/predict_overhead.py``).
        shape = twist.shape
        if (
            shape == (num_grippers, 6)
            if not batch
            else (len(shape) == 3 and shape[0] > 0 and shape[1:] == (num_grippers, 6))
        ):
            return twist
    if twist is None or isinstance(twist, (str, bytes)):
        raise ValueError(f"{name}: expected an array of twists, got {twist!r}")
    t = twist if hasattr(twist, "shape") and hasattr(twist, "dtype") else np.asarray(twist)
    want = f"{'(N, ' if batch else '('}G, 6) with G = {num_grippers}"
    if np.dtype(t.dtype).kind not in "fiu":
        raise ValueError(f"{name}: expected a real array of shape {want}, got dtype {t.dtype}")
    if tuple(t.shape[lead:]) == (6 * num_grippers,) and len(t.shape) == lead + 1:
        t = t.reshape((*t.shape[:lead], num_grippers, 6))
    if len(t.shape) != lead + 2 or tuple(t.shape[lead:]) != (num_grippers, 6):
        raise ValueError(
            f"{name}: expected shape {want} (or {'(N, ' if batch else '('}6G,)), "
            f"got {tuple(t.shape)}"
        )
    if batch and t.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one candidate, got shape {tuple(t.shape)}")
    if isinstance(t, np.ndarray) and t.dtype.kind != "f":
        t = t.astype(float)
    return t


def _dt(dt: Any) -> Any:
    if isinstance(dt, float) and dt > 0 and dt != float("inf"):
        return dt  # the common case, without a NumPy round trip
    return _checks.scalar("dt", dt, minimum=0.0, strict=True, convert=False)


def _check_model(params: Any) -> None:
    if not isinstance(params, (DirectionalRigidity, DiminishingRigidity)):
        raise ValueError(
            "params: expected DirectionalRigidity or DiminishingRigidity, got "
            f"{type(params).__name__}"
        )


def check_state(obj: Any, state: Any) -> None:
    """Cross-check a state against an object: (P, 3) points and G gripper poses (shapes only;
    values were validated by :meth:`ObjectState.create`)."""
    if not isinstance(obj, DeformableObject):
        raise ValueError(f"obj: expected a DeformableObject, got {type(obj).__name__}")
    if not isinstance(state, ObjectState):
        raise ValueError(f"state: expected an ObjectState, got {type(state).__name__}")
    num_p, num_g = obj.rest_distances.shape[0], obj.grasp.shape[0]
    if state.points.shape != (num_p, 3):
        raise ValueError(
            f"state.points: expected shape ({num_p}, 3) for this object of {num_p} points, "
            f"got {tuple(state.points.shape)}"
        )
    if state.gripper_pos.shape != (num_g, 3):
        raise ValueError(
            f"state.gripper_pos: expected shape ({num_g}, 3) for this object's {num_g} grippers, "
            f"got {tuple(state.gripper_pos.shape)}"
        )
    if state.gripper_rot.shape != (num_g, 3, 3):
        raise ValueError(
            f"state.gripper_rot: expected shape ({num_g}, 3, 3) for this object's {num_g} "
            f"grippers, got {tuple(state.gripper_rot.shape)}"
        )


def _plain_host_call(
    params: Any, obj: Any, state: Any, twist: Any, obstacles: Any, dt: Any
) -> bool:
    """Whether :func:`predict`'s arguments are the common case that every check of the general
    path would pass unchanged: a model, an object and a state of matching shapes, a concrete
    float twist of shape (G, 6) in host memory (a NumPy array, or a JAX array where JAX's
    default backend is the CPU, :func:`_host_default`), no obstacles and a positive finite
    Python float ``dt``. Then only
    the twist's values remain to be checked (after the call is dispatched, as
    :func:`_run_checked` does). One function of plain comparisons instead of five checks: on a
    rope's call of ~25 us, run right after the compiled program has had the caches, the general
    path's calls cost ~6 us more (``benchmarks/predict_overhead.py``)."""
    if not (
        obstacles is None
        and type(dt) is float
        and 0.0 < dt < _INF
        and isinstance(params, (DirectionalRigidity, DiminishingRigidity))
        and type(obj) is DeformableObject
        and type(state) is ObjectState
        and (
            type(twist) is np.ndarray
            or (isinstance(twist, jax.Array) and not isinstance(twist, jax.core.Tracer))
        )
        and twist.dtype.kind == "f"
    ):
        return False
    num_p, num_g = obj.rest_distances.shape[0], obj.grasp.shape[0]
    return (
        twist.shape == (num_g, 6)
        and state.points.shape == (num_p, 3)
        and state.gripper_pos.shape == (num_g, 3)
        and state.gripper_rot.shape == (num_g, 3, 3)
        and (type(twist) is np.ndarray or _host_default())
    )


_INF = float("inf")


def predict(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Any,
    obstacles: Any = None,
    dt: float = 0.01,
) -> Float[Array, "P 3"]:
    """Predicted point velocities (P, 3), m/s, for one gripper motion (Eq. 5 with Eq. 9).

    Args:
        params: :class:`DirectionalRigidity` (the new model) or :class:`DiminishingRigidity`.
        obj: the object (:meth:`DeformableObject.create`).
        state: current points and gripper poses (:meth:`ObjectState.create`).
        twist: (G, 6) or (6G,): per gripper ``[v (m/s, world frame), omega (rad/s, gripper
            frame)]``.
        obstacles: None, a primitive, a :class:`~dirigid_jax.obstacles.Union` or a sequence of
            them: the surfaces the points' centres may not cross (Eq. 9).
        dt: step (s) over which the obstacle projection looks ahead.

    Returns:
        (P, 3) in the dtype of ``state.points``. Works unchanged under ``jax.jit``,
        ``jax.vmap`` (over any array argument) and ``jax.grad``; value checks (NaN, inf) run
        when the twist is concrete and step aside when it is traced.
    """
    if _plain_host_call(params, obj, state, twist, obstacles, dt):
        out = _predict_jit(params, obj, state, twist, None, dt)
        if not _checks.all_finite(np.asarray(twist)):
            raise ValueError("twist: expected finite values, found NaN or inf")
        return out
    _check_model(params)
    check_state(obj, state)
    t = _twist("twist", twist, obj.grasp.shape[0])
    as_primitives(obstacles)
    return _run_checked(
        "twist", _predict_jit, _predict_checked_jit, t, params, obj, state, obstacles, _dt(dt)
    )


def batch_predict(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twists: Any,
    obstacles: Any = None,
    dt: float = 0.01,
) -> Float[Array, "N P 3"]:
    """Predicted point velocities (N, P, 3) for N candidate twists (N, G, 6), one jitted vmap.

    Same arguments and conventions as :func:`predict`; ``twists`` may also be (N, 6G). For
    scores without the (N, P, 3) array, see :mod:`dirigid_jax.scoring`.
    """
    _check_model(params)
    check_state(obj, state)
    t = _twist("twists", twists, obj.grasp.shape[0], batch=True)
    as_primitives(obstacles)
    return _run_checked(
        "twists",
        _batch_predict_jit,
        _batch_predict_checked_jit,
        t,
        params,
        obj,
        state,
        obstacles,
        _dt(dt),
    )


# ----------------------------------------------------------------------------------------------
# Explicit Jacobians from raw arrays
# ----------------------------------------------------------------------------------------------


def _rotation_columns(state: ObjectState) -> Float[Array, "P G 3 3"]:
    """[R_g[:,0] x r, R_g[:,1] x r, R_g[:,2] x r] as a (3, 3) block per point and gripper."""
    r = state.points[:, None, :] - state.gripper_pos[None, :, :]  # (P, G, 3)
    cols = jnp.swapaxes(state.gripper_rot, -1, -2)  # (G, n, 3): row n = column n of R
    cr = jnp.cross(cols[None, :, :, :], r[:, :, None, :])  # (P, G, n, 3)
    return jnp.swapaxes(cr, -1, -2)  # (P, G, 3, n)


def _assemble(trans_w: Float[Array, "P G"], rot_blocks: Float[Array, "P G 3 3"]) -> Array:
    num_p, num_g = trans_w.shape
    eye = jnp.eye(3, dtype=rot_blocks.dtype)
    t_blocks = trans_w[..., None, None] * eye[None, None]
    blocks = jnp.concatenate([t_blocks, rot_blocks], axis=-1)  # (P, G, 3, 6)
    return jnp.transpose(blocks, (0, 2, 1, 3)).reshape(3 * num_p, 6 * num_g)


@jax.jit
def _directional_jacobian(
    points: Array,
    rest: Array,
    grasp: Array,
    pos: Array,
    rot: Array,
    twist: Array,
    k_g: Array,
    k_d: Array,
    k_r: Array,
) -> Array:
    rest, pos, rot, twist, k_g, k_d, k_r = cast_floats(
        (rest, pos, rot, twist, k_g, k_d, k_r), points.dtype
    )
    geo = grasp_geometry(rest, grasp)
    state = ObjectState(points=points, gripper_pos=pos, gripper_rot=rot)
    params = DirectionalRigidity(k_g=k_g, k_D=k_d, k_r=k_r)
    alpha, beta, w_r = directional_terms(params, geo, points, twist)
    theta = geo.theta
    return _assemble(
        theta * alpha * beta, (theta * w_r)[..., None, None] * _rotation_columns(state)
    )


def diminishing_jacobian_of(
    params: DiminishingRigidity, obj: DeformableObject, state: ObjectState
) -> Float[Array, "3P 6G"]:
    """The (3P, 6G) diminishing-rigidity Jacobian from the pytrees (pure, no validation)."""
    params, geometry, state, _, _ = _working(params, obj, state, jnp.zeros(()), None)
    obj = DeformableObject(rest_distances=obj.rest_distances, grasp=obj.grasp, geometry=geometry)
    wt = jnp.exp(-params.k_trans * obj.geometry.rho)
    wr = jnp.exp(-params.k_rot * obj.geometry.rho)
    return _assemble(wt, wr[..., None, None] * _rotation_columns(state))


@jax.jit
def _diminishing_jacobian(
    points: Array, rest: Array, grasp: Array, pos: Array, rot: Array, k_t: Array, k_rot: Array
) -> Array:
    rest, pos, rot, k_t, k_rot = cast_floats((rest, pos, rot, k_t, k_rot), points.dtype)
    obj = DeformableObject(rest_distances=rest, grasp=grasp, geometry=grasp_geometry(rest, grasp))
    state = ObjectState(points=points, gripper_pos=pos, gripper_rot=rot)
    return diminishing_jacobian_of(DiminishingRigidity(k_trans=k_t, k_rot=k_rot), obj, state)


def _raw_inputs(
    points: Any, rest_distances: Any, grasp: Any, gripper_pos: Any, gripper_rot: Any
) -> tuple[dict[str, int], Array, Array, Array, Array, Array]:
    dims: dict[str, int] = {}
    p = _checks.array("points", points, ("P", 3), dims)
    rest = _checks.rest_distances("rest_distances", rest_distances, dims)
    g = _checks.grasp("grasp", grasp, dims)
    x = _checks.array("gripper_pos", gripper_pos, ("G", 3), dims)
    r = _checks.array("gripper_rot", gripper_rot, ("G", 3, 3), dims)
    _checks.rotations("gripper_rot", r)
    return dims, p, rest, g, x, r


def directional_rigidity_jacobian(
    points: Any,
    rest_distances: Any,
    grasp: Any,
    gripper_pos: Any,
    gripper_rot: Any,
    twist: Any,
    k_g: Any = 4.0,
    k_D: Any = 10.0,
    k_r: Any = 20.0,
) -> Float[Array, "3P 6G"]:
    """J(q, qdot, P) of the directional-rigidity model (Eq. 6-8), shape (3P, 6G)."""
    dims, p, rest, g, x, r = _raw_inputs(points, rest_distances, grasp, gripper_pos, gripper_rot)
    t = _checks.array("twist", _twist("twist", twist, dims["G"]), ("G", 6), dims)
    return _directional_jacobian(
        p,
        rest,
        g,
        x,
        r,
        t,
        _checks.scalar("k_g", k_g),
        _checks.scalar("k_D", k_D),
        _checks.scalar("k_r", k_r),
    )


def diminishing_rigidity_jacobian(
    points: Any,
    rest_distances: Any,
    grasp: Any,
    gripper_pos: Any,
    gripper_rot: Any,
    k_trans: Any = 10.0,
    k_rot: Any = 10.0,
) -> Float[Array, "3P 6G"]:
    """J(q, P) of the diminishing-rigidity benchmark (Berenson 2013), shape (3P, 6G)."""
    _, p, rest, g, x, r = _raw_inputs(points, rest_distances, grasp, gripper_pos, gripper_rot)
    return _diminishing_jacobian(
        p, rest, g, x, r, _checks.scalar("k_trans", k_trans), _checks.scalar("k_rot", k_rot)
    )
