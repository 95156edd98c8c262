"""Task error against compute per call: the horizon controller against predictive sampling with
MuJoCo rollouts, in closed loop on the two task scenes.

    python benchmarks/horizon_vs_sim.py --out FILE.json [--quick] [--tasks ...]
        [--iterations 5 10 20] [--factors 1 2 4]

Per task (the task experiment's scene, duration and settled start; free grippers, the paper's
parameters, float64 as the experiments run): the horizon controller with each number of Adam
iterations per call (the default settings otherwise; its median ms per call is its compute),
then predictive sampling with the simulator
(:class:`~dirigid_jax.sim.predictive.SimSamplingController`) at budgets of ``factor`` times the
median ms per call of the horizon run with the default iterations, its rollouts shortened so
that two fit in each budget (``fit_budget``: the lookahead each budget affords is
``rollout_steps``), and once with the default 20-step rollouts (``sim_long``: at least two per
call, whatever they cost). Every run records its final, minimum and done-step task error, its
gamma maximum and its median and mean ms per call (the first call, with compilation, left out).
A PNG beside the JSON plots final task error against median ms per call.

``--quick``: the experiments' quick scenes and duration, one iteration count and one factor.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

os.environ.setdefault("MUJOCO_GL", "egl")

TASKS = {
    "task-rope-zig": ("rope-matching-zig-path", 5.5),
    "task-cloth-two-cylinders": ("cloth-covering-two-cylinders", 3.5),
}


def _record(log: Any, extra: dict[str, Any]) -> dict[str, Any]:
    from dirigid_jax.experiments.closed_loop import controller_summary

    err = np.asarray(log.task_error)
    summary = controller_summary(log)
    return {
        **extra,
        "ms_per_call_median": summary["ms_per_call_median"],
        "ms_per_call_mean": summary["ms_per_call_mean"],
        "final_error": float(err[-1]),
        "min_error": float(err.min()),
        "done_step": log.meta.get("done_step"),
        "gamma_max": float(np.max(log.gamma)),
    }


def run_task(name: str, quick: bool, iterations: list[int], factors: list[float]) -> dict:
    from dirigid_jax.experiments.closed_loop import QUICK_SECONDS
    from dirigid_jax.experiments.common import scene_for
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.horizon import HorizonController, HorizonSettings
    from dirigid_jax.loop import paper_controller, run_closed_loop
    from dirigid_jax.sim.predictive import SimSamplingController, SimSamplingSettings

    scene_name, seconds = TASKS[name]
    scene = scene_for(scene_name, quick, False)
    task = paper_task(scene)
    steps = round((QUICK_SECONDS if quick else seconds) / scene.dt)
    base = paper_controller("new", scene).controller  # type: ignore[attr-defined]
    radius = base.spec.settings.radius
    default_iterations = HorizonSettings().iterations
    out: dict[str, Any] = {"scene": scene_name, "steps": steps, "horizon": [], "sim": []}
    budget = None
    for k in iterations:
        ctrl = HorizonController(base, task, HorizonSettings(iterations=k))
        log = run_closed_loop(scene, ctrl, steps, task=task, progress=False)
        rec = _record(log, {"iterations": k})
        out["horizon"].append(rec)
        print(f"{name} horizon iterations {k}: {rec}", flush=True)
        if k == default_iterations or budget is None:
            budget = rec["ms_per_call_median"]
    assert budget is not None
    out["budget_ms"] = budget
    runs = [(f, True) for f in factors] + [(1.0, False)]
    for f, fit in runs:
        settings = SimSamplingSettings(budget_ms=f * budget, fit_budget=fit)
        ctrl = SimSamplingController(scene, task, settings, radius)
        log = run_closed_loop(scene, ctrl, steps, task=task, progress=False)
        rec = _record(
            log,
            {
                "factor": f,
                "fit_budget": fit,
                "budget_ms": f * budget,
                "rollout_steps": ctrl.rollout_steps,
                "rollouts_per_call": float(np.mean(np.asarray(log.iterations)[1:])),
                "step_ms": ctrl.step_ms,
            },
        )
        if fit:
            out["sim"].append(rec)
        else:
            out["sim_long"] = rec
        print(f"{name} sim factor {f} fit {fit}: {rec}", flush=True)
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = result["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(5.5 * len(tasks), 3.8), squeeze=False)
    for ax, (name, r) in zip(axes[0], tasks.items(), strict=True):
        for runs, style, label, tag in (
            (r["horizon"], "g-o", "horizon", lambda x: f"{x['iterations']} it"),
            (r["sim"], "m-s", "sampling-sim (fitted)", lambda x: f"{x['rollout_steps']} st"),
        ):
            xs = [x["ms_per_call_median"] for x in runs]
            ys = [x["final_error"] for x in runs]
            ax.plot(xs, ys, style, label=label)
            for x, px, py in zip(runs, xs, ys, strict=True):
                ax.annotate(tag(x), (px, py))
        lg = r["sim_long"]
        ax.plot([lg["ms_per_call_median"]], [lg["final_error"]], "c^", label="sampling-sim-long")
        ax.set_xscale("log")
        ax.set_xlabel("median ms per call")
        ax.set_ylabel("final task error (m)")
        ax.set_title(name)
        ax.legend(fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON (a PNG is written beside it)")
    ap.add_argument("--quick", action="store_true", help="quick scenes and runs, one point each")
    ap.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    ap.add_argument(
        "--iterations",
        nargs="+",
        type=int,
        default=[5, 10, 20],
        help="Adam iterations per horizon call (default: 5 10 20)",
    )
    ap.add_argument(
        "--factors",
        nargs="+",
        type=float,
        default=[1.0, 2.0, 4.0],
        help="sampling budgets as multiples of the default horizon's ms per call (1 2 4)",
    )
    args = ap.parse_args(argv)
    import jax

    # As the experiments run (`dirigid experiment`): float64 states, scenes and controllers.
    jax.config.update("jax_enable_x64", True)
    if any(k < 1 for k in args.iterations):
        ap.error("--iterations: expected integers >= 1")
    if any(not np.isfinite(f) or f <= 0 for f in args.factors):
        ap.error("--factors: expected finite numbers > 0")
    iterations = [10] if args.quick else sorted(set(args.iterations))
    factors = [1.0] if args.quick else sorted(set(args.factors))
    result: dict[str, Any] = {
        "benchmark": "horizon_vs_sim",
        "machine": _timing.machine(),
        "quick": args.quick,
        "x64": bool(jax.config.read("jax_enable_x64")),
        "tasks": {n: run_task(n, args.quick, iterations, factors) for n in args.tasks},
    }
    _timing.write_json(args.out, result)
    plot(result, Path(args.out).with_suffix(".png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
