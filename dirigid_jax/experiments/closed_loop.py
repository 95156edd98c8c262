"""The closed-loop experiments: stretching avoidance (Fig. 7) and task performance (Fig. 8 and 9).

* ``stretch-rope`` (rope-wrapping-cylinder) and ``stretch-cloth`` (cloth-passing-single-pole with
  s_s = 0.4, 0.6, 0.8): the stretch ratio gamma against time for both controllers under the
  Dijkstra-field task, whose desired motion would tear the object; the first step above the
  scene's tear ratio is recorded (MuJoCo does not tear).
* ``task-rope-zig`` (rope-matching-zig-path) and ``task-cloth-two-cylinders``: task error against
  time, final error, done or not, start and end images and an MP4 per controller.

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

__all__ = ["controller_summary", "run_stretch", "run_task"]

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
    }
    for kind in ("new", "benchmark"):
        ctrl = paper_controller(kind, scene, params=load_params(params, kind))
        grab = FrameGrabber(scene, every=5) if video else None
        log = run_closed_loop(scene, ctrl, steps, task=task, on_step=grab, progress=progress)
        out.log(log, f"-{kind}")
        err = np.asarray(log.task_error)
        result[kind] = {
            "done": bool(log.meta.get("done_step") is not None),
            "done_step": log.meta.get("done_step"),
            "initial_error": float(err[0]),
            "final_error": float(err[-1]),
            "min_error": float(err.min()),
            "gamma_max": float(np.max(log.gamma)),
            "series": series(err, log.dt),
            "controller": controller_summary(log),
            "files": grab.save(out, f"-{kind}") if grab is not None else {},
        }
    pyplot = plt()
    fig, ax = pyplot.subplots(figsize=(7, 3.5))
    for kind, c in (("benchmark", "r"), ("new", "b")):
        s = result[kind]["series"]
        ax.plot(s["t"], s["v"], color=c, lw=1, label=kind)
    ax.axhline(task.spec.done_threshold, color="0.5", ls="--", lw=0.8, label="done threshold")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("task error (m)")
    ax.set_title(f"{name} ({scene.name})")
    ax.legend()
    out.figure(fig, "")
    out.json(result)
    return result
