"""Projected gradient descent with backtracking (the optimiser of the paper's Sec. IV-C).

A generic, pure and jittable loop over a typed state (:class:`PGState`), used by the new
controller (one step's twist) and by the horizon controller (a whole plan):

* the objective is given squared, ``f2(x) = e(x)^2`` (its gradient is finite where e = 0);
* the search direction is the normalised negative gradient (exact ``jax.grad``, or the paper's
  central differences for timing comparisons);
* the line search starts at ``step0`` and shrinks by ``shrink`` up to ``max_backtracks`` times
  until e decreases; a trial point outside C is replaced by its nearest point of C;
* the loop stops when the relative decrease falls below ``rel_tol``, at a fixed point of the
  projected step (the projection returns the current iterate), when no trial step decreases e,
  or after ``max_iterations`` (reported as ``iteration_cap``).

:func:`pg_step` is one outer iteration; :func:`projected_gradient` runs them in a
``lax.while_loop``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from dirigid_jax import _checks
from dirigid_jax._math import safe_norm, safe_normalize
from dirigid_jax._pytree import pytree_dataclass, static_field
from dirigid_jax.options import Gradient, resolve
from dirigid_jax.results import Status

__all__ = [
    "LineSearch",
    "OptimizerSettings",
    "PGState",
    "central_gradient",
    "pg_init",
    "pg_step",
    "projected_gradient",
]

Objective = Callable[[Array], Array]
Projector = Callable[[Array], tuple[Array, Array]]  # x -> (nearest point of C, Status)
Feasible = Callable[[Array], Array]


@pytree_dataclass
class OptimizerSettings:
    """Projected-gradient settings (static).

    Attributes:
        max_iterations: outer iterations, >= 1.
        max_backtracks: step shrinks per line search, >= 0.
        shrink: step factor per backtrack, in (0, 1).
        rel_tol: stop when e decreases by less than this fraction, >= 0.
        fixed_point_tol: stop when an accepted projected step moves x by less than this
            fraction of the initial step (a fixed point of the projected step), >= 0.
        gradient: :class:`~dirigid_jax.options.Gradient` (``"autodiff"`` or ``"central"``).
        fd_step: central-difference step (velocity units), > 0.
    """

    max_iterations: int = static_field(default=50)
    max_backtracks: int = static_field(default=12)
    shrink: float = static_field(default=0.7)
    rel_tol: float = static_field(default=1e-6)
    fixed_point_tol: float = static_field(default=1e-6)
    gradient: Gradient = static_field(default=Gradient.AUTODIFF)
    fd_step: float = static_field(default=1e-6)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(
            self,
            "max_iterations",
            _checks.integer_setting("max_iterations", self.max_iterations, 1),
        )
        set_(
            self,
            "max_backtracks",
            _checks.integer_setting("max_backtracks", self.max_backtracks, 0),
        )
        set_(self, "shrink", _checks.setting("shrink", self.shrink, 0.0, strict=True, below=1.0))
        set_(self, "rel_tol", _checks.setting("rel_tol", self.rel_tol, 0.0))
        set_(self, "fixed_point_tol", _checks.setting("fixed_point_tol", self.fixed_point_tol, 0.0))
        set_(self, "gradient", resolve(Gradient, self.gradient, "gradient"))
        set_(self, "fd_step", _checks.setting("fd_step", self.fd_step, 0.0, strict=True))


@pytree_dataclass
class PGState:
    """The loop's state: iterate, objective and counters (all arrays, so it is a jit carry)."""

    x: Float[Array, " n"]
    f: Float[Array, ""]  # e(x) (not squared)
    iteration: Int[Array, ""]
    done: Bool[Array, ""]
    model_evals: Int[Array, ""]
    gradient_evals: Int[Array, ""]
    projections: Int[Array, ""]
    fallback: Bool[Array, ""]  # some projection needed the Clarabel fallback
    status: Int[Array, ""]  # Status of the start (INFEASIBLE / SOLVER_ERROR end the run)


@pytree_dataclass
class LineSearch:
    """State of the backtracking line search inside one :func:`pg_step`."""

    k: Int[Array, ""]  # trials so far
    step: Float[Array, ""]  # the next trial's step length (m/s)
    accepted: Bool[Array, ""]  # a trial lowered e
    fixed: Bool[Array, ""]  # a trial projected back onto the current iterate
    x: Float[Array, " n"]  # the accepted point (the current iterate until one is)
    f: Float[Array, ""]  # e at x
    evals: Int[Array, ""]
    projections: Int[Array, ""]
    fallback: Bool[Array, ""]


def central_gradient(f: Objective, x: Array, h: float) -> Array:
    """The paper's numerical gradient: 2 n sequential objective evaluations (``lax.map``)."""
    eye = jnp.eye(x.shape[0], dtype=x.dtype)

    def one(e: Array) -> Array:
        return (f(x + h * e) - f(x - h * e)) / (2.0 * h)

    return jax.lax.map(one, eye)


def _e(f2: Objective, x: Array) -> Array:
    return jnp.sqrt(jnp.maximum(f2(x), 0.0))


def _ok(status: Array) -> Array:
    return (status == Status.SOLVED) | (status == Status.FALLBACK)


def pg_init(
    f2: Objective,
    x_init: Float[Array, " n"],
    project: Projector,
    feasible: Feasible,
    zero_start: bool = True,
) -> PGState:
    """Start at ``x_init`` moved into C; with ``zero_start`` keep 0 instead when it is feasible
    and no worse (so the result never has a larger e than e(0) when 0 lies in C)."""
    dtype = x_init.dtype
    inside = feasible(x_init)
    solved = jnp.asarray(Status.SOLVED, jnp.int32)
    x0, st0 = jax.lax.cond(inside, lambda x: (x, solved), project, x_init)
    evals: Any = 1
    if zero_start:
        zero = jnp.zeros_like(x_init)
        e_zero = _e(f2, zero)
        # The common start at 0 (a zero warm start, feasible): e(x0) is e(0), not evaluated again.
        at_zero = jnp.all(x0 == 0)
        f0 = jax.lax.cond(at_zero, lambda x: e_zero, lambda x: _e(f2, x), x0)
        use_zero = feasible(zero) & (e_zero <= f0)
        x0 = jnp.where(use_zero, zero, x0)
        f0 = jnp.where(use_zero, e_zero, f0)
        st0 = jnp.where(use_zero, solved, st0)
        evals = jnp.where(at_zero, 1, 2)
    else:
        f0 = _e(f2, x0)
    return PGState(
        x=x0.astype(dtype),
        f=f0,
        iteration=jnp.asarray(0, jnp.int32),
        done=~_ok(st0),
        model_evals=jnp.asarray(evals, jnp.int32),
        gradient_evals=jnp.asarray(0, jnp.int32),
        projections=(~inside).astype(jnp.int32),
        fallback=st0 == Status.FALLBACK,
        status=st0.astype(jnp.int32),
    )


def _gradient(f2: Objective, x: Array, opt: OptimizerSettings) -> tuple[Array, int, int]:
    if opt.gradient is Gradient.CENTRAL:
        return central_gradient(f2, x, opt.fd_step), 2 * x.shape[0], 0
    return jax.grad(f2)(x), 0, 1


def pg_step(
    f2: Objective,
    project: Projector,
    feasible: Feasible,
    s: PGState,
    step0: Any,
    opt: OptimizerSettings,
) -> PGState:
    """One outer iteration: gradient, then a backtracking line search with projections."""
    x, fx = s.x, s.f
    g, fd_evals, g_evals = _gradient(f2, x, opt)
    d = -safe_normalize(g)
    step0 = jnp.asarray(step0, x.dtype)
    fixed_tol = opt.fixed_point_tol * step0

    def ls_cond(t: LineSearch) -> Array:
        return (t.k <= opt.max_backtracks) & ~t.accepted & ~t.fixed

    def ls_body(t: LineSearch) -> LineSearch:
        trial = x + t.step * d
        inside = feasible(trial)
        proj, st = jax.lax.cond(
            inside, lambda y: (y, jnp.asarray(Status.SOLVED, jnp.int32)), project, trial
        )
        good = _ok(st)
        f_try = _e(f2, proj)
        accepted = good & (f_try < fx)
        # The projection returned (almost) the current iterate: x is a fixed point of the
        # projected step in this direction; smaller steps project there too.
        fixed = good & (safe_norm(proj - x) <= fixed_tol)
        take = accepted & ~fixed
        return LineSearch(
            k=t.k + 1,
            step=t.step * opt.shrink,
            accepted=take,
            fixed=fixed,
            x=jnp.where(take, proj, t.x),
            f=jnp.where(take, f_try, t.f),
            evals=t.evals + 1,
            projections=t.projections + (~inside).astype(jnp.int32),
            fallback=t.fallback | (st == Status.FALLBACK),
        )

    zero = jnp.asarray(0, jnp.int32)
    no = jnp.asarray(False)
    t0 = LineSearch(
        k=zero,
        step=step0,
        accepted=no,
        fixed=no,
        x=x,
        f=fx,
        evals=zero,
        projections=zero,
        fallback=no,
    )
    t = jax.lax.while_loop(ls_cond, ls_body, t0)
    rel = (fx - t.f) / jnp.maximum(fx, jnp.finfo(fx.dtype).tiny)
    done = ~t.accepted | (rel < opt.rel_tol) | (safe_norm(g) == 0)
    return PGState(
        x=t.x,
        f=t.f,
        iteration=s.iteration + 1,
        done=done,
        model_evals=s.model_evals + t.evals + fd_evals,
        gradient_evals=s.gradient_evals + g_evals,
        projections=s.projections + t.projections,
        fallback=s.fallback | t.fallback,
        status=s.status,
    )


def projected_gradient(
    f2: Objective,
    x_init: Float[Array, " n"],
    project: Projector,
    feasible: Feasible,
    step0: Any,
    opt: OptimizerSettings,
    zero_start: bool = True,
) -> PGState:
    """Minimise ``sqrt(f2)`` over C from ``x_init`` (pure; jit it). Returns the final state."""
    s0 = pg_init(f2, x_init, project, feasible, zero_start)

    def cond(s: PGState) -> Array:
        return (s.iteration < opt.max_iterations) & ~s.done

    return jax.lax.while_loop(cond, lambda s: pg_step(f2, project, feasible, s, step0, opt), s0)
