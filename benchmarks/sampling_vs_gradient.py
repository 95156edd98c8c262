"""The sampling-plus-gradient controller against the pure gradient (new) controller, closed loop.

    python benchmarks/sampling_vs_gradient.py --out FILE.json [--seconds 1.5] [--quick]

In each of the four task scenes (MuJoCo truth, free grippers, the paper's parameters), both
controllers run from the same settled start for the same time: per call the objective reached
(Eq. 1, m/s; the sampling controller's starts from the best of its samples), ms per call (median
after the compiling first call), and the task error over time. Sampling settings: 256 samples,
the best 2 refined by the new controller's projected gradient.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--seconds", type=float, default=1.5, help="closed-loop time per run (s)")
    ap.add_argument("--quick", action="store_true", help="0.3 s runs, 15 x 25 cloths")
    args = ap.parse_args(argv)
    if not args.seconds > 0:
        ap.error(f"--seconds: expected a positive time in seconds, got {args.seconds}")
    jax.config.update("jax_enable_x64", True)
    from dirigid_jax.experiments.closed_loop import controller_summary
    from dirigid_jax.experiments.common import scene_for, series
    from dirigid_jax.experiments.paper_tasks import TASK_SCENES, paper_task
    from dirigid_jax.loop import SamplingLoopController, paper_controller, run_closed_loop
    from dirigid_jax.sampling import SamplingController, SamplingSettings

    seconds = 0.3 if args.quick else args.seconds
    out: dict = {"machine": _timing.machine(), "seconds": seconds, "scenes": {}}
    for name in TASK_SCENES:
        scene = scene_for(name, args.quick, False)
        task = paper_task(scene)
        steps = round(seconds / scene.dt)
        row: dict = {"points": scene.num_points}
        for kind in ("new", "sampling"):
            base = paper_controller("new", scene)
            ctrl = (
                SamplingLoopController(SamplingController(base.controller, SamplingSettings()))
                if kind == "sampling"
                else base
            )
            log = run_closed_loop(scene, ctrl, steps, task=task, progress=False)
            obj_end = np.asarray(log.objective_end, dtype=float)
            row[kind] = {
                "objective_end_median": float(np.nanmedian(obj_end)),
                "objective_start_median": float(np.nanmedian(log.objective_start)),
                "final_error": float(log.task_error[-1]),
                "initial_error": float(log.task_error[0]),
                "gamma_max": float(np.max(log.gamma)),
                "error_series": series(log.task_error, log.dt, every=5),
                "controller": controller_summary(log),
            }
            print(
                f"{name} {kind}: objective {row[kind]['objective_end_median']:.4g} m/s, "
                f"error {row[kind]['initial_error']:.3g} -> {row[kind]['final_error']:.3g}, "
                f"{row[kind]['controller']['ms_per_call_median']:.2f} ms/call",
                flush=True,
            )
        row["ms_ratio_sampling_over_new"] = (
            row["sampling"]["controller"]["ms_per_call_median"]
            / row["new"]["controller"]["ms_per_call_median"]
        )
        out["scenes"][name] = row
    _timing.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
