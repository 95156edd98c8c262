"""Eq. 9 on the near points only: the new controller's call with and without the compacted sets.

    python benchmarks/near_points.py --out FILE.json [--quick] [--scenes NAME ...]

For each cloth task scene (cloth-covering-two-cylinders, cloth-passing-single-pole) the new
controller (paper parameters) runs the closed loop in MuJoCo for 1.5 s (0.3 s with ``--quick``)
and its states, desired motions and weights are recorded. Two compiled programs of the same
controller then replay every recorded call:

- ``sets``: the library's, Eq. 9 on the points within one step's reach of an obstacle
  (:func:`dirigid_jax.obstacles.near_points`, one capacity of
  :func:`~dirigid_jax.obstacles.near_capacities` points);
- ``every_point``: the same program traced with no capacity (``near_capacities`` patched to
  return none while it is traced), i.e. Eq. 9 on every point whenever any point is within
  reach -- the controller before the sets.

Per scene: how many points were within reach (median, 90th percentile, largest), whether the
two programs' commands are identical at every state, each program's first call (compile
included), and the ms per call of both sampled in rotation on every tenth state (medians, the
median of the paired ratios).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

from dirigid_jax import controllers as ctl
from dirigid_jax import obstacles as ob
from dirigid_jax.experiments.common import scene_for
from dirigid_jax.experiments.paper_tasks import paper_task
from dirigid_jax.loop import paper_controller, run_closed_loop

SCENES = ("cloth-covering-two-cylinders", "cloth-passing-single-pole")


class _Recording:
    """A loop controller that records each call's arguments and passes it on."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.name, self.calls = inner, inner.name, []

    def __call__(self, state, desired, weights, obs):  # type: ignore[no-untyped-def]
        w = None if weights is None else np.asarray(weights)
        self.calls.append((state, np.asarray(desired), w))
        return self.inner(state, desired, weights, obs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def _near_count(spec: Any, state: Any) -> int:
    """Points within one step's reach of an obstacle, as the controller's search counts them."""
    terms = ob.component_point_terms(state.points.T, spec.obstacles)
    reach = ctl._search_reach(spec, state, spec.settings.radius)
    return int(ob.near_points(state.points.T, terms, reach).count)


def _program(no_sets: bool) -> tuple[Any, Any]:
    """The controller's program and the function that makes its first call (its trace): for
    ``no_sets`` with ``near_capacities`` patched to return none. Later calls reuse the trace,
    so they go to the program directly, unpatched."""
    # A fresh function for each program: jax.jit wrappers of one function share its traces.
    fn = jax.jit(lambda *a: ctl._new_control_core(*a))
    if not no_sets:
        return fn, fn

    def traced_without_sets(*args: Any) -> Any:
        with mock.patch.object(ob, "near_capacities", lambda num_points: ()):
            return fn(*args)

    return fn, traced_without_sets


def scene_row(name: str, quick: bool) -> dict[str, Any]:
    scene = scene_for(name, False, False)
    loop = paper_controller("new", scene)
    rec = _Recording(loop)
    steps = round((0.3 if quick else 1.5) / scene.dt)
    run_closed_loop(scene, rec, steps, task=paper_task(scene), progress=False)
    spec = loop.controller.spec  # type: ignore[attr-defined]

    def call(fn: Any, i: int) -> Any:
        state, desired, weights = rec.calls[i]
        w = None if weights is None else jnp.asarray(weights)
        return fn(spec, state, jnp.asarray(desired), w, None)[0]

    programs, first = {}, {}
    for k, no_sets in (("sets", False), ("every_point", True)):
        fn, trace = _program(no_sets)
        t0 = time.perf_counter()
        jax.block_until_ready(call(trace, 0))
        first[k] = time.perf_counter() - t0
        programs[k] = fn
    identical = 0
    for i in range(len(rec.calls)):
        a, b = (np.asarray(call(fn, i)) for fn in programs.values())
        identical += int(np.array_equal(a, b))
    ms: dict[str, list[float]] = {k: [] for k in programs}
    for i in range(0, len(rec.calls), 10):
        t = _timing.round_robin(
            {k: (lambda fn=fn: call(fn, i).block_until_ready()) for k, fn in programs.items()}, 5
        )
        for k in programs:
            ms[k].append(float(np.median(t[k])) * 1e3)
    counts = [_near_count(spec, s) for s, _, _ in rec.calls]
    ratio = np.asarray(ms["sets"]) / np.asarray(ms["every_point"])
    return {
        "points": scene.num_points,
        "capacity": list(ob.near_capacities(scene.num_points)),
        "calls": len(rec.calls),
        "near_points": {
            "median": float(np.median(counts)),
            "p90": float(np.percentile(counts, 90)),
            "max": int(max(counts)),
        },
        "commands_identical": identical,
        "first_call_s": first,
        "ms_per_call_median": {k: float(np.median(v)) for k, v in ms.items()},
        "ms_per_call_mean": {k: float(np.mean(v)) for k, v in ms.items()},
        "sampled_states": len(ratio),
        "sets_over_every_point": float(np.median(ratio)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="0.3 s closed loops (smoke run)")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    args = ap.parse_args(argv)
    rows = {}
    for name in args.scenes:
        row = rows[name] = scene_row(name, args.quick)
        print(
            f"{name}: near points median {row['near_points']['median']:.0f} / max "
            f"{row['near_points']['max']} of {row['points']} (capacity {row['capacity']}); "
            f"identical {row['commands_identical']}/{row['calls']}; ms per call sets "
            f"{row['ms_per_call_median']['sets']:.2f}, every point "
            f"{row['ms_per_call_median']['every_point']:.2f} "
            f"(ratio {row['sets_over_every_point']:.3f}); first call "
            f"{row['first_call_s']['sets']:.1f} / {row['first_call_s']['every_point']:.1f} s"
        )
    _timing.write_json(
        args.out,
        {
            "benchmark": "near_points",
            "machine": _timing.machine(),
            "quick": args.quick,
            "scenes": rows,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
