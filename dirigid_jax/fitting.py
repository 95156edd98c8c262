"""Fitting model parameters to logged trajectories by gradient descent (optax).

The paper leaves its parameters as "difficult to obtain"; here they are fitted. A logged step
``t`` gives one transition: the observed points, gripper poses and realised twist at ``t`` and
the observed point velocities ``(points[t + 1] - points[t]) / dt``. The loss is the weighted
mean squared error between the model's prediction (Eq. 5 with the Eq. 9 obstacle projection of
the log's model-facing obstacles) and those velocities, held points excluded (their motion is the
gripper's, not the model's). Parameters stay positive through a log parameterisation:
``k = exp(z)``, and the optimiser works on ``z``.

* :func:`transitions` turns one :class:`~dirigid_jax.logs.Log` into a :class:`Transitions`
  pytree; :func:`merge` concatenates those of one object and obstacle set.
* :func:`velocity_loss` / :func:`rms` evaluate a parameter set on a tuple of such groups (pure,
  jit- and grad-compatible).
* :func:`fit` runs the optimiser (L-BFGS or Adam) and returns a :class:`FitResult` with the loss
  curve and the training RMS before and after; :func:`shard` places a group's transitions over a
  device mesh (the same code then runs data-parallel).
* :class:`OnlineFitter` refits on a sliding window of recent transitions, warm-started, a few
  optimiser steps at a time (used by the closed loop's online variant).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from dirigid_jax import _checks
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.logs import Log
from dirigid_jax.models import (
    DeformableObject,
    DiminishingRigidity,
    DirectionalRigidity,
    Model,
    ObjectState,
    predict_velocities,
)
from dirigid_jax.obstacles import as_primitives

__all__ = [
    "FIELDS",
    "FitResult",
    "FitSettings",
    "OnlineFitter",
    "Transitions",
    "fit",
    "from_log_params",
    "merge",
    "params_dict",
    "rms",
    "shard",
    "to_log_params",
    "transitions",
    "velocity_loss",
]

FIELDS = {"new": ("k_g", "k_D", "k_r"), "benchmark": ("k_trans", "k_rot")}


@pytree_dataclass
class Transitions:
    """N transitions of one object among one obstacle set (leading axis N on every array)."""

    obj: DeformableObject
    points: Float[Array, "N P 3"]
    gripper_pos: Float[Array, "N G 3"]
    gripper_rot: Float[Array, "N G 3 3"]
    twist: Float[Array, "N G 6"]
    velocity: Float[Array, "N P 3"]  # observed
    weights: Float[Array, "N P"]  # 0 for held points (and padding)
    obstacles: tuple[Any, ...] = ()
    dt: float = static_field(default=0.01)

    @property
    def num(self) -> int:
        return int(self.points.shape[0])


def transitions(
    log: Log, steps: slice | None = None, weights: Any = None, dtype: Any = None
) -> Transitions:
    """The transitions of one log (``steps`` selects a range of its steps; ``weights`` (P,)
    weighs points, held points always get 0). ``dtype`` defaults to JAX's default float."""
    a = log.arrays
    num_t = log.num_steps
    sel = steps or slice(0, num_t)
    idx = np.arange(num_t)[sel]
    if idx.size == 0:
        raise ValueError(f"steps: selects no step of a log with {num_t}")
    dt = log.dt
    p = np.asarray(a["points"], dtype=float)
    vel = (p[idx + 1] - p[idx]) / dt
    grasp = np.asarray(a["grasp"], dtype=bool)
    w = np.ones(p.shape[1]) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (p.shape[1],) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError(f"weights: expected ({p.shape[1]},) non-negative finite values")
    w = np.where(grasp.any(axis=0), 0.0, w)
    dt_ = dtype or jnp.asarray(0.0).dtype
    obj = DeformableObject.create(np.asarray(a["rest_distances"], dtype=float), grasp)

    def arr(x: np.ndarray) -> Array:
        return jnp.asarray(x, dtype=dt_)

    return Transitions(
        obj=obj,
        points=arr(p[idx]),
        gripper_pos=arr(a["gripper_pos"][idx]),
        gripper_rot=arr(a["gripper_rot"][idx]),
        twist=arr(a["twist"][idx]),
        velocity=arr(vel),
        weights=arr(np.broadcast_to(w, (idx.size, w.size))),
        obstacles=tuple(as_primitives(log.obstacles())),
        dt=dt,
    )


def merge(groups: Sequence[Transitions]) -> tuple[Transitions, ...]:
    """Concatenate transitions that share object, obstacles and dt; others stay separate groups."""
    out: list[Transitions] = []
    keys: list[Any] = []
    for g in groups:
        key = (
            g.dt,
            np.asarray(g.obj.rest_distances).tobytes(),
            np.asarray(g.obj.grasp).tobytes(),
            repr(g.obstacles),
        )
        if key in keys:
            i = keys.index(key)
            h = out[i]
            out[i] = Transitions(
                obj=h.obj,
                **{
                    k: jnp.concatenate([getattr(h, k), getattr(g, k)])
                    for k in (
                        "points",
                        "gripper_pos",
                        "gripper_rot",
                        "twist",
                        "velocity",
                        "weights",
                    )
                },
                obstacles=h.obstacles,
                dt=h.dt,
            )
        else:
            keys.append(key)
            out.append(g)
    return tuple(out)


def _predicted(params: Model, t: Transitions) -> Array:
    def one(p: Array, x: Array, r: Array, tw: Array) -> Array:
        state = ObjectState(points=p, gripper_pos=x, gripper_rot=r)
        return predict_velocities(params, t.obj, state, tw, t.obstacles, t.dt)

    return jax.vmap(one)(t.points, t.gripper_pos, t.gripper_rot, t.twist)


def _sums(params: Model, groups: Sequence[Transitions]) -> tuple[Array, Array]:
    num = jnp.zeros(())
    den = jnp.zeros(())
    for t in groups:
        err = jnp.sum((_predicted(params, t) - t.velocity) ** 2, axis=-1)
        num = num + jnp.sum(t.weights * err)
        den = den + jnp.sum(t.weights)
    return num, den


def velocity_loss(params: Model, groups: Sequence[Transitions] | Transitions) -> Array:
    """Weighted mean squared velocity error (m²/s²) over every free point of every transition."""
    gs = (groups,) if isinstance(groups, Transitions) else tuple(groups)
    num, den = _sums(params, gs)
    return num / jnp.maximum(den, jnp.finfo(num.dtype).tiny)


def rms(params: Model, groups: Sequence[Transitions] | Transitions) -> float:
    """Root of :func:`velocity_loss` (m/s), as a float."""
    return float(jnp.sqrt(_loss_jit(params, _as_groups(groups))))


_loss_jit = jax.jit(velocity_loss)


def _as_groups(groups: Sequence[Transitions] | Transitions) -> tuple[Transitions, ...]:
    gs = (groups,) if isinstance(groups, Transitions) else tuple(groups)
    if not gs or not all(isinstance(g, Transitions) for g in gs):
        raise ValueError("data: expected Transitions or a non-empty sequence of them")
    return gs


def kind_of(params: Model) -> str:
    if isinstance(params, DirectionalRigidity):
        return "new"
    if isinstance(params, DiminishingRigidity):
        return "benchmark"
    raise ValueError(
        f"params: expected DirectionalRigidity or DiminishingRigidity, got {type(params).__name__}"
    )


def to_log_params(params: Model) -> Array:
    """``z = log(k)`` for each parameter (the fitting coordinates)."""
    vals = jnp.stack([jnp.asarray(getattr(params, f)) for f in FIELDS[kind_of(params)]])
    return jnp.log(jnp.maximum(vals, 1e-12))


def from_log_params(kind: str, z: Array) -> Model:
    """Parameters ``exp(z)`` of the ``"new"`` or ``"benchmark"`` model (trace-safe)."""
    k = jnp.exp(z)
    if kind == "new":
        return DirectionalRigidity(k[0], k[1], k[2])
    if kind == "benchmark":
        return DiminishingRigidity(k[0], k[1])
    raise ValueError(f"kind: expected 'new' or 'benchmark', got {kind!r}")


def params_dict(params: Model) -> dict[str, float]:
    """``{"k_g": ..., ...}`` as plain floats (the JSON of ``dirigid fit``)."""
    return {f: float(getattr(params, f)) for f in FIELDS[kind_of(params)]}


@dataclass(frozen=True)
class FitSettings:
    """``optimizer`` ``"lbfgs"`` (deterministic full batch, zoom line search) or ``"adam"``;
    ``steps`` optimiser steps; ``learning_rate`` for Adam (in log-parameter units)."""

    steps: int = 200
    optimizer: str = "lbfgs"
    learning_rate: float = 0.05
    report_every: int = 10

    def __post_init__(self) -> None:
        _checks.integer_setting("steps", self.steps, 1)
        _checks.integer_setting("report_every", self.report_every, 1)
        if self.optimizer not in ("lbfgs", "adam"):
            raise ValueError(f"optimizer: expected 'lbfgs' or 'adam', got {self.optimizer!r}")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate: expected a positive number, got {self.learning_rate}")


@dataclass
class FitResult:
    """The fitted parameters, the starting ones, the loss curve (one entry per step, the start
    first) and the training RMS (m/s) before and after."""

    params: Model
    initial: Model
    loss_curve: np.ndarray
    train_rms_before: float
    train_rms_after: float
    extra: dict[str, Any] = field(default_factory=dict)


def _optimizer(settings: FitSettings) -> Any:
    import optax

    if settings.optimizer == "adam":
        return optax.adam(settings.learning_rate)
    return optax.lbfgs()


@functools.lru_cache(maxsize=32)
def _make_steps(kind: str, settings: FitSettings, num: int) -> Any:
    """A jitted function running ``num`` optimiser steps (a scan) from (z, opt_state)."""
    import optax

    opt = _optimizer(settings)

    def run(z: Array, state: Any, groups: tuple[Transitions, ...]) -> Any:
        def f(zz: Array) -> Array:
            return velocity_loss(from_log_params(kind, zz), groups)

        vg = optax.value_and_grad_from_state(f) if settings.optimizer == "lbfgs" else None

        def body(carry: Any, _: Any) -> Any:
            z, st = carry
            if vg is not None:
                value, grad = vg(z, state=st)
                updates, st = opt.update(grad, st, z, value=value, grad=grad, value_fn=f)
            else:
                value, grad = jax.value_and_grad(f)(z)
                updates, st = opt.update(grad, st, z)
            z_new = optax.apply_updates(z, updates)
            # A non-finite step (a line search gone astray) keeps the previous point.
            ok = jnp.all(jnp.isfinite(z_new))
            z_new = jnp.where(ok, z_new, z)
            return (z_new, st), value

        (z, state), values = jax.lax.scan(body, (z, state), None, length=num)
        return z, state, values

    return opt, jax.jit(run)


def fit(
    initial: Model,
    data: Sequence[Transitions] | Transitions,
    settings: FitSettings | None = None,
    progress: bool = False,
) -> FitResult:
    """Fit the parameters of ``initial``'s model to ``data`` (see the module).

    Returns a :class:`FitResult`; the parameters never leave the positive reals (log
    parameterisation) and a non-finite optimiser step is refused, so the result is finite.
    """
    settings = settings or FitSettings()
    kind = kind_of(initial)
    groups = _as_groups(data)
    z = to_log_params(initial).astype(groups[0].points.dtype)
    opt, run = _make_steps(kind, settings, settings.report_every)
    state = opt.init(z)
    before = float(jnp.sqrt(_loss_jit(initial, groups)))
    curve = [before**2]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=settings.steps, desc=f"fit {kind}", unit="step", leave=False)
    done = 0
    while done < settings.steps:
        n = min(settings.report_every, settings.steps - done)
        if n != settings.report_every:
            opt, run_n = _make_steps(kind, settings, n)
        else:
            run_n = run
        z, state, values = run_n(z, state, groups)
        curve.extend(np.asarray(values[1:] if done == 0 else values, dtype=float).tolist())
        done += n
        if bar is not None:
            bar.update(n)
            bar.set_postfix(rms=f"{np.sqrt(float(values[-1])):.4g}", refresh=False)
    if bar is not None:
        bar.close()
    params = from_log_params(kind, z)
    after = float(jnp.sqrt(_loss_jit(params, groups)))
    curve.append(after**2)
    return FitResult(
        params=params,
        initial=initial,
        loss_curve=np.asarray(curve),
        train_rms_before=before,
        train_rms_after=after,
    )


def shard(t: Transitions, mesh: Any = None) -> Transitions:
    """Place ``t``'s transitions over the devices of a 1-D ``jax.sharding.Mesh`` (all local
    devices by default), padding with zero-weight copies to a multiple of the device count. The
    loss and :func:`fit` then run data-parallel under the same code; results equal unsharded."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if mesh is None:
        mesh = Mesh(np.asarray(jax.devices()), ("transitions",))
    n = t.num
    pad = (-n) % mesh.devices.size

    def padded(x: Array, zero: bool = False) -> Array:
        if not pad:
            return x
        fill = jnp.zeros_like(x[:pad]) if zero else jnp.broadcast_to(x[:1], (pad, *x.shape[1:]))
        return jnp.concatenate([x, fill])

    split = NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))
    whole = NamedSharding(mesh, PartitionSpec())
    return Transitions(
        obj=jax.device_put(t.obj, whole),
        points=jax.device_put(padded(t.points), split),
        gripper_pos=jax.device_put(padded(t.gripper_pos), split),
        gripper_rot=jax.device_put(padded(t.gripper_rot), split),
        twist=jax.device_put(padded(t.twist), split),
        velocity=jax.device_put(padded(t.velocity), split),
        weights=jax.device_put(padded(t.weights, zero=True), split),
        obstacles=jax.device_put(t.obstacles, whole),
        dt=t.dt,
    )


class OnlineFitter:
    """Refit on a sliding window of the latest transitions, warm-started (online adaptation).

    ``add(state, twist, velocity)`` stores a transition in a ring buffer of ``window``; every
    ``every`` additions :meth:`update` runs ``steps`` Adam steps (fixed shapes: one compilation)
    from the current parameters and returns them. The window's weights mask its empty slots.
    """

    def __init__(
        self,
        initial: Model,
        obj: DeformableObject,
        obstacles: Any = (),
        dt: float = 0.01,
        window: int = 50,
        every: int = 10,
        steps: int = 5,
        learning_rate: float = 0.05,
    ) -> None:
        import optax

        self.kind = kind_of(initial)
        self.window = _checks.integer_setting("window", window, 1)
        self.every = _checks.integer_setting("every", every, 1)
        self.steps = _checks.integer_setting("steps", steps, 1)
        self.obj = obj
        self.obstacles = tuple(as_primitives(obstacles))
        self.dt = float(dt)
        self.params = initial
        self._z = to_log_params(initial)
        self._opt = optax.adam(learning_rate)
        self._state = self._opt.init(self._z)
        num_p, num_g = obj.num_points, obj.num_grippers
        self._free = ~np.asarray(obj.grasp).any(axis=0)
        self._buf = {
            "points": np.zeros((self.window, num_p, 3)),
            "gripper_pos": np.zeros((self.window, num_g, 3)),
            "gripper_rot": np.tile(np.eye(3), (self.window, num_g, 1, 1)),
            "twist": np.zeros((self.window, num_g, 6)),
            "velocity": np.zeros((self.window, num_p, 3)),
            "weights": np.zeros((self.window, num_p)),
        }
        self._count = 0
        self.updates = 0
        kind = self.kind
        opt = self._opt

        def run(z: Array, st: Any, t: Transitions) -> Any:
            def f(zz: Array) -> Array:
                return velocity_loss(from_log_params(kind, zz), t)

            def body(carry: Any, _: Any) -> Any:
                z, st = carry
                value, grad = jax.value_and_grad(f)(z)
                updates, st = opt.update(grad, st, z)
                z_new = optax.apply_updates(z, updates)
                return (jnp.where(jnp.all(jnp.isfinite(z_new)), z_new, z), st), value

            (z, st), values = jax.lax.scan(body, (z, st), None, length=self.steps)
            return z, st, values

        self._run = jax.jit(run)

    def add(self, state: ObjectState, twist: Any, velocity: Any) -> Model | None:
        """Store one transition; every ``every`` calls refit and return the new parameters."""
        i = self._count % self.window
        b = self._buf
        b["points"][i] = np.asarray(state.points)
        b["gripper_pos"][i] = np.asarray(state.gripper_pos)
        b["gripper_rot"][i] = np.asarray(state.gripper_rot)
        b["twist"][i] = np.asarray(twist).reshape(-1, 6)
        v = np.asarray(velocity, dtype=float)
        ok = np.isfinite(v).all() and np.isfinite(b["twist"][i]).all()
        b["velocity"][i] = v if ok else 0.0
        b["weights"][i] = self._free if ok else 0.0
        self._count += 1
        if self._count % self.every == 0:
            return self.update()
        return None

    def update(self) -> Model:
        """Run the refit on the current window and return the parameters."""
        t = Transitions(
            obj=self.obj,
            **{k: jnp.asarray(v, dtype=self._z.dtype) for k, v in self._buf.items()},
            obstacles=self.obstacles,
            dt=self.dt,
        )
        self._z, self._state, _ = self._run(self._z, self._state, t)
        self.params = from_log_params(self.kind, self._z)
        self.updates += 1
        return self.params
