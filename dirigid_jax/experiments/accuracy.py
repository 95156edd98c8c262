"""Model accuracy (Fig. 4 and 5): pull, turn, pull back; RMS of predicted minus true velocity.

The gripper motion is scripted; at every step both models predict the point velocities from the
pre-step state and the *realised* twist, and are compared with the true velocity
``(p[t+1] - p[t]) / dt`` over the points no gripper holds. Model parameters: the new model with
k_g = 4, k_D = 10, k_r = 10 (the paper's accuracy runs), the benchmark with k = 10 (rope) or 14
(cloth); both see the model-facing obstacles (Eq. 9).

* rope (rope-accuracy): pull away along the rope at 0.05 m/s for 4.5 s, turn the gripper
  180 degrees about the vertical in 0.5 s, then move the opposite way (back toward the rope) from
  5 s to 9.5 s;
* cloth (cloth-accuracy): pull both grippers away along the cloth at 0.1 m/s for 2.3 s, turn
  each 180 degrees about the vertical in 0.63 s, then move the opposite way from 2.93 s (the
  cloth folds onto itself and lies flat again after about 5 s) to 5.5 s.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dirigid_jax.experiments.common import Output, load_params, plt, scene_for, series
from dirigid_jax.logs import Log
from dirigid_jax.loop import run_scripted
from dirigid_jax.models import (
    DeformableObject,
    DiminishingRigidity,
    DirectionalRigidity,
    ObjectState,
    predict_velocities,
)

__all__ = ["PROFILES", "model_errors", "run_accuracy", "script"]

# (pull duration, turn duration, end time, speed m/s) per object.
PROFILES = {
    "rope": (4.5, 0.5, 9.5, 0.05),
    "cloth": (2.3, 0.63, 5.5, 0.1),
}
QUICK = {"rope": (0.6, 0.5, 1.6, 0.05), "cloth": (0.4, 0.63, 1.5, 0.1)}


def script(
    kind: str, num_grippers: int, dt: float, quick: bool = False
) -> tuple[np.ndarray, dict[str, tuple[float, float]]]:
    """The scripted twists (T, G, 6) and the phases {name: (start, end)} in seconds."""
    pull, turn, end, speed = (QUICK if quick else PROFILES)[kind]
    steps = round(end / dt)
    t = np.zeros((steps, num_grippers, 6))
    for k in range(steps):
        time = k * dt
        if time < pull:
            t[k, :, 0] = -speed  # away from the object, along it (the object lies along +x)
        elif time < pull + turn:
            t[k, :, 5] = np.pi / turn  # 180 degrees about the gripper z axis (vertical)
        else:
            t[k, :, 0] = speed  # the opposite direction, back toward the object
    phases = {"pull": (0.0, pull), "turn": (pull, pull + turn), "pull_back": (pull + turn, end)}
    return t, phases


def model_errors(log: Log, params: Any) -> np.ndarray:
    """(T,) RMS over the unheld points of predicted minus true velocity (m/s) for one model."""
    obj = DeformableObject.create(log.rest_distances, log.grasp)
    obstacles = log.obstacles()
    dt = log.dt
    points = jnp.asarray(log.points)
    pos = jnp.asarray(log.gripper_pos)
    rot = jnp.asarray(log.gripper_rot)
    twist = jnp.asarray(log.twist)

    def one(p: Any, x: Any, r: Any, q: Any) -> Any:
        state = ObjectState(points=p, gripper_pos=x, gripper_rot=r)
        return predict_velocities(params, obj, state, q, obstacles, dt)

    pred = np.asarray(jax.jit(jax.vmap(one))(points[:-1], pos[:-1], rot[:-1], twist))
    truth = log.velocities()
    free = ~np.asarray(log.grasp).any(axis=0)
    err = np.linalg.norm(pred - truth, axis=-1)[:, free]
    return np.sqrt(np.mean(err**2, axis=1))


def run_accuracy(
    kind: str,
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    params: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run ``accuracy-rope`` or ``accuracy-cloth``: write NAME.json, NAME.png, NAME.npz."""
    name = f"accuracy-{kind}"
    out = Output(out_dir, name)
    scene = scene_for(f"{kind}-accuracy", quick, arms)
    twists, phases = script(kind, scene.num_grippers, scene.dt, quick)
    log = run_scripted(scene, twists, progress=progress, name="scripted")
    out.log(log)
    k = 10.0 if kind == "rope" else 14.0
    new = load_params(params, "new") or DirectionalRigidity(4.0, 10.0, 10.0)
    bench = DiminishingRigidity(k, k)
    errors = {"new": model_errors(log, new), "benchmark": model_errors(log, bench)}
    truth = log.velocities()
    free = ~np.asarray(log.grasp).any(axis=0)
    errors["truth"] = np.sqrt(np.mean(np.sum(truth[:, free] ** 2, axis=-1), axis=1))
    time = (np.arange(log.num_steps) + 0.5) * log.dt
    result: dict[str, Any] = {
        "phases": {},
        "series": {},
        "scene": scene.name,
        "arms": arms,
        "quick": quick,
        "points": scene.num_points,
    }
    for phase, (a, b) in phases.items():
        sel = (time >= a) & (time < b)
        result["phases"][phase] = {
            m: float(np.sqrt(np.mean(e[sel] ** 2))) if sel.any() else None
            for m, e in errors.items()
        }
        result["phases"][phase]["window_s"] = [a, b]
    for m, e in errors.items():
        result["series"][m] = series(e, log.dt)
    result["health"] = {
        "gamma_max": float(np.max(log.gamma)),
        "grasp_error_max": float(np.max(log.grasp_error)),
        "clipped_steps": int(np.sum(log.clipped)),
    }
    pyplot = plt()
    fig, ax = pyplot.subplots(figsize=(7, 3.5))
    for m, style in (("benchmark", "r-"), ("new", "b-"), ("truth", "k:")):
        ax.plot(time, errors[m], style, label={"truth": "true speed (RMS)"}.get(m, m), lw=1)
    for a, _ in list(phases.values())[1:]:
        ax.axvline(a, color="0.6", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS velocity error (m/s)")
    ax.set_title(f"{name}: pull | turn | pull back")
    ax.legend()
    out.figure(fig, "")
    out.json(result)
    return result
