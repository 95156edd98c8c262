"""Computation time (Tables I and II), side by side in one run.

* Controller ms per call and model evaluations per call, both controllers, in the four task
  scenes, from closed-loop runs (1.5 s each; 0.3 s with ``quick``).
* Model ms per evaluation (one jitted prediction of the new model with the obstacle projection,
  blocked on its result) against the simulator's ms per prediction (one 0.01 s control step of
  MuJoCo from a saved state -- the truth's answer to "where do the points go").
* The paper's Table I and II figures alongside, with our ratios to them.
* Beyond the paper: the horizon controller's ms per replanning call (it replans at every
  executed control step) in the same scenes.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from dirigid_jax.experiments.closed_loop import controller_summary
from dirigid_jax.experiments.common import (
    PAPER_TABLE_I_S,
    PAPER_TABLE_II_MS,
    Output,
    plt,
    scene_for,
)
from dirigid_jax.experiments.paper_tasks import TASK_SCENES, paper_task
from dirigid_jax.loop import paper_controller, run_closed_loop
from dirigid_jax.models import DirectionalRigidity, predict

__all__ = ["run_timing"]


def _median_ms(fn: Any, repeats: int) -> float:
    for _ in range(3):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _scene_row(name: str, quick: bool, arms: bool, progress: bool) -> dict[str, Any]:
    scene = scene_for(name, quick, arms)
    task = paper_task(scene)
    seconds = 0.3 if quick else 1.5
    row: dict[str, Any] = {"points": scene.num_points}
    for kind in ("new", "benchmark"):
        log = run_closed_loop(
            scene,
            paper_controller(kind, scene),
            round(seconds / scene.dt),
            task=task,
            progress=progress,
        )
        row[kind] = controller_summary(log)
    # The horizon controller: ms per replanning call (= per executed control step: it
    # replans every step), in the same closed loop.
    from dirigid_jax.horizon import HorizonController, HorizonSettings

    base = paper_controller("new", scene)
    hz = HorizonController(base.controller, task, HorizonSettings())  # type: ignore[attr-defined]
    log = run_closed_loop(scene, hz, round(seconds / scene.dt), task=task, progress=progress)
    row["horizon"] = controller_summary(log)
    row["horizon"]["settings"] = {
        "horizon": hz.settings.horizon,
        "substeps": hz.settings.substeps,
        "iterations": hz.settings.iterations,
        "num_samples": hz.settings.num_samples,
        "precision": hz.settings.precision,
    }
    state = scene.object_state(scene.reset())
    obj = scene.deformable_object()
    twist = np.zeros((scene.num_grippers, 6))
    twist[:, 0] = 0.05
    params = DirectionalRigidity(4.0, 10.0, 20.0)
    obstacles = scene.model_obstacles
    row["model_ms_per_eval"] = _median_ms(
        lambda: predict(params, obj, state, twist, obstacles, scene.dt), 50 if quick else 300
    )
    saved = scene.save_state()

    def sim_once() -> None:
        scene.load_state(saved)
        scene.step(twist)

    row["sim_ms_per_prediction"] = _median_ms(sim_once, 10 if quick else 50)
    row["sim_over_model"] = row["sim_ms_per_prediction"] / row["model_ms_per_eval"]
    paper1, paper2 = PAPER_TABLE_I_S[name], PAPER_TABLE_II_MS[name]
    row["paper"] = {"table_i_s": paper1, "table_ii_ms": paper2}
    row["ratios_to_paper"] = {
        "new_controller": row["new"]["ms_per_call_mean"] / (paper1["new"] * 1e3),
        "benchmark_controller": row["benchmark"]["ms_per_call_mean"] / (paper1["benchmark"] * 1e3),
        "model_eval": row["model_ms_per_eval"] / paper2["new_model"],
        "simulator": row["sim_ms_per_prediction"] / paper2["bullet"],
        "evals_per_call": row["new"]["model_evals_per_call"] / paper2["evals_per_call"],
    }
    return row


def run_timing(
    out_dir: str,
    quick: bool = False,
    arms: bool = False,
    progress: bool = True,
    params: str | None = None,
) -> dict[str, Any]:
    """Run ``timing``: timing.json and timing.png (``params`` is accepted for a uniform CLI;
    the timings use the paper's parameters)."""
    out = Output(out_dir, "timing")
    result: dict[str, Any] = {
        "quick": quick,
        "arms": arms,
        "scenes": {name: _scene_row(name, quick, arms, progress) for name in TASK_SCENES},
    }
    pyplot = plt()
    fig, ax = pyplot.subplots(figsize=(7, 3.5))
    names = list(result["scenes"])
    x = np.arange(len(names))
    for off, key, label in (
        (-0.2, "model_ms_per_eval", "model (ours)"),
        (0.2, "sim_ms_per_prediction", "MuJoCo (ours)"),
    ):
        ax.bar(x + off, [result["scenes"][n][key] for n in names], 0.4, label=label)
    ax.set_yscale("log")
    ax.set_xticks(x, [n.replace("-", "\n", 1) for n in names], fontsize=7)
    ax.set_ylabel("ms per prediction")
    ax.legend()
    out.figure(fig, "")
    out.json(result)
    return result
