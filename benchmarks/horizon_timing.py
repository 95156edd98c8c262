"""Horizon controller: ms per replanning call against horizon, samples and iterations.

    python benchmarks/horizon_timing.py --out FILE.json [--quick]

From the settled start of the two task scenes the horizon controller is meant for (rope
matching the zig path, cloth covering two cylinders), one replanning call -- task cost built on
the host, seeds scored, Adam iterations through the rollout, the first step projected onto C --
is timed (median of repeated calls after the compiling first one, blocked on the command), for
the default settings and variants of one setting each. Planning precision: float32 (the
default) and float64 for the defaults. ``rolled`` keeps the rollout's loop rolled, which the
default ``unroll`` does on the CPU only (there the two are the same program); ``dykstra`` runs
the defaults with the projection backend ``"dykstra"`` (no host callback in the plan). For the
defaults the row also gives ``plan_only_ms_median``: the compiled plan alone
(:func:`dirigid_jax.horizon.plan` on device-resident inputs, compiled as the controller's call
is), so that the call's host share (packing, transfers, the candidate search) is the difference
``ms_per_call_median - plan_only_ms_median``. Per scene
the JSON also gives the host-side work of one call, which every variant pays: the task's
candidate search (``host_candidates_ms``, :func:`dirigid_jax.horizon.task_candidates`), and
what building a whole task cost from scratch costs (``task_cost_build_ms``,
:func:`~dirigid_jax.horizon.make_task_cost`: the candidates and its constant arrays, which a
controller builds once; result files written before the split name it ``host_task_cost_ms``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

os.environ.setdefault("MUJOCO_GL", "egl")

SCENES = ("rope-matching-zig-path", "cloth-covering-two-cylinders")
VARIANTS = {
    "default": {},
    "float64": {"precision": "float64"},
    "horizon_20": {"horizon": 20},
    "samples_64": {"num_samples": 64},
    "iterations_25": {"iterations": 25},
    "horizon_5": {"horizon": 5},
    "rolled": {"unroll": 1},  # the rollout's loop rolled (the default unrolls it on a GPU)
    # Default settings with the controller's projection backend "dykstra" (no host callback).
    "dykstra": {"backend": "dykstra"},
}


def _plan_only_ms(ctrl, task, state, settings, repeats: int = 9) -> float:  # type: ignore[no-untyped-def]
    """Median ms of :func:`dirigid_jax.horizon.plan` alone at ``state``: its inputs already on
    the device in the plan's dtype (the task cost as the controller builds it), compiled with
    the CPU options where the controller's call is."""
    from dirigid_jax import _compile
    from dirigid_jax.horizon import make_task_cost, plan
    from dirigid_jax.tasks import field_grid

    dtype = jnp.float32 if settings.precision == "float32" else jnp.float64
    st = type(state)(
        points=jnp.asarray(state.points, dtype),
        gripper_pos=jnp.asarray(state.gripper_pos, dtype),
        gripper_rot=jnp.asarray(state.gripper_rot, dtype),
    )
    grid = jnp.asarray(field_grid(task, fill="extend"))
    tc = make_task_cost(task, st.points, settings.candidates, settings.temperature, grid)
    warm = jnp.zeros((settings.horizon, st.gripper_pos.shape[0], 6), dtype)
    key = jax.random.PRNGKey(0)
    options = _compile.CPU_COMPILE_OPTIONS if _compile.cpu_options_apply() else None
    fn = jax.jit(plan, static_argnames=("settings",), compiler_options=options)
    return _timing.median_seconds(lambda: fn(ctrl.spec, settings, tc, st, warm, key), repeats) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="defaults only, 3 repeats")
    ap.add_argument(
        "--variants",
        nargs="+",
        choices=list(VARIANTS),
        default=list(VARIANTS),
        help="which settings to time (default: all)",
    )
    ap.add_argument(
        "--scenes",
        nargs="+",
        choices=list(SCENES),
        default=list(SCENES),
        help="which task scenes to time (default: both)",
    )
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.horizon import (
        HorizonController,
        HorizonSettings,
        make_task_cost,
        task_candidates,
    )
    from dirigid_jax.loop import paper_controller
    from dirigid_jax.sim import make_scene
    from dirigid_jax.tasks import field_grid

    out: dict = {"machine": _timing.machine(), "scenes": {}}
    for name in args.scenes:
        scene = make_scene(name)
        task = paper_task(scene)
        state = scene.object_state(scene.reset())
        base = paper_controller("new", scene).controller  # type: ignore[attr-defined]
        rows = {}
        for label, change in VARIANTS.items():
            if label not in args.variants or (args.quick and label != "default"):
                continue
            change = dict(change)
            backend = change.pop("backend", None)  # a controller change, not a setting
            settings = dataclasses.replace(HorizonSettings(), **change)
            ctrl = base if backend is None else base.replace(backend=backend)
            h = HorizonController(ctrl, task, settings)
            t0 = time.perf_counter()
            h(state)
            first = time.perf_counter() - t0
            times = []
            for _ in range(3 if args.quick else 10):
                t0 = time.perf_counter()
                h(state)
                times.append(time.perf_counter() - t0)
            extra: dict[str, float] = {}
            if label == "default":
                extra["plan_only_ms_median"] = _plan_only_ms(ctrl, task, state, settings)
            rows[label] = {
                "settings": {
                    f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)
                },
                "backend": str(ctrl.spec.backend),
                "first_call_s": first,
                "ms_per_call_median": float(np.median(times) * 1e3),
                "ms_per_call_min": float(np.min(times) * 1e3),
                **extra,
            }
            print(f"{name} {label}: {rows[label]['ms_per_call_median']:.1f} ms", flush=True)
        # The host-side part of every call: the task cost's candidates (nearest points).
        grid = jnp.asarray(field_grid(task, fill="extend"))
        s0 = HorizonSettings()
        host = _timing.median_seconds(lambda: task_candidates(task, state.points, s0.candidates), 9)
        build = _timing.median_seconds(
            lambda: make_task_cost(task, state.points, s0.candidates, s0.temperature, grid), 5
        )
        out["scenes"][name] = {
            "points": scene.num_points,
            "host_candidates_ms": host * 1e3,
            "task_cost_build_ms": build * 1e3,
            "variants": rows,
        }
    _timing.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
