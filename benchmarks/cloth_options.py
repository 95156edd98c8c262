"""Cloth simulation options compared side by side in one run (the table in docs/ground_truth.md).

    python benchmarks/cloth_options.py --out FILE.json [--quick]

Each option builds the paper-resolution (30 x 50) cloth three ways and measures:

* hanging: cloth-passing-single-pole settled at rest -- ms per control step (zero twist), the
  stretch ratio (Eq. 11) and the largest edge strain;
* on the table: cloth-accuracy dragged along the table at 0.1 m/s -- ms per control step, the
  solver's iterations per physics step (and how often it stopped at its cap unconverged), and
  the jitter: the RMS over the unheld points of each step's velocity minus its centred 0.1 s
  mean (a converged, well-resolved drag is smooth; 0.1 m/s is the drag speed itself);
* penetration: the single-pole cloth pulled across its pole (0.2 m/s, 1.5 s) and the 20 x 20
  cloth of cloth-covering-two-cylinders dragged down over its cylinders -- the deepest vertex
  centre inside the model-facing obstacle (the contact surface grown by the vertex radius),
  while the cloth is intact (stretch ratio below the scene's tear ratio); beyond it the
  infinitely strong grippers pull the overstretched cloth through the pole (reported apart);
* at rest: the settled cloth-covering-two-cylinders watched for 3 s with the grippers still --
  the fastest point speed (a settled start stays below a few mm/s; a stick-slip cycle does not),
  and, for the pole pull and the cylinder drag, how often the solver stopped at its cap.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

from dirigid_jax.obstacles import union
from dirigid_jax.sim import Scene, scene_config

# Each option is applied on top of every scene's own settings (the defaults: Newton; impratio 3
# and contact solimp 0.95 0.99 0.001, except the cloth on the table, cloth-accuracy, which keeps
# MuJoCo's default contact: impratio 1, solimp 0.9 0.95 0.001).
MUJOCO_CONTACT = {"impratio": 1.0, "contact_solimp": (0.9, 0.95, 0.001)}
OPTIONS = {
    "membrane E=2e6, the scenes' settings (default)": {},
    "membrane + bending (elastic2d=both)": {"elastic2d": "both"},
    "membrane, 5 ms physics step": {"physics_dt": 0.005},
    "membrane E=1e6": {"young": 1e6},
    "membrane, CG everywhere": {"solver": "CG"},
    "membrane, CG with 200 iterations": {"solver": "CG", "iterations": 200},
    "membrane, CG + MuJoCo's contact everywhere": {"solver": "CG", **MUJOCO_CONTACT},
    "membrane, MuJoCo's contact everywhere": MUJOCO_CONTACT,
    "membrane, impratio 10 everywhere": {"impratio": 10.0},
    "membrane, impratio 3 + solimp 0.95 0.99 everywhere": {
        "impratio": 3.0,
        "contact_solimp": (0.95, 0.99, 0.001),
    },
    "membrane, damping 0.01 s": {"damping": 0.01},
    "edge equality, no elasticity": {"elastic2d": "none", "edge_equality": True},
}


def _scene(name: str, change: dict, resolution: float = 1.0) -> Scene:
    cfg = scene_config(name, resolution=resolution)
    return Scene(dataclasses.replace(cfg, obj=dataclasses.replace(cfg.obj, **change)))


def _median_ms(scene: Scene, twist: np.ndarray, steps: int) -> float:
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        scene.step(twist)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


JITTER_WINDOW = 10  # control steps (0.1 s)
REST_STEPS = 300  # control steps (3 s) the settled two-cylinder cloth is watched at rest


def _at_cap(scene: Scene) -> bool:
    """Whether the last physics step's solver stopped at its iteration cap (unconverged)."""
    return bool(scene.data.solver_niter[0] >= scene.model.opt.iterations)


def _drag(scene: Scene, twist: np.ndarray, steps: int) -> dict:
    """ms per control step, solver iterations and jitter while dragging (see the module doc)."""
    free = ~scene.grasp.any(axis=0)
    points = [scene.observe().points[free]]
    times, iters, capped = [], [], 0
    for _ in range(steps):
        t0 = time.perf_counter()
        obs = scene.step(twist)
        times.append(time.perf_counter() - t0)
        points.append(obs.points[free])
        iters.append(int(scene.data.solver_niter[0]))
        capped += _at_cap(scene)
    v = np.diff(np.array(points), axis=0) / scene.dt
    k = JITTER_WINDOW
    kernel = np.ones(k) / k
    mean = np.apply_along_axis(lambda x: np.convolve(x, kernel, mode="same"), 0, v)
    jitter = (v - mean)[k:-k]
    return {
        "table_ms": float(np.median(times) * 1e3),
        "table_solver_iterations": float(np.median(iters)),
        "table_steps_at_iteration_cap": capped / steps,
        "table_jitter_m_s": float(np.sqrt(np.mean(np.sum(jitter**2, axis=-1)))),
    }


def _depth(scene: Scene) -> Callable[[np.ndarray], float]:
    """The deepest point centre inside the scene's model-facing obstacles (m; < 0: outside)."""
    sdf = jax.jit(jax.vmap(union(*scene.model_obstacles).sdf))
    return lambda points: float(-np.min(np.asarray(sdf(points))))


def measure(change: dict, steps: int) -> dict:
    s = _scene("cloth-passing-single-pole", change)
    obs = s.reset()
    ev = s.edges
    rest = np.linalg.norm(s.rest_positions[ev[:, 0]] - s.rest_positions[ev[:, 1]], axis=1)
    strain = np.linalg.norm(obs.points[ev[:, 0]] - obs.points[ev[:, 1]], axis=1) / rest - 1
    row = {
        "hanging_ms": _median_ms(s, np.zeros((2, 6)), steps),
        "hanging_stretch_ratio": obs.health.stretch_ratio,
        "hanging_max_edge_strain": float(np.abs(strain).max()),
        "settle_s": getattr(s, "settle_time", None),
    }
    s.reset()
    depth = _depth(s)
    pull = np.zeros((2, 6))
    pull[:, 0] = -0.2  # across the pole at x = 0
    deepest, after = -np.inf, -np.inf
    capped = []
    for _ in range(150):
        o = s.step(pull)
        capped.append(_at_cap(s))
        if o.health.stretch_ratio <= s.tear_ratio:
            deepest = max(deepest, depth(o.points))
        else:  # MuJoCo does not tear: an overstretched cloth is pulled through the pole
            after = max(after, depth(o.points))
    row["pole_penetration_m"] = deepest
    row["pole_steps_at_iteration_cap"] = float(np.mean(capped))
    row["pole_penetration_after_tear_m"] = after
    t = _scene("cloth-accuracy", change)
    t.reset()
    drag = np.zeros((2, 6))
    drag[:, 0] = -0.1
    row.update(_drag(t, drag, max(steps, 4 * JITTER_WINDOW)))
    c = _scene("cloth-covering-two-cylinders", change)
    row["cylinders_settle_s"] = getattr(c, "settle_time", None)  # None: loaded from the cache
    c.reset()
    prev = c.observe().points
    rest_speed = 0.0
    for _ in range(REST_STEPS):
        o = c.step(np.zeros((2, 6)))
        rest_speed = max(rest_speed, float(np.abs(o.points - prev).max()) / c.dt)
        prev = o.points
    row["cylinders_rest_max_speed"] = rest_speed
    c.reset()
    depth = _depth(c)
    down = np.zeros((2, 6))
    down[:, 0], down[:, 2] = -0.1, -0.05
    deepest = -np.inf
    capped = []
    for _ in range(100):
        o = c.step(down)
        capped.append(_at_cap(c))
        deepest = max(deepest, depth(o.points))
    row["cylinder_penetration_m"] = deepest
    row["cylinder_steps_at_iteration_cap"] = float(np.mean(capped))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--quick", action="store_true", help="fewer timed steps")
    ap.add_argument(
        "--only", nargs="+", metavar="TEXT", help="only the options whose label contains TEXT"
    )
    args = ap.parse_args(argv)
    # As the experiments run (the CLI's entry point): the obstacles, and so the MuJoCo geoms
    # built from them, in float64.
    jax.config.update("jax_enable_x64", True)
    chosen = {
        label: change
        for label, change in OPTIONS.items()
        if not args.only or any(text in label for text in args.only)
    }
    if not chosen:
        ap.error(f"argument --only: no option label contains {' or '.join(args.only)!r}")
    steps = 10 if args.quick else 40
    rows = []
    for label, change in chosen.items():
        row = {"option": label, "change": change, **measure(change, steps)}
        rows.append(row)
        print(
            f"{label:40s} hanging {row['hanging_ms']:6.1f} ms  table {row['table_ms']:6.1f} ms  "
            f"gamma {row['hanging_stretch_ratio']:.4f}  strain {row['hanging_max_edge_strain']:.2%}  "
            f"pole {row['pole_penetration_m'] * 1000:5.1f} mm (after tear "
            f"{row['pole_penetration_after_tear_m'] * 1000:5.1f})  cyl "
            f"{row['cylinder_penetration_m'] * 1000:5.1f} mm  jitter {row['table_jitter_m_s']:.4f} m/s "
            f"(iterations {row['table_solver_iterations']:.0f}; at the cap: table "
            f"{row['table_steps_at_iteration_cap']:.0%}, pole {row['pole_steps_at_iteration_cap']:.0%}, "
            f"cylinders {row['cylinder_steps_at_iteration_cap']:.0%})  two cylinders at rest: "
            f"max {row['cylinders_rest_max_speed'] * 1000:.2f} mm/s",
            flush=True,
        )
    _timing.write_json(
        args.out, {"benchmark": "cloth_options", "machine": _timing.machine(), "options": rows}
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
