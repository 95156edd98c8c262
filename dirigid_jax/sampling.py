"""A sampling-plus-gradient controller: K feasible samples scored in one batch, the best few
refined by the projected-gradient controller, all in one jit.

1. Draw ``num_samples`` twists inside the velocity balls, with each gripper's linear velocity
   inside its stretching cone while the cones are active (ball- and cone-aware sampling), plus
   zero motion; the collision half-spaces are checked by the scoring.
2. Score them with :mod:`dirigid_jax.scoring` (the Eq. 1 objective with the Eq. 9 projection and
   every constraint).
3. Refine the ``num_refine`` best feasible samples with the projected-gradient loop of
   :mod:`dirigid_jax.optimize` (the same step as the new controller) and return the best.

Same objective, constraints and projection as :class:`~dirigid_jax.controllers.NewController`;
the samples let it start away from zero motion, where the one-step objective can be flat.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm, safe_normalize
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.constraints import ConstraintSet, max_violation
from dirigid_jax.controllers import NewController, _cast_spec, _motion, loop_objective2
from dirigid_jax.models import ObjectState, check_state
from dirigid_jax.optimize import projected_gradient
from dirigid_jax.projection import FEASIBILITY_TOL, LOOP_PROJECTOR, project_in_jit
from dirigid_jax.results import ControlInfo, Status
from dirigid_jax.scoring import _score_core, near_points, problem_core

__all__ = [
    "MIN_NEAR",
    "SamplingController",
    "SamplingSettings",
    "sample_feasible",
    "sampling_control",
]


MIN_NEAR = 64  # the fewest near points a SamplingController compiles for (padded with -1)


@pytree_dataclass
class SamplingSettings:
    """Static settings: ``num_samples`` >= 1, ``num_refine`` in [1, num_samples + 1]."""

    num_samples: int = static_field(default=256)
    num_refine: int = static_field(default=2)

    def __post_init__(self) -> None:
        n = _checks.integer_setting("num_samples", self.num_samples, 1)
        r = _checks.integer_setting("num_refine", self.num_refine, 1)
        if r > n + 1:
            raise ValueError(f"num_refine: expected at most num_samples + 1 = {n + 1}, got {r}")
        object.__setattr__(self, "num_samples", n)
        object.__setattr__(self, "num_refine", r)


def sample_feasible(key: Array, c: ConstraintSet, num: int) -> Array:
    """``num`` stacked twists (num, 6G) uniform in the velocity balls; while the stretching cones
    are active, each cone's linear velocity is turned into the cone (its length kept)."""
    num_g = c.num_grippers
    dtype = c.radius.dtype
    k1, k2, k3, k4 = jax.random.split(key, 4)
    per = c.num_balls
    dim = 6 * num_g // per
    direction = safe_normalize(jax.random.normal(k1, (num, per, dim), dtype))
    radius = c.radius * jax.random.uniform(k2, (num, per, 1), dtype) ** (1.0 / dim)
    x = (direction * radius).reshape(num, num_g, 6)
    m = c.cone_gripper.shape[0]
    if m:
        # A direction inside the cone around u: cos of the angle uniform in [s_s, 1].
        cosa = c.cone_cos + (1.0 - c.cone_cos) * jax.random.uniform(k3, (num, m), dtype)
        perp = jax.random.normal(k4, (num, m, 3), dtype)
        u = c.cone_axis[None]
        perp = safe_normalize(perp - jnp.sum(perp * u, axis=-1, keepdims=True) * u)
        dirs = cosa[..., None] * u + jnp.sqrt(jnp.maximum(1.0 - cosa**2, 0.0))[..., None] * perp
        for k in range(m):  # pairs of one gripper share it; the last pair's cone is used
            g = c.cone_gripper[k]
            v = x[:, g, :3]
            inside = c.cone_cos * safe_norm(v) <= jnp.sum(c.cone_axis[k][None, :] * v, axis=-1)
            turned = safe_norm(v)[:, None] * dirs[:, k]
            v_new = jnp.where((c.cone_active & ~inside)[:, None], turned, v)
            x = x.at[:, g, :3].set(v_new)
    return x.reshape(num, 6 * num_g)


def sampling_control(
    controller_spec: Any,
    state: ObjectState,
    desired: Array,
    weights: Array,
    near: Array,
    key: Array,
    settings: SamplingSettings,
) -> tuple[Array, ControlInfo]:
    """One call (pure; jit it). ``near`` from :func:`dirigid_jax.scoring.near_points`."""
    spec = controller_spec
    problem = problem_core(spec, state, desired, weights, near)
    c = problem.constraints
    n = c.dim
    samples = sample_feasible(key, c, settings.num_samples)
    cands = jnp.concatenate([jnp.zeros((1, n), samples.dtype), samples])
    scores = _score_core(problem, cands.reshape(-1, n // 6, 6), chunk=min(4096, cands.shape[0]))
    ranked = jnp.argsort(jnp.where(scores.feasible, scores.objective, jnp.inf))
    starts = cands[ranked[: settings.num_refine]]

    # The refinement's objective as the new controller's search evaluates it: the state's Eq. 9
    # terms and the points that can reach an obstacle within the step made once, here, instead
    # of at every evaluation (the same values as controller_objective squared inside the
    # velocity ball, where the loop evaluates it).
    cast = _cast_spec(spec, state.points.dtype)
    f2 = loop_objective2(cast, state, problem.desired, problem.weights, c.radius)

    def project(x: Array) -> tuple[Array, Array]:
        res = project_in_jit(x, c, spec.backend, LOOP_PROJECTOR)
        return res.x, res.status

    def feasible(x: Array) -> Array:
        return max_violation(x, c) <= FEASIBILITY_TOL

    def refine(x0: Array) -> Any:
        return projected_gradient(f2, x0, project, feasible, c.radius / 2.0, spec.optimizer)

    # One start after the other (``lax.map``), not ``vmap``: under ``vmap`` the loop's
    # ``lax.cond``s (project only when outside C, the Clarabel fallback) become selects that run
    # both branches at every line-search trial, and the nested while loops run until every start
    # is done. Measured on the rope zig path (2 starts, 100 iterations): 467-547 ms per call with
    # ``vmap``, 14 ms with ``lax.map``, the same iterates.
    runs = jax.lax.map(refine, starts)
    ok = (runs.status == Status.SOLVED) | (runs.status == Status.FALLBACK)
    best = jnp.argmin(jnp.where(ok, runs.f, jnp.inf))
    x = jnp.where(ok[best], runs.x[best], jnp.zeros(n, samples.dtype))
    e_zero = scores.objective[0]
    info = ControlInfo(
        iterations=jnp.sum(runs.iteration),
        model_evals=jnp.sum(runs.model_evals) + cands.shape[0],
        gradient_evals=jnp.sum(runs.gradient_evals),
        projections=jnp.sum(runs.projections),
        objective_start=e_zero,
        objective_end=jnp.where(ok[best], runs.f[best], e_zero),
        status=jnp.where(jnp.any(ok), Status.SOLVED, runs.status[0]).astype(jnp.int32),
        stretching_active=c.cone_active,
        iteration_cap=jnp.any(~runs.done),
        active=max_violation(x, c)[None] > -1e-7,
        max_violation=max_violation(x, c),
    )
    return x.reshape(-1, 6), info


@functools.partial(jax.jit, static_argnames=("settings",))
def _sampling_call(
    spec: Any,
    state: ObjectState,
    desired: Array,
    weights: Array,
    near: Array,
    key: Array,
    count: Any,
    settings: SamplingSettings,
) -> tuple[Array, ControlInfo]:
    """:class:`SamplingController`'s program: :func:`sampling_control` with the key of call
    ``count`` (``jax.random.fold_in(key, count)``)."""
    return sampling_control(
        spec, state, desired, weights, near, jax.random.fold_in(key, count), settings
    )


class SamplingController:
    """Sampling plus gradient refinement over the new controller's objective and constraints.

    ``SamplingController(NewController(...), SamplingSettings(...), seed=0)``; call it like the
    new controller: ``(state, desired_velocity, weights=None) -> (twist (G, 6), ControlInfo)``.
    Each call draws fresh samples (a counter advances the key: repeated runs from the same seed
    give the same commands).

    The points near an obstacle, which the scoring projects (``scoring.near_points``, padded to
    a power of two), change in number from call to call, and each size not seen before compiles
    the call again (about 10 s on the CPU). The controller therefore pads them with -1 (which
    changes no value) to at least ``MIN_NEAR`` points (or all points, if fewer;
    ``near_points(..., minimum=MIN_NEAR)``): a few sizes at most, each compiled once.
    """

    def __init__(
        self, controller: NewController, settings: SamplingSettings | None = None, seed: int = 0
    ) -> None:
        if not isinstance(controller, NewController):
            raise ValueError(
                f"controller: expected a NewController, got {type(controller).__name__}"
            )
        self.controller = controller
        self.settings = settings or SamplingSettings()
        self._key = jax.random.PRNGKey(_checks.integer_setting("seed", seed, 0))
        self._calls = 0

    def __call__(
        self, state: ObjectState, desired_velocity: Any, weights: Any = None
    ) -> tuple[Array, ControlInfo]:
        spec = self.controller.spec
        check_state(spec.obj, state)
        pd, w = _motion(spec.obj, desired_velocity, weights)
        count = self._calls
        self._calls += 1
        near = near_points(spec, state, minimum=MIN_NEAR)
        # Host arrays go to the program as they are: it converts them on entry, where
        # jnp.asarray first cost ~40 us each on this CPU (jax 0.10); the call's key is folded
        # in there too.
        return _sampling_call(spec, state, pd, w, near, self._key, count, self.settings)
