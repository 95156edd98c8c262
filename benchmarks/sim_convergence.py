"""Time-step convergence of the ground truth: how much the true velocities move with the physics step.

    python benchmarks/sim_convergence.py --out FILE.json [--quick] [--objects rope cloth] [--update]

The accuracy experiment's scripted motion (pull, turn, pull back; ``dirigid_jax.experiments.
accuracy``) is run on its scene (``rope-accuracy``, ``cloth-accuracy``, free grippers) at several
physics steps, each from its own settled start; the finest step is the reference. Per phase the
JSON gives the RMS over the unheld points of each run's true velocity minus the reference's
(per 0.01 s control step, and averaged over 0.1 s windows, which separates vibration from
drift), the true speed, both models' RMS errors on that run (the accuracy experiment's
parameters), the largest stretch ratio and the median ms per control step. The rope's edge
constraint keeps its time constant at two physics steps (MuJoCo's stability floor), as the
default does; every other setting is the scene's.

What it answers: whether a cheaper physics step would do (cost against fidelity), and how
large the truth's own discretisation spread is beside the model errors the accuracy experiment
reports.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

from dirigid_jax.experiments.accuracy import model_errors, script
from dirigid_jax.loop import run_scripted
from dirigid_jax.models import DiminishingRigidity, DirectionalRigidity
from dirigid_jax.sim import scenes
from dirigid_jax.sim.scene import Scene

# Physics steps (s) per object; the scene's default is among them, the first is the reference.
STEPS = {"rope": (0.00125, 0.0025, 0.01 / 3, 0.005), "cloth": (0.0025, 0.005, 0.01)}
WINDOW = 10  # control steps per averaging window (0.1 s)


def scene_at(kind: str, physics_dt: float, quick: bool) -> Scene:
    config = scenes.scene_config(f"{kind}-accuracy", False, 0.5 if quick else 1.0)
    changes: dict[str, Any] = {"physics_dt": physics_dt}
    if kind == "rope":
        changes["edge_solref"] = 2.0 * physics_dt
    return Scene(dataclasses.replace(config, obj=dataclasses.replace(config.obj, **changes)))


def windowed(v: np.ndarray) -> np.ndarray:
    n = len(v) // WINDOW * WINDOW
    return v[:n].reshape(-1, WINDOW, *v.shape[1:]).mean(axis=1)


def rms(d: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(d**2, axis=-1)))) if d.size else float("nan")


def run_object(kind: str, quick: bool) -> dict[str, Any]:
    runs = []
    for physics_dt in STEPS[kind]:
        scene = scene_at(kind, physics_dt, quick)
        scene.reset()
        twists, phases = script(kind, scene.num_grippers, scene.dt, quick)
        t0 = time.perf_counter()
        log = run_scripted(scene, twists, progress=False, name=f"dt={physics_dt}")
        ms = (time.perf_counter() - t0) / len(twists) * 1e3
        k = 10.0 if kind == "rope" else 14.0
        errors = {
            "new": model_errors(log, DirectionalRigidity(4.0, 10.0, 10.0)),
            "benchmark": model_errors(log, DiminishingRigidity(k, k)),
        }
        free = ~np.asarray(log.grasp).any(axis=0)
        runs.append((physics_dt, scene, log.velocities()[:, free], errors, ms, log))
        print(
            f"{kind} physics step {physics_dt * 1e3:.2f} ms: {ms:.2f} ms per control step",
            flush=True,
        )
    ref_v = runs[0][2]
    default_dt = scenes.scene_config(f"{kind}-accuracy", False).obj.physics_dt
    rows = []
    for physics_dt, scene, v, errors, ms, log in runs:
        row: dict[str, Any] = {
            "physics_dt_s": physics_dt,
            "physics_steps_per_control_step": scene.substeps,
            "default": physics_dt == default_dt,
            "ms_per_control_step": ms,
            "gamma_max": float(np.max(log.gamma)),
            "phases": {},
        }
        for phase, (a, b) in phases.items():
            i, j = round(a / log.dt), round(b / log.dt)
            d = v[i:j] - ref_v[i:j]
            row["phases"][phase] = {
                "rms_velocity_difference_to_reference": rms(d),
                "rms_velocity_difference_to_reference_0.1s": rms(windowed(d)),
                "true_speed_rms": rms(v[i:j]),
                "model_rms_error": {
                    m: float(np.sqrt(np.mean(e[i:j] ** 2))) for m, e in errors.items()
                },
            }
        rows.append(row)
        cells = "  ".join(
            f"{p} {r['rms_velocity_difference_to_reference']:.4f}"
            f" ({r['rms_velocity_difference_to_reference_0.1s']:.4f}) new {r['model_rms_error']['new']:.3f}"
            for p, r in row["phases"].items()
        )
        print(
            f"  {physics_dt * 1e3:5.2f} ms  gamma_max {row['gamma_max']:.4f}  {cells}", flush=True
        )
    return {
        "object": kind,
        "scene": runs[0][1].name,
        "points": runs[0][1].num_points,
        "reference_physics_dt_s": STEPS[kind][0],
        "quick": quick,
        "runs": rows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="the accuracy experiment's quick profile and 15 x 25 cloth",
    )
    ap.add_argument(
        "--objects", nargs="+", choices=sorted(STEPS), default=sorted(STEPS), help="objects to run"
    )
    ap.add_argument(
        "--update",
        action="store_true",
        help="keep the other objects' rows of an existing --out file (each row says when it ran)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)  # as the experiments run: float64 obstacle geometry
    kept = []
    if args.update and Path(args.out).exists():
        try:
            old = json.loads(Path(args.out).read_text())
            prior = old["objects"]
        except (ValueError, KeyError, TypeError):
            ap.error(f"argument --update: {args.out} is not a sim_convergence JSON file")
        kept = [o for o in prior if o.get("object") not in args.objects]
        for o in kept:
            o.setdefault("ran", "an earlier run of this file")
    ran = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    new = [run_object(kind, args.quick) for kind in sorted(args.objects, reverse=True)]
    for o in new:
        o["ran"] = ran
    payload = {
        "benchmark": "sim_convergence",
        "machine": _timing.machine(),
        "window_control_steps": WINDOW,
        "objects": sorted(kept + new, key=lambda o: o["object"], reverse=True),
    }
    _timing.write_json(args.out, payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
