"""Predictive sampling with the simulator as the model: the baseline a user would pick instead of
a geometric model (as MuJoCo MPC's predictive sampling does).

Each replanning call, from the scene's current state (saved and restored bit-exactly):

1. candidates: the nominal plan (the previous best, shifted by one control step) and noisy
   copies of it -- Gaussian noise of ``sigma`` times the speed bound on every knot -- each a
   sequence of ``knots`` piecewise-constant twists of ``substeps`` control steps;
2. roll candidates out in MuJoCo one after another while the next is expected to end within the
   wall-clock ``budget_ms`` (by the mean time of the call's rollouts so far; at least the nominal
   and one noisy candidate are always rolled out);
3. cost of a rollout: the task error at its end plus ``stretch_weight * relu(gamma - gamma_s)^2``
   (the simulator's own stretch ratio); the best becomes the nominal plan, its first twist is
   executed (each gripper's 6-vector scaled into the controller's speed bound).

Two candidates of ``knots * substeps`` control steps can cost more than the budget. With
``fit_budget`` the first call first times a few simulated control steps and the cost of a state
(from the saved state, restored afterwards) and shortens the rollouts so that two of them fit in
``budget_ms``: fewer knots of ``substeps`` steps, or one knot of fewer steps (at least one); the
lookahead used is reported (``rollout_steps``). Without it the two-rollout floor may exceed the
budget (the call's measured time says by how much).

The simulator sees what no model does (gravity, friction, contacts), but each candidate costs as
much as simulating its whole horizon.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from dirigid_jax.sim.scene import Scene

__all__ = ["SimSamplingController", "SimSamplingSettings", "fitted_rollout"]


@dataclass(frozen=True)
class SimSamplingSettings:
    """``knots`` x ``substeps`` control steps per rollout; ``budget_ms`` per call; ``sigma``
    noise scale relative to the speed bound; ``max_samples`` caps the noisy candidates;
    ``fit_budget``: shorten the rollouts so that two fit in ``budget_ms`` (module docstring)."""

    knots: int = 4
    substeps: int = 5
    budget_ms: float = 100.0
    sigma: float = 0.5
    max_samples: int = 64
    stretch_weight: float = 50.0
    seed: int = 0
    fit_budget: bool = False

    def __post_init__(self) -> None:
        for name in ("knots", "substeps", "max_samples"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {v!r}")
        for name in ("budget_ms", "sigma", "stretch_weight"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
        if not isinstance(self.fit_budget, (bool, np.bool_)):
            raise ValueError(f"fit_budget: expected True or False, got {self.fit_budget!r}")


def fitted_rollout(knots: int, substeps: int, steps: int) -> tuple[int, int]:
    """``(knots, substeps)`` of at most ``steps`` control steps (>= 1): the knots of ``substeps``
    steps that fit (at most ``knots``), or one knot of ``steps`` steps where not even one does."""
    steps = max(int(steps), 1)
    if steps >= substeps:
        return min(knots, steps // substeps), substeps
    return 1, steps


def _clip_ball(t: np.ndarray, radius: float) -> np.ndarray:
    n = np.linalg.norm(t, axis=-1, keepdims=True)
    return np.where(n > radius, t * (radius / np.maximum(n, 1e-300)), t)


class SimSamplingController:
    """Predictive sampling on ``scene`` for ``task`` (a ``LoopController``; see the module).

    ``radius`` is the per-gripper speed bound (m/s on the 6-vector), the new controller's
    ``dq_max / dt`` by default. ``last_samples`` and ``last_ms`` record the latest call.
    """

    def __init__(
        self,
        scene: Scene,
        task: Any,
        settings: SimSamplingSettings | None = None,
        radius: float = 0.2,
        name: str = "sampling-sim",
    ) -> None:
        self.scene = scene
        self.task = task
        self.settings = settings or SimSamplingSettings()
        self.radius = float(radius)
        self.name = name
        self.knots, self.substeps = self.settings.knots, self.settings.substeps
        self._fitted = not self.settings.fit_budget
        self.step_ms: float | None = None  # fit_budget: the timed control step (ms)
        self.cost_ms: float | None = None  # fit_budget: the timed cost of one end state (ms)
        self.reset()

    def reset(self) -> None:
        """Forget the nominal plan and restart the noise stream (as a new controller would; a
        fitted rollout length is kept, since the budget and the scene are the same)."""
        self._rng = np.random.default_rng(self.settings.seed)
        self._nominal = np.zeros((self.knots, self.scene.num_grippers, 6))
        self._calls = 0
        self.last_samples = 0

    @property
    def rollout_steps(self) -> int:
        """Control steps per candidate rollout (the lookahead), after any fit to the budget."""
        return self.knots * self.substeps

    def _fit(self, saved: dict[str, Any], probe_steps: int = 5) -> None:
        """Time ``probe_steps`` zero-twist control steps from ``saved`` and the cost of the
        state that ends them (medians, ms), restore ``saved``, and shorten the rollouts so that
        two fit in the budget."""
        zero = np.zeros((self.scene.num_grippers, 6))
        step_s, cost_s = [], []
        for _ in range(probe_steps):
            t = time.perf_counter()
            obs = self.scene.step(zero)
            t1 = time.perf_counter()
            self._cost(obs)
            step_s.append(t1 - t)
            cost_s.append(time.perf_counter() - t1)
        self.scene.load_state(saved)
        self.step_ms = float(np.median(step_s)) * 1e3
        self.cost_ms = float(np.median(cost_s)) * 1e3
        per_rollout = self.settings.budget_ms / 2.0 - self.cost_ms
        steps = int(per_rollout / max(self.step_ms, 1e-9))
        self.knots, self.substeps = fitted_rollout(self.knots, self.substeps, steps)
        self._nominal = np.zeros((self.knots, self.scene.num_grippers, 6))  # of the new length
        self._fitted = True

    def _cost(self, obs: Any) -> float:
        err = float(self.task.error(obs.points))
        gamma = float(obs.health.stretch_ratio)
        excess = max(gamma - float(self.scene.gamma_s), 0.0)
        return err + self.settings.stretch_weight * excess**2

    def _rollout(self, plan: np.ndarray) -> float:
        obs = None
        for knot in plan:
            cmd = _clip_ball(knot, self.radius)
            for _ in range(self.substeps):
                obs = self.scene.step(cmd)
        assert obs is not None
        return self._cost(obs)

    def __call__(
        self, state: Any, desired: Any = None, weights: Any = None, obs: Any = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        s = self.settings
        saved = self.scene.save_state()
        if not self._fitted:
            self._fit(saved)  # once, before the first call's budget starts
        t0 = time.perf_counter()
        best_plan, best_cost = self._nominal, np.inf
        start_cost = np.nan
        n = 0
        try:
            while n < s.max_samples + 1:
                if n == 0:
                    plan = self._nominal
                else:
                    noise = self._rng.normal(size=self._nominal.shape) * s.sigma * self.radius
                    plan = _clip_ball(self._nominal + noise, self.radius)
                cost = self._rollout(plan)
                self.scene.load_state(saved)
                if n == 0:
                    start_cost = cost
                if cost < best_cost:
                    best_plan, best_cost = plan, cost
                n += 1
                # After the two that are always rolled out, another only if it is expected to
                # end within the budget (by the mean time of this call's rollouts so far).
                elapsed = (time.perf_counter() - t0) * 1e3
                if n >= 2 and elapsed * (n + 1) / n > s.budget_ms:
                    break
        except BaseException:
            # Each rollout above is undone right after it; only an interrupted one is not.
            self.scene.load_state(saved)
            raise
        self.last_samples = n
        cmd = _clip_ball(best_plan[0], self.radius)
        self._calls += 1
        # Shift by one control step: drop a knot once every `substeps` calls.
        self._nominal = best_plan.copy()
        if self._calls % self.substeps == 0:
            self._nominal = np.concatenate([best_plan[1:], best_plan[-1:]])
        return cmd, {
            "status": 0,
            "iterations": n,
            "model_evals": n * self.rollout_steps,
            "objective_start": float(start_cost),
            "objective_end": float(best_cost),
            "iteration_cap": n >= s.max_samples + 1,
            "stretching_active": False,
        }
