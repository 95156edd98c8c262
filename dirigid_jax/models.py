"""The two Jacobian models: diminishing rigidity (Berenson 2013) and directional rigidity (Eq. 6-8).

Static description and changing state are separate frozen pytrees:

* :class:`DeformableObject` - rest distances, grasp sets and the grasp geometry (c(i, g), rho,
  theta), computed once per object and grasp.
* :class:`ObjectState` - current points and gripper poses.
* :class:`DirectionalRigidity` / :class:`DiminishingRigidity` - model parameters (pytrees, so they
  can be differentiated and fitted).

``predict_velocities`` is the pure, unvalidated function for use inside jitted code;
:func:`predict` and :func:`batch_predict` are the validated, jitted public entry points. The DESIGN
§8 functions :func:`directional_rigidity_jacobian` and :func:`diminishing_rigidity_jacobian` build
the explicit (3P, 6G) Jacobians from raw arrays.

Conventions (DESIGN §3): twist[g] = [v, omega], v in the world frame, omega in the gripper frame;
``J_r`` columns are ``R_g[:, n] x r`` with the rigid lever arm ``r = p_i - x_g``, so
``J_r @ omega = (R_g omega) x r``.
"""

from __future__ import annotations

from typing import Any, TypeAlias

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm
from dirigid_jax._pytree import is_host_value, pytree_dataclass
from dirigid_jax.geometry import HELD_DISTANCE, GraspGeometry, grasp_geometry
from dirigid_jax.obstacles import as_primitives, project_velocities

# DESIGN §4: the direction cosine is taken as 1 when |d| or |v| is at most this (metres, m/s).
DIRECTION_EPS = 1e-6


@pytree_dataclass
class DeformableObject:
    """Static description of a grasped object: rest distances, grasp and grasp geometry."""

    rest_distances: Float[Array, "P P"]
    grasp: Bool[Array, "G P"]
    geometry: GraspGeometry

    @staticmethod
    def create(rest_distances: Any, grasp: Any) -> DeformableObject:
        """Validate ``rest_distances`` (P, P) and ``grasp`` (G, P) and compute c, rho, theta."""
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
    """Changing state: sensed points (P, 3), gripper positions (G, 3) and rotations (G, 3, 3)."""

    points: Float[Array, "P 3"]
    gripper_pos: Float[Array, "G 3"]
    gripper_rot: Float[Array, "G 3 3"]

    @staticmethod
    def create(points: Any, gripper_pos: Any, gripper_rot: Any) -> ObjectState:
        dims: dict[str, int] = {}
        p = _checks.array("points", points, ("P", 3), dims)
        x = _checks.array("gripper_pos", gripper_pos, ("G", 3), dims)
        r = _checks.array("gripper_rot", gripper_rot, ("G", 3, 3), dims)
        _checks.rotations("gripper_rot", r)
        return ObjectState(points=p, gripper_pos=x, gripper_rot=r)


def _param(name: str, x: Any) -> Any:
    return _checks.scalar(name, x, minimum=0.0) if is_host_value(x) else x


@pytree_dataclass
class DirectionalRigidity:
    """Parameters of the directional-rigidity model (non-negative). Defaults: controller runs."""

    k_g: Float[Array, ""] = 4.0  # type: ignore[assignment]
    k_D: Float[Array, ""] = 10.0  # type: ignore[assignment]
    k_r: Float[Array, ""] = 20.0  # type: ignore[assignment]

    def __post_init__(self) -> None:
        for f in ("k_g", "k_D", "k_r"):
            object.__setattr__(self, f, _param(f, getattr(self, f)))


@pytree_dataclass
class DiminishingRigidity:
    """Parameters of the diminishing-rigidity benchmark (non-negative). Rope 10, cloth 14."""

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
    """alpha, beta, w_r (elementwise, any shape) from rho, |d|, |v| and d . v (DESIGN §4)."""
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


def _rotational_velocity(state: ObjectState, twist: Float[Array, "G 6"]) -> Float[Array, "P G 3"]:
    """(R_g omega_g) x (p_i - x_g): the rigid rotational velocity each gripper imparts."""
    omega_world = jnp.einsum("gij,gj->gi", state.gripper_rot, twist[:, 3:])
    r = state.points[:, None, :] - state.gripper_pos[None, :, :]
    return jnp.cross(jnp.broadcast_to(omega_world[None], r.shape), r)


def _fused_velocities(
    params: Model, obj: DeformableObject, state: ObjectState, twist: Array
) -> Array:
    """All grippers at once on (P, G) arrays: fewest kernels, lowest latency for one twist."""
    v = twist[:, :3]
    rot = _rotational_velocity(state, twist)
    rho = obj.geometry.rho
    if isinstance(params, DirectionalRigidity):
        alpha, beta, w_r = directional_terms(params, obj.geometry, state.points, twist)
        theta = obj.geometry.theta
        trans = (theta * alpha * beta)[..., None] * v[None, :, :]
        return jnp.sum(trans + (theta * w_r)[..., None] * rot, axis=1)
    wt = jnp.exp(-params.k_trans * rho)
    wr = jnp.exp(-params.k_rot * rho)
    return jnp.sum(wt[..., None] * v[None, :, :] + wr[..., None] * rot, axis=1)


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


def point_velocities(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    layout: str = "fused",
) -> Float[Array, "P 3"]:
    """Model point velocities J(q, qdot, P) qdot without obstacles (no validation).

    ``layout`` only changes how the same formulas are laid out for XLA: ``"fused"`` (one twist,
    lowest latency) or ``"per_gripper"`` (the layout :func:`batch_predict` maps over candidates).
    """
    _check_model(params)
    if layout == "fused":
        return _fused_velocities(params, obj, state, twist)
    if layout == "per_gripper":
        return _per_gripper_velocities(params, obj, state, twist)
    raise ValueError(f"layout: expected 'fused' or 'per_gripper', got {layout!r}")


def predict_velocities(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Float[Array, "G 6"],
    obstacles: Any = None,
    dt: Any = 0.01,
    layout: str = "fused",
) -> Float[Array, "P 3"]:
    """phi(q, qdot, P, O): model velocities followed by the Eq. 9 obstacle projection (pure)."""
    pdot = point_velocities(params, obj, state, twist, layout)
    if as_primitives(obstacles):
        pdot = project_velocities(state.points, pdot, obstacles, dt)
    return pdot


def _with_check(fn: Any) -> Any:
    """For JAX-array twists: the finiteness check rides along in the same compiled call (no extra
    dispatch, one scalar back); host (NumPy) twists are checked with NumPy before the call."""

    def run(params, obj, state, twist, obstacles, dt):  # type: ignore[no-untyped-def]
        return fn(params, obj, state, twist, obstacles, dt), jnp.all(jnp.isfinite(twist))

    return jax.jit(run)


def _batched(params, obj, state, twists, obstacles, dt):  # type: ignore[no-untyped-def]
    one = lambda t: predict_velocities(params, obj, state, t, obstacles, dt, "per_gripper")  # noqa: E731
    return jax.vmap(one)(twists)


_predict_jit = jax.jit(predict_velocities)
_predict_checked_jit = _with_check(predict_velocities)
_batch_predict_jit = jax.jit(_batched)
_batch_predict_checked_jit = _with_check(_batched)


def _run_checked(name: str, plain: Any, checked: Any, t: Any, *args: Any) -> Any:
    if isinstance(t, np.ndarray):
        if not np.all(np.isfinite(t)):
            raise ValueError(f"{name}: expected finite values, found NaN or inf")
        return plain(args[0], args[1], args[2], t, *args[3:])
    out, ok = checked(args[0], args[1], args[2], t, *args[3:])
    if not bool(ok):
        raise ValueError(f"{name}: expected finite values, found NaN or inf")
    return out


def _twist(name: str, twist: Any, num_grippers: int, batch: bool = False) -> Any:
    lead = 1 if batch else 0
    t = twist if hasattr(twist, "shape") else np.asarray(twist)
    if tuple(t.shape[lead:]) == (6 * num_grippers,):
        t = t.reshape((*t.shape[:lead], num_grippers, 6))
    want = ("N",) * lead + (num_grippers, 6)
    if len(t.shape) != len(want) or tuple(t.shape[lead:]) != (num_grippers, 6):
        raise ValueError(
            f"{name}: expected shape {'(N, ' if batch else '('}G, 6) with G = {num_grippers} "
            f"(or {'(N, ' if batch else '('}6G,)), got {tuple(t.shape)}"
        )
    if isinstance(t, np.ndarray) and not np.issubdtype(t.dtype, np.floating):
        t = t.astype(float)
    return t


def _dt(dt: Any) -> Any:
    if isinstance(dt, (int, float)):
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: expected a number > 0, got {dt}")
        return float(dt)
    return _checks.scalar("dt", dt, strict=True)


def _check_model(params: Any) -> None:
    if not isinstance(params, (DirectionalRigidity, DiminishingRigidity)):
        raise ValueError(
            "params: expected DirectionalRigidity or DiminishingRigidity, got "
            f"{type(params).__name__}"
        )


def _check_state(obj: DeformableObject, state: ObjectState) -> None:
    """Shape checks only (cheap); values were validated by ``ObjectState.create``."""
    if not isinstance(obj, DeformableObject):
        raise ValueError(f"obj: expected a DeformableObject, got {type(obj).__name__}")
    if not isinstance(state, ObjectState):
        raise ValueError(f"state: expected an ObjectState, got {type(state).__name__}")
    num_p, num_g = obj.num_points, obj.num_grippers
    for name, arr, want in (
        ("state.points", state.points, (num_p, 3)),
        ("state.gripper_pos", state.gripper_pos, (num_g, 3)),
        ("state.gripper_rot", state.gripper_rot, (num_g, 3, 3)),
    ):
        if tuple(jnp.shape(arr)) != want:
            raise ValueError(f"{name}: expected shape {want} for this object, got {jnp.shape(arr)}")


def predict(
    params: Model,
    obj: DeformableObject,
    state: ObjectState,
    twist: Any,
    obstacles: Any = None,
    dt: float = 0.01,
) -> Float[Array, "P 3"]:
    """Predicted point velocities (P, 3) for one gripper twist (G, 6) or (6G,)."""
    _check_model(params)
    _check_state(obj, state)
    t = _twist("twist", twist, obj.num_grippers)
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
    """Predicted point velocities (N, P, 3) for N candidate twists (N, G, 6), one jitted vmap."""
    _check_model(params)
    _check_state(obj, state)
    t = _twist("twists", twists, obj.num_grippers, batch=True)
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
# DESIGN §8: explicit Jacobians from raw arrays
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
    wt = jnp.exp(-params.k_trans * obj.geometry.rho)
    wr = jnp.exp(-params.k_rot * obj.geometry.rho)
    return _assemble(wt, wr[..., None, None] * _rotation_columns(state))


@jax.jit
def _diminishing_jacobian(
    points: Array, rest: Array, grasp: Array, pos: Array, rot: Array, k_t: Array, k_rot: Array
) -> Array:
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
    """J(q, qdot, P) of the directional-rigidity model (Eq. 6-8, DESIGN §4), shape (3P, 6G)."""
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
    """J(q, P) of the diminishing-rigidity benchmark (Berenson 2013, DESIGN §4), shape (3P, 6G)."""
    _, p, rest, g, x, r = _raw_inputs(points, rest_distances, grasp, gripper_pos, gripper_rot)
    return _diminishing_jacobian(
        p, rest, g, x, r, _checks.scalar("k_trans", k_trans), _checks.scalar("k_rot", k_rot)
    )
