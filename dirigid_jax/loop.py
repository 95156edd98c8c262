"""The closed loop: scene -> sensed points -> desired motion -> controller -> twist -> scene.

:func:`run_closed_loop` runs any controller that follows :class:`LoopController` on a MuJoCo
scene and a task, recording every step into a :class:`~dirigid_jax.logs.Log`; :func:`run_scripted`
runs a scripted twist sequence (the accuracy experiments). :func:`paper_controller` builds the
paper's two controllers for a scene with the paper's parameters.

Per step the log records points, gripper poses, commanded and realised twists, the stretch ratio
gamma, the task error, the controller's info (status, iterations, model evaluations, objective
before and after, whether the iteration cap was reached, whether the stretching cones were on),
its wall time, and the scene's health record. A command faster than the scene accepts is scaled
down to its limits and flagged ``clipped``; nothing a controller returns stops the run.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from dirigid_jax import logs
from dirigid_jax import obstacles as ob
from dirigid_jax.constraints import ConstraintSettings
from dirigid_jax.controllers import BenchmarkController, BenchmarkSettings, NewController
from dirigid_jax.models import DiminishingRigidity, DirectionalRigidity, ObjectState
from dirigid_jax.results import Status
from dirigid_jax.sim.scene import MAX_ANGULAR_SPEED, MAX_LINEAR_SPEED, Observation, Scene
from dirigid_jax.tasks import Task

__all__ = [
    "INFO_KEYS",
    "BenchmarkLoopController",
    "LoopController",
    "NewLoopController",
    "OnlineLoopController",
    "SamplingLoopController",
    "paper_controller",
    "run_closed_loop",
    "run_scripted",
]

INFO_KEYS = (
    "status",
    "iterations",
    "model_evals",
    "objective_start",
    "objective_end",
    "iteration_cap",
    "stretching_active",
)
# The benchmark controller's collision decay beta_c per scene (the authors' launch files).
BENCHMARK_BETA = {
    "rope-wrapping-cylinder": 200.0,
    "rope-matching-zig-path": 200.0,
    "cloth-passing-single-pole": 1000.0,
    "cloth-covering-two-cylinders": 600.0,
}


class LoopController(Protocol):
    """What the closed loop needs of a controller."""

    name: str

    def __call__(
        self, state: ObjectState, desired: np.ndarray, weights: np.ndarray, obs: Observation
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The command (G, 6) for one control step and a dict of scalars for the log."""
        ...


class NewLoopController:
    """The paper's controller in the loop (starts every step at qdot = 0, as in the paper)."""

    def __init__(self, controller: NewController, name: str = "new") -> None:
        self.controller = controller
        self.name = name

    def __call__(
        self, state: ObjectState, desired: np.ndarray, weights: np.ndarray, obs: Observation
    ) -> tuple[np.ndarray, dict[str, Any]]:
        q, info = self.controller(state, desired, weights)
        return np.asarray(q), {k: np.asarray(getattr(info, k)).item() for k in INFO_KEYS}


class SamplingLoopController(NewLoopController):
    """The sampling-plus-gradient controller (:class:`~dirigid_jax.sampling.SamplingController`)
    in the loop: the same call and ``ControlInfo`` record as :class:`NewLoopController`."""

    def __init__(self, controller: Any, name: str = "sampling") -> None:
        super().__init__(controller, name)


class BenchmarkLoopController:
    """The Berenson 2013 benchmark in the loop."""

    def __init__(self, controller: BenchmarkController, name: str = "benchmark") -> None:
        self.controller = controller
        self.name = name

    def __call__(
        self, state: ObjectState, desired: np.ndarray, weights: np.ndarray, obs: Observation
    ) -> tuple[np.ndarray, dict[str, Any]]:
        q, info = self.controller(state, desired, weights)
        return np.asarray(q), {
            "status": int(info.status),
            "iterations": 1,
            "model_evals": 1,
            "objective_start": np.nan,
            "objective_end": np.nan,
            "iteration_cap": False,
            "stretching_active": int(info.stretched_edges) > 0,
        }


class OnlineLoopController:
    """The new controller refitting its model online (:class:`~dirigid_jax.fitting.OnlineFitter`).

    Each call first stores the transition the scene just realised -- the previous state, the
    realised twist, the observed point velocities -- then, every ``every`` steps, runs a few
    warm-started Adam steps on the window of the latest ``window`` transitions and hands the new
    parameters to the controller (a pytree change: no recompilation). The refit counts toward
    the call's wall time. ``history`` records ``(step, parameters)`` after every refit.
    """

    def __init__(
        self,
        inner: NewLoopController,
        dt: float,
        window: int = 50,
        every: int = 10,
        steps: int = 5,
        learning_rate: float = 0.05,
        name: str = "new_online",
    ) -> None:
        from dirigid_jax.fitting import OnlineFitter

        ctrl = inner.controller
        self.inner = inner
        self.name = name
        self.dt = float(dt)
        self.fitter = OnlineFitter(
            ctrl.spec.params,
            ctrl.obj,
            ctrl.spec.obstacles,
            dt,
            window,
            every,
            steps,
            learning_rate,
        )
        self._prev: ObjectState | None = None
        self._step = 0
        self.history: list[tuple[int, dict[str, float]]] = []

    def __call__(
        self, state: ObjectState, desired: np.ndarray, weights: np.ndarray, obs: Observation
    ) -> tuple[np.ndarray, dict[str, Any]]:
        from dirigid_jax.fitting import params_dict

        if self._prev is not None:
            vel = (np.asarray(state.points) - np.asarray(self._prev.points)) / self.dt
            new = self.fitter.add(self._prev, obs.twist, vel)
            if new is not None:
                self.inner.controller = self.inner.controller.replace(params=new)
                self.history.append((self._step, params_dict(new)))
        self._prev = state
        self._step += 1
        return self.inner(state, desired, weights, obs)


def paper_controller(
    kind: str,
    scene: Scene,
    params: Any = None,
    s_s: float | None = None,
    backend: str = "jax",
) -> LoopController:
    """The paper's ``"new"`` or ``"benchmark"`` controller for ``scene`` (paper parameters).

    New: k_g = 4, k_D = 10, k_r = 20, l_c = 0.023 m, s_s = 0.4 (or ``s_s``), the scene's gamma_s,
    dq_max = 2 mm per 10 ms step; the model sees the model-facing obstacles, the grippers keep
    l_c from the contact surfaces. Benchmark: k = 10 (rope) or 14 (cloth), the authors' beta_c.
    ``params`` overrides the model parameters (a fitted :class:`DirectionalRigidity` or
    :class:`DiminishingRigidity`).
    """
    obj = scene.deformable_object()
    if kind == "new":
        settings = ConstraintSettings(
            dt=scene.dt,
            dq_max=0.002,
            l_c=0.023,
            gamma_s=scene.gamma_s,
            s_s=scene.s_s if s_s is None else s_s,
        )
        ctrl = NewController(
            obj,
            scene.stretching_pairs(),
            params=params or DirectionalRigidity(4.0, 10.0, 20.0),
            obstacles=scene.model_obstacles,
            gripper_obstacles=scene.obstacles,
            settings=settings,
            backend=backend,
        )
        return NewLoopController(ctrl, "new" if s_s is None else f"new_s{s_s:g}")
    if kind == "benchmark":
        k = 10.0 if scene.is_rope else 14.0
        bench_settings = BenchmarkSettings(
            dt=scene.dt,
            dq_max=0.002,
            gamma_s=scene.gamma_s,
            beta_c=BENCHMARK_BETA.get(scene.name, 200.0),
        )
        bench = BenchmarkController(
            obj,
            scene.edges,
            scene.rest_positions,
            params=params or DiminishingRigidity(k, k),
            obstacles=scene.obstacles,
            settings=bench_settings,
        )
        return BenchmarkLoopController(bench)
    raise ValueError(f"kind: expected 'new' or 'benchmark', got {kind!r}")


def _clip(twist: np.ndarray) -> tuple[np.ndarray, bool]:
    """Scale each gripper's linear and angular parts down to the scene's limits (separately:
    an excessive spin does not slow the translation); non-finite commands become zero."""
    t = np.asarray(twist, dtype=float).reshape(-1, 6).copy()
    if not np.all(np.isfinite(t)):
        return np.zeros_like(t), True
    clipped = False
    for g in range(len(t)):
        for sl, limit in ((slice(0, 3), MAX_LINEAR_SPEED), (slice(3, 6), MAX_ANGULAR_SPEED)):
            n = float(np.linalg.norm(t[g, sl]))
            if n > limit:
                t[g, sl] *= limit / n * (1 - 1e-9)
                clipped = True
    return t, clipped


class _Recorder:
    """Collects observations and per-step records into the log arrays."""

    def __init__(self, scene: Scene, task: Task | None) -> None:
        self.scene = scene
        self.task = task
        self.obs: dict[str, list[Any]] = {
            k: []
            for k in (
                "points",
                "gripper_pos",
                "gripper_rot",
                "gamma",
                "task_error",
                "grasp_error",
                "gripper_penetration",
                "tear",
                "impossible",
                "warnings",
            )
        }
        self.steps: dict[str, list[Any]] = {
            k: []
            for k in (
                "twist",
                "twist_cmd",
                "wall_ms",
                "clipped",
                *INFO_KEYS,
            )
        }

    def observe(self, o: Observation) -> None:
        h = o.health
        self.obs["points"].append(o.points)
        self.obs["gripper_pos"].append(o.gripper_pos)
        self.obs["gripper_rot"].append(o.gripper_rot)
        self.obs["gamma"].append(h.stretch_ratio)
        self.obs["task_error"].append(self.task.error(o.points) if self.task else np.nan)
        self.obs["grasp_error"].append(h.grasp_error)
        self.obs["gripper_penetration"].append(h.gripper_penetration)
        self.obs["tear"].append(h.tear)
        self.obs["impossible"].append(h.impossible)
        self.obs["warnings"].append(sum(h.warnings.values()))

    def step(
        self, cmd: np.ndarray, o: Observation, wall_ms: float, info: dict[str, Any], clipped: bool
    ) -> None:
        self.steps["twist"].append(o.twist)
        self.steps["twist_cmd"].append(cmd)
        self.steps["wall_ms"].append(wall_ms)
        self.steps["clipped"].append(clipped or o.health.clipped)
        for k in INFO_KEYS:
            self.steps[k].append(info.get(k, np.nan))

    def log(self, meta: dict[str, Any]) -> logs.Log:
        s = self.scene
        arrays = {k: np.asarray(v) for k, v in {**self.obs, **self.steps}.items()}
        g = s.num_grippers
        if arrays["twist"].size == 0:
            arrays["twist"] = np.zeros((0, g, 6))
            arrays["twist_cmd"] = np.zeros((0, g, 6))
        arrays.update(
            rest_distances=np.asarray(s.rest_distances),
            grasp=np.asarray(s.grasp),
            dt=np.asarray(s.dt),
            gamma_s=np.asarray(s.gamma_s),
            s_s=np.asarray(s.s_s),
            dq_max=np.asarray(0.002),
        )
        return logs.Log(
            arrays=arrays,
            obstacles_description=ob.to_description(s.model_obstacles),
            meta={"scene": s.name, "arms": s.arms, "points": s.num_points, **meta},
        )


def _progress(total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, desc=desc, leave=False, unit="step")


def run_closed_loop(
    scene: Scene,
    controller: LoopController,
    steps: int,
    task: Task | None = None,
    desired: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None,
    on_step: Callable[[int, Observation], None] | None = None,
    progress: bool = True,
    stop_when_done: bool = False,
) -> logs.Log:
    """Run ``controller`` for ``steps`` control steps from the scene's settled start.

    The desired motion comes from ``task.desired_motion`` (or ``desired(points)``). ``on_step``
    sees every observation (e.g. to capture video frames). Returns the :class:`Log`.
    """
    if task is None and desired is None:
        raise ValueError("task: give a task or a desired-motion function")
    want = desired or task.desired_motion  # type: ignore[union-attr]
    rec = _Recorder(scene, task)
    obs = scene.reset()
    rec.observe(obs)
    bar = _progress(steps, f"{scene.name} {controller.name}", progress)
    done_at = None
    for k in range(steps):
        state = scene.object_state(obs)
        d, w = want(obs.points)
        t0 = time.perf_counter()
        cmd, info = controller(state, d, w, obs)
        cmd = np.asarray(cmd, dtype=float)  # blocks on the device result
        wall = (time.perf_counter() - t0) * 1e3
        cmd, clipped = _clip(cmd)
        obs = scene.step(cmd)
        rec.observe(obs)
        rec.step(cmd, obs, wall, info, clipped)
        if on_step is not None:
            on_step(k, obs)
        if bar is not None:
            bar.update(1)
            if k % 20 == 0:
                bar.set_postfix(gamma=f"{obs.health.stretch_ratio:.3f}", refresh=False)
        if task is not None and done_at is None and task.done(obs.points):
            done_at = k + 1
            if stop_when_done:
                break
    if bar is not None:
        bar.close()
    log = rec.log({"controller": controller.name, "done_step": done_at})
    return log


def run_scripted(
    scene: Scene,
    twists: np.ndarray,
    on_step: Callable[[int, Observation], None] | None = None,
    progress: bool = True,
    name: str = "scripted",
) -> logs.Log:
    """Execute a scripted twist sequence (T, G, 6) from the settled start; returns the log."""
    twists = np.asarray(twists, dtype=float)
    if twists.ndim != 3 or twists.shape[1:] != (scene.num_grippers, 6):
        raise ValueError(
            f"twists: expected shape (T, G, 6) with G = {scene.num_grippers}, got {twists.shape}"
        )
    rec = _Recorder(scene, None)
    obs = scene.reset()
    rec.observe(obs)
    bar = _progress(len(twists), f"{scene.name} {name}", progress)
    for k, t in enumerate(twists):
        cmd, clipped = _clip(t)
        obs = scene.step(cmd)
        rec.observe(obs)
        rec.step(cmd, obs, 0.0, {"status": int(Status.SOLVED)}, clipped)
        if on_step is not None:
            on_step(k, obs)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return rec.log({"controller": name})
