"""The closed-loop experiments: stretching avoidance (Fig. 7) and task performance (Fig. 8 and 9).

* ``stretch-rope`` (rope-wrapping-cylinder) and ``stretch-cloth`` (cloth-passing-single-pole with
  s_s = 0.4, 0.6, 0.8): the stretch ratio gamma against time for both controllers under the
  Dijkstra-field task, whose desired motion would tear the object; the first step above the
  scene's tear ratio is recorded (MuJoCo does not tear).
* ``task-rope-zig`` (rope-matching-zig-path) and ``task-cloth-two-cylinders``: task error against
  time, final error, done or not, start and end images and an MP4 per controller; and what no
  object state can beat (``error_floor``): along the cover points' principal axis u, the least
  task error of any state spanning at most the start's extent along u, and at most
  ``(gamma_s + 0.02) * max rest distance`` (every state whose stretch ratio stays within the
  horizon targets' limit), by :meth:`~dirigid_jax.tasks.Task.error_floor`; per controller the
  bound at its final state (:meth:`~dirigid_jax.tasks.Task.error_bound`) and its extent.

The task experiments also run controllers beyond the paper: ``horizon``
(:class:`~dirigid_jax.horizon.HorizonController`, receding-horizon gradient planning through the
model) and predictive sampling with MuJoCo rollouts
(:class:`~dirigid_jax.sim.predictive.SimSamplingController`) at a wall-clock budget per call of
the horizon controller's median ms per call measured in the same run: ``sampling-sim`` with its
rollouts shortened so that two fit in that budget (equal compute per call; the lookahead it could
afford is recorded as ``rollout_steps``), and ``sampling-sim-long`` with the default rollouts of
20 control steps, at least two per call whatever they cost (more compute than the horizon
controller; its ms per call says how much). Horizon settings: the
:class:`~dirigid_jax.horizon.HorizonSettings` defaults (recorded in the JSON).

Durations: the authors' time limits for the task experiments (5.5 s and 3.5 s); 10 s for the rope
and 20 s (its time limit) for the cloth stretching runs. ``quick`` shortens every run.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dirigid_jax.experiments.common import FrameGrabber, Output, load_params, plt, scene_for, series
from dirigid_jax.experiments.paper_tasks import paper_task
from dirigid_jax.logs import Log
from dirigid_jax.loop import paper_controller, run_closed_loop

__all__ = ["TASK_CONTROLLERS", "controller_summary", "error_floors", "run_stretch", "run_task"]

TASK_CONTROLLERS = ("new", "benchmark", "horizon", "sampling-sim", "sampling-sim-long")
COLOURS = {
    "new": "b",
    "benchmark": "r",
    "horizon": "g",
    "sampling-sim": "m",
    "sampling-sim-long": "c",
}

STRETCH = {
    "stretch-rope": ("rope-wrapping-cylinder", 10.0, (None,)),
    "stretch-cloth": ("cloth-passing-single-pole", 20.0, (None, 0.6, 0.8)),
}
TASKS = {
    "task-rope-zig": ("rope-matching-zig-path", 5.5),
    "task-cloth-two-cylinders": ("cloth-covering-two-cylinders", 3.5),
}
QUICK_SECONDS = 0.6


def controller_summary(log: Log) -> dict[str, Any]:
    """Per-call controller figures from a closed-loop log (for the timing experiment). The first
    call includes compilation: it is reported apart and left out of the statistics."""
    wall_all = np.asarray(log.wall_ms, dtype=float)
    wall = wall_all[1:] if wall_all.size > 1 else wall_all
    evals = np.asarray(log.model_evals, dtype=float)
    return {
        "first_call_ms": float(wall_all[0]) if wall_all.size else None,
        "ms_per_call_median": float(np.median(wall)),
        "ms_per_call_mean": float(np.mean(wall)),
        "ms_per_call_p90": float(np.percentile(wall, 90)),
        "model_evals_per_call": float(np.nanmean(evals)),
        "iteration_cap_fraction": float(np.mean(np.asarray(log.iteration_cap, dtype=float))),
        "status_counts": {
            int(s): int(c) for s, c in zip(*np.unique(log.status, return_counts=True), strict=True)
        },
    }


def _gamma_summary(log: Log, tear_ratio: float) -> dict[str, Any]:
    g = np.asarray(log.gamma)
    above = np.flatnonzero(g > tear_ratio)
    return {
        "gamma_s": float(log.gamma_s),
        "tear_ratio": tear_ratio,
        "gamma_max": float(g.max()),
        "gamma_final": float(g[-1]),
        "steps_above_gamma_s": int(np.sum(g > float(log.gamma_s))),
        "tear_step": int(above[0]) if above.size else None,
        "series": series(g, log.dt),
        "controller": controller_summary(log),
    }


def run_stretch(
    name: str,
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``stretch-rope`` or ``stretch-cloth``: NAME.json, NAME.png, NAME-CONTROLLER.npz."""
    scene_name, seconds, s_values = STRETCH[name]
    out = Output(out_dir, name)
    scene = scene_for(scene_name, quick, arms)
    task = paper_task(scene)
    steps = round((QUICK_SECONDS if quick else seconds) / scene.dt)
    result: dict[str, Any] = {
        "scene": scene.name,
        "arms": arms,
        "quick": quick,
        "seconds": steps * scene.dt,
    }
    runs = [("benchmark", None)] + [("new", s) for s in s_values]
    for kind, s_s in runs:
        p = load_params(params, kind)
        ctrl = paper_controller(kind, scene, params=p, s_s=s_s)
        log = run_closed_loop(scene, ctrl, steps, task=task, progress=progress)
        key = "benchmark" if kind == "benchmark" else ("new" if s_s is None else f"new_s{s_s:g}")
        out.log(log, f"-{key}")
        result[key] = _gamma_summary(log, scene.tear_ratio)
        result[key]["s_s"] = scene.s_s if s_s is None else s_s
        result[key]["task_error_final"] = float(log.task_error[-1])
    pyplot = plt()
    fig, ax = pyplot.subplots(figsize=(7, 3.5))
    colours = {"benchmark": "r", "new": "b", "new_s0.6": "g", "new_s0.8": "orange"}
    for key, c in colours.items():
        if key in result:
            s = result[key]["series"]
            label = "benchmark" if key == "benchmark" else f"new, s_s = {result[key]['s_s']:g}"
            ax.plot(s["t"], s["v"], color=c, lw=1, label=label)
    ax.axhline(scene.gamma_s, color="0.5", ls="--", lw=0.8, label="gamma_s")
    ax.axhline(scene.tear_ratio, color="0.3", ls=":", lw=0.8, label="tear ratio")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("stretch ratio gamma")
    ax.set_title(f"{name} ({scene.name})")
    ax.legend(fontsize=8)
    out.figure(fig, "")
    out.json(result)
    return result


def error_floors(task: Any, start_points: Any, rest_distances: Any, gamma_limit: float) -> dict:
    """The task's error floors along the cover points' principal axis (module docstring)."""
    cover = task.spec.cover - task.spec.cover.mean(axis=0)
    u = np.linalg.svd(cover, full_matrices=False)[2][0]
    u = u * np.sign(u[np.argmax(np.abs(u))])  # the largest component positive: one sign
    start = float(np.ptp(np.asarray(start_points) @ u))
    reach = float(gamma_limit * np.max(rest_distances))
    return {
        "direction": u.tolist(),
        "start_extent": start,
        "at_start_extent": task.error_floor(start, u),
        "gamma_limit": float(gamma_limit),
        "max_extent": reach,
        "at_max_extent": task.error_floor(reach, u),
    }


def _settings_dict(settings: Any) -> dict[str, Any]:
    import dataclasses

    return {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}


def _task_controller(kind: str, scene: Any, task: Any, params: str | None, budget_ms: float) -> Any:
    """One of :data:`TASK_CONTROLLERS` for the scene (fitted parameters from ``params``)."""
    if kind in ("new", "benchmark"):
        return paper_controller(kind, scene, params=load_params(params, kind))
    base = paper_controller("new", scene, params=load_params(params, "new"))
    if kind == "horizon":
        from dirigid_jax.horizon import HorizonController, HorizonSettings

        return HorizonController(base.controller, task, HorizonSettings())  # type: ignore[attr-defined]
    from dirigid_jax.sim.predictive import SimSamplingController, SimSamplingSettings

    radius = base.controller.spec.settings.radius  # type: ignore[attr-defined]
    # sampling-sim: rollouts shortened so that two fit in the budget (equal compute per call);
    # sampling-sim-long: the default rollouts, at least two per call whatever they cost.
    settings = SimSamplingSettings(budget_ms=budget_ms, fit_budget=kind == "sampling-sim")
    return SimSamplingController(scene, task, settings, radius, name=kind)


def run_task(
    name: str,
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
    video: bool = True,
) -> dict[str, Any]:
    """Run ``task-rope-zig`` or ``task-cloth-two-cylinders``: NAME.json, plots, images, logs."""
    scene_name, seconds = TASKS[name]
    out = Output(out_dir, name)
    scene = scene_for(scene_name, quick, arms)
    task = paper_task(scene)
    steps = round((QUICK_SECONDS if quick else seconds) / scene.dt)
    result: dict[str, Any] = {
        "scene": scene.name,
        "arms": arms,
        "quick": quick,
        "seconds": steps * scene.dt,
        "done_threshold": task.spec.done_threshold,
        "gamma_s": scene.gamma_s,
    }
    budget_ms = 100.0
    floors = None
    for kind in TASK_CONTROLLERS:
        ctrl = _task_controller(kind, scene, task, params, budget_ms)
        grab = FrameGrabber(scene, every=5) if video else None
        log = run_closed_loop(scene, ctrl, steps, task=task, on_step=grab, progress=progress)
        out.log(log, f"-{kind}")
        err = np.asarray(log.task_error)
        summary = controller_summary(log)
        points = log.arrays["points"]
        if floors is None:
            floors = error_floors(task, points[0], scene.rest_distances, scene.gamma_s + 0.02)
            result["error_floor"] = floors
        u = np.asarray(floors["direction"])
        if kind == "horizon":
            budget_ms = summary["ms_per_call_median"]
        result[kind] = {
            "done": bool(log.meta.get("done_step") is not None),
            "done_step": log.meta.get("done_step"),
            "initial_error": float(err[0]),
            "final_error": float(err[-1]),
            "min_error": float(err.min()),
            "gamma_max": float(np.max(log.gamma)),
            "final_error_bound": task.error_bound(points[-1], u),
            "final_extent": float(np.ptp(points[-1] @ u)),
            "series": series(err, log.dt),
            "gamma_series": series(log.gamma, log.dt),
            "controller": summary,
            "files": grab.save(out, f"-{kind}") if grab is not None else {},
        }
        if kind.startswith("sampling-sim"):
            result[kind]["budget_ms"] = budget_ms
            result[kind]["rollouts_per_call"] = float(np.mean(np.asarray(log.iterations)[1:]))
            result[kind]["rollout_steps"] = ctrl.rollout_steps
            result[kind]["step_ms"] = ctrl.step_ms
            result[kind]["cost_ms"] = ctrl.cost_ms
        if kind == "horizon":
            result[kind]["settings"] = _settings_dict(ctrl.settings)
            # Calls whose optimised plan was no better than its seed (the optimiser idle).
            start, end = (np.asarray(log.arrays[k]) for k in ("objective_start", "objective_end"))
            result[kind]["unimproved_fraction"] = float(np.mean(end >= start))
    pyplot = plt()
    fig, (ax, ax2) = pyplot.subplots(1, 2, figsize=(12, 3.5))
    for kind in TASK_CONTROLLERS:
        s = result[kind]["series"]
        ax.plot(s["t"], s["v"], color=COLOURS[kind], lw=1, label=kind)
        g = result[kind]["gamma_series"]
        ax2.plot(g["t"], g["v"], color=COLOURS[kind], lw=1, label=kind)
    ax.axhline(task.spec.done_threshold, color="0.5", ls="--", lw=0.8, label="done threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("task error (m)")
    ax.set_title(f"{name} ({scene.name})")
    ax.legend(fontsize=8)
    ax2.axhline(scene.gamma_s, color="0.5", ls="--", lw=0.8, label="gamma_s")
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("stretch ratio gamma")
    ax2.legend(fontsize=8)
    out.figure(fig, "")
    out.json(result)
    return result
