"""Where the horizon controller stops on the two cylinders: its predictions against the truth.

    python benchmarks/horizon_plateau.py --out FILE.json [--quick] [--variants KEY=VALUE ...]

The ``task-cloth-two-cylinders`` closed loop (the experiment's scene, duration, settled start,
free grippers, the paper's parameters, float64 as the experiments run) with the horizon
controller. At every control step the script records the plan's task cost
(:func:`dirigid_jax.horizon.task_cost` of the observed points, with the candidates a call
would search for them),
what the replanning call predicted it would be after its horizon
(``HorizonInfo.predicted_task_cost``) and what it was once that many control steps had passed.
Where the truth keeps pace with the prediction the plan's cost landscape, not the optimiser, is
what stops the controller. The final task error is split between the cover points on the top of
the vertical cylinder (cover normal +z) and those round the horizontal one, with how many of
each are covered.

``--variants``: each ``KEY=VALUE`` is one more run with that :class:`~dirigid_jax.horizon.
HorizonSettings` field changed (``horizon=20``, ``iterations=20``...); the default settings
always run first. ``--quick``: the experiments' quick scene and duration.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing

os.environ.setdefault("MUJOCO_GL", "egl")

SCENE, SECONDS = "cloth-covering-two-cylinders", 3.5


def variant(text: str) -> dict[str, Any]:
    """``KEY=VALUE`` -> {KEY: VALUE typed as the HorizonSettings default} (argparse type)."""
    from dirigid_jax.horizon import HorizonSettings

    key, sep, value = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(HorizonSettings)}
    if not sep or key not in fields:
        raise argparse.ArgumentTypeError(
            f"expected KEY=VALUE with KEY one of {', '.join(fields)}, got {text!r}"
        )
    kind = type(getattr(HorizonSettings(), key))
    try:
        typed = kind(value)
        HorizonSettings(**{key: typed})  # the settings' own validation
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text}: {e}") from e
    return {key: typed}


def run(changes: dict[str, Any], quick: bool) -> dict[str, Any]:
    import jax.numpy as jnp

    from dirigid_jax.experiments.closed_loop import QUICK_SECONDS
    from dirigid_jax.experiments.common import scene_for
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.horizon import HorizonController, HorizonSettings, make_task_cost, task_cost
    from dirigid_jax.loop import paper_controller, run_closed_loop
    from dirigid_jax.tasks import field_grid

    scene = scene_for(SCENE, quick, False)
    task = paper_task(scene)
    steps = round((QUICK_SECONDS if quick else SECONDS) / scene.dt)
    settings = HorizonSettings(**changes)
    ctrl = HorizonController(paper_controller("new", scene).controller, task, settings)  # type: ignore[attr-defined]
    dtype = np.float32 if settings.precision == "float32" else np.float64
    grid = jnp.asarray(field_grid(task, fill="extend"))  # on the device once, not every step
    now: list[float] = []
    predicted: list[float] = []

    def on_step(k: int, obs: Any) -> None:
        # The call of step k has run (its info is the controller's last); the points observed
        # after it are the ones its successor plans from.
        info = ctrl.last_info
        assert info is not None
        predicted.append(float(info.predicted_task_cost))
        pts = np.asarray(obs.points, dtype=dtype)  # in the plan's precision, as the call sees it
        tc = make_task_cost(task, pts, settings.candidates, settings.temperature, grid)
        now.append(float(task_cost(tc, jnp.asarray(pts))))

    log = run_closed_loop(scene, ctrl, steps, task=task, on_step=on_step, progress=False)
    lead = settings.horizon * settings.substeps  # control steps a plan looks ahead
    # predicted[k] is the plan of the call at step k (from the points before it, now[k - 1]),
    # for the points lead steps later: now[k - 1 + lead].
    pairs = [
        {"step": k, "cost_now": now[k - 1], "predicted": predicted[k], "actual": now[k - 1 + lead]}
        for k in range(1, len(now) - lead + 1)
    ]
    points = np.asarray(log.arrays["points"])[-1]
    _, dist = task.correspondence(points)
    covered = task.covered(points)
    top = np.asarray(task.spec.normals)[:, 2] > 1.0 - 1e-9
    contrib = np.where(covered, 0.0, dist)
    err = np.asarray(log.task_error)
    return {
        "changes": changes,
        "final_error": float(err[-1]),
        "gamma_max": float(np.max(log.gamma)),
        "lookahead_steps": lead,
        "error_top_disk": float(contrib[top].sum()),
        "error_ring": float(contrib[~top].sum()),
        "covered_top_disk": [int(covered[top].sum()), int(top.sum())],
        "covered_ring": [int(covered[~top].sum()), int((~top).sum())],
        "predictions": pairs,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output JSON")
    ap.add_argument("--quick", action="store_true", help="the quick scene and duration")
    ap.add_argument(
        "--variants",
        nargs="*",
        type=variant,
        default=[],
        metavar="KEY=VALUE",
        help="extra runs, each with one HorizonSettings field changed (e.g. horizon=20)",
    )
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    runs = []
    for changes in [{}, *args.variants]:
        r = run(changes, args.quick)
        p = r["predictions"]
        ahead = [x["actual"] < x["predicted"] for x in p]
        print(
            f"{changes or 'default'}: final {r['final_error']:.2f} m (top disk "
            f"{r['error_top_disk']:.2f}, ring {r['error_ring']:.2f}), gamma_max "
            f"{r['gamma_max']:.3f}; the truth beat the plan's prediction in "
            f"{sum(ahead)}/{len(ahead)} calls",
            flush=True,
        )
        runs.append(r)
    _timing.write_json(args.out, {"machine": _timing.machine(), "scene": SCENE, "runs": runs})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
