"""Result types shared by every layer: solver status as data, and what a call did.

Nothing here raises: a projection or controller that fails returns a :class:`Status` (an
``int32`` inside the result pytrees) and a safe command, so a closed loop never crashes mid-run.
"""

from __future__ import annotations

import enum

from jaxtyping import Array, Bool, Float, Int

from dirigid_jax._pytree import pytree_dataclass

__all__ = ["BenchmarkInfo", "ControlInfo", "ProjectionResult", "Status"]


class Status(enum.IntEnum):
    """Outcome of a projection or a controller call (stored as ``int32`` in results)."""

    SOLVED = 0  # projection found (or the point was already feasible)
    INFEASIBLE = 1  # C is empty: the safe command, zero motion, is returned
    NOT_CONVERGED = 2  # iteration cap reached without the tolerance
    FALLBACK = 3  # Dykstra did not converge; Clarabel solved it
    SOLVER_ERROR = 4  # numerical failure (non-finite data): zero motion returned


@pytree_dataclass
class ProjectionResult:
    """Nearest feasible point ``x`` (n,), its :class:`Status` and the solver's iterations."""

    x: Float[Array, " n"]
    status: Int[Array, ""]
    iterations: Int[Array, ""]


@pytree_dataclass
class ControlInfo:
    """What one call of the new controller did. ``status`` holds a :class:`Status`."""

    iterations: Int[Array, ""]  # outer projected-gradient iterations
    model_evals: Int[Array, ""]  # objective evaluations (line search + numerical gradient)
    gradient_evals: Int[Array, ""]  # autodiff gradient evaluations (one forward + backward each)
    projections: Int[Array, ""]  # trial steps that left C and were projected back
    objective_start: Float[Array, ""]  # e(0), m/s (weighted)
    objective_end: Float[Array, ""]  # e at the returned command
    status: Int[Array, ""]
    stretching_active: Bool[Array, ""]  # gamma > gamma_s: the cones were part of C
    iteration_cap: Bool[Array, ""]  # the loop stopped at max_iterations, not at convergence
    active: Bool[Array, " K"]  # constraints at equality: velocity balls, half-spaces, cones
    max_violation: Float[Array, ""]  # largest constraint violation of the command (<= 0: inside)


@pytree_dataclass
class BenchmarkInfo:
    """What one call of the Berenson 2013 benchmark controller did."""

    stretched_edges: Int[Array, ""]  # edges longer than gamma_s * rest (stretching correction)
    severity: Float[Array, " G"]  # obstacle-avoidance blend weight per gripper, in [0, 1]
    clamped: Bool[Array, " G"]  # the gripper's motion was scaled down to the velocity bound
    status: Int[Array, ""]
