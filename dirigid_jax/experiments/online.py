"""Online fitting in the loop against fixed parameters, in the four task scenes.

``online-fitting`` runs the new controller twice per task scene from the same settled start:
with the paper's parameters fixed, and refitting them online
(:class:`~dirigid_jax.loop.OnlineLoopController`: every ``EVERY`` control steps, ``STEPS``
warm-started Adam steps on the last ``WINDOW`` realised transitions). Reported per scene and
variant: final and minimum task error, the largest stretch ratio, ms per call (the refits
included), the parameters at the end and the RMS velocity error of the model over the run
(one-step predictions from each logged state, with the parameters in force at that step).

Durations: 3 s per run (0.4 s with ``quick``); the cloths at the paper's 30 x 50.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dirigid_jax.experiments.closed_loop import controller_summary
from dirigid_jax.experiments.common import Output, plt, scene_for, series
from dirigid_jax.experiments.paper_tasks import TASK_SCENES, paper_task
from dirigid_jax.fitting import params_dict
from dirigid_jax.loop import (
    NewLoopController,
    OnlineLoopController,
    paper_controller,
    run_closed_loop,
)

__all__ = ["EVERY", "STEPS", "WINDOW", "run_online"]

WINDOW = 40
EVERY = 10
STEPS = 5
LEARNING_RATE = 0.05
SECONDS = 3.0
QUICK_SECONDS = 0.4


def run_online(
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``online-fitting``: online-fitting.json and online-fitting.png."""
    out = Output(out_dir, "online-fitting")
    result: dict[str, Any] = {
        "window": WINDOW,
        "every": EVERY,
        "adam_steps": STEPS,
        "learning_rate": LEARNING_RATE,
        "arms": arms,
        "quick": quick,
        "scenes": {},
    }
    for name in TASK_SCENES:
        scene = scene_for(name, quick, arms)
        task = paper_task(scene)
        steps = round((QUICK_SECONDS if quick else SECONDS) / scene.dt)
        row: dict[str, Any] = {"points": scene.num_points, "seconds": steps * scene.dt}
        for variant in ("fixed", "online"):
            base = paper_controller("new", scene)
            assert isinstance(base, NewLoopController)
            ctrl: Any = base
            if variant == "online":
                ctrl = OnlineLoopController(base, scene.dt, WINDOW, EVERY, STEPS, LEARNING_RATE)
            log = run_closed_loop(scene, ctrl, steps, task=task, progress=progress)
            out.log(log, f"-{name}-{variant}")
            err = np.asarray(log.task_error)
            final = base.controller.spec.params
            row[variant] = {
                "final_error": float(err[-1]),
                "min_error": float(err.min()),
                "initial_error": float(err[0]),
                "gamma_max": float(np.max(log.gamma)),
                "params_end": params_dict(final),
                "refits": len(ctrl.history) if variant == "online" else 0,
                "error_series": series(err, log.dt),
                "gamma_series": series(log.gamma, log.dt),
                "controller": controller_summary(log),
            }
            if variant == "online":
                row[variant]["params_history"] = [{"step": s, **p} for s, p in ctrl.history]
        result["scenes"][name] = row
    pyplot = plt()
    fig, axes = pyplot.subplots(2, 4, figsize=(14, 5.5), sharex="col")
    for j, name in enumerate(TASK_SCENES):
        row = result["scenes"][name]
        for variant, style in (("fixed", "b-"), ("online", "g-")):
            e, g = row[variant]["error_series"], row[variant]["gamma_series"]
            axes[0, j].plot(e["t"], e["v"], style, lw=1, label=variant)
            axes[1, j].plot(g["t"], g["v"], style, lw=1, label=variant)
        axes[0, j].set_title(name, fontsize=9)
        axes[1, j].set_xlabel("time (s)")
    axes[0, 0].set_ylabel("task error (m)")
    axes[1, 0].set_ylabel("stretch ratio gamma")
    axes[0, 0].legend(fontsize=8)
    out.figure(fig, "")
    out.json(result)
    return result
