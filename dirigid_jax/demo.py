"""The main job on an embedded default: predict rope and cloth motion, then close the loop.

``python -m dirigid_jax.demo [--out DIR] [--seconds S]``:

1. builds a 29-node rope held at one end and a 20 x 20 cloth held at two corners, predicts point
   velocities with both models for a pull (away from the object) and a push (into it), prints
   a summary and writes ``DIR/demo.png``;
2. runs the paper's controller for ``S`` seconds (default 2) on the MuJoCo rope-wrapping-cylinder
   scene (its Dijkstra-field task asks the rope to wrap round the cylinder) and writes the
   stretch ratio and the task error against time to ``DIR/demo-closed-loop.png`` and the run's log
   to ``DIR/demo-closed-loop.npz``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import jax
import numpy as np

import dirigid_jax as dj

__all__ = ["closed_loop", "main", "run"]


def _objects() -> dict[str, tuple[np.ndarray, dj.DeformableObject, dj.ObjectState, np.ndarray]]:
    rope = dj.rope_rest_positions(29, 0.02)
    rope_obj = dj.DeformableObject.create(
        dj.euclidean_rest_distances(rope), dj.grasp_from_indices(29, [[0]])
    )
    rope_state = dj.ObjectState.create(rope, rope[:1], np.eye(3)[None])
    cloth = dj.cloth_rest_positions(20, 20, 0.4, 0.4)
    corners = cloth[[0, 19]]  # two corners of the edge x = 0
    cloth_obj = dj.DeformableObject.create(
        dj.euclidean_rest_distances(cloth), dj.grasp_from_radius(cloth, corners, 0.03)
    )
    cloth_state = dj.ObjectState.create(cloth, corners, np.stack([np.eye(3)] * 2))
    pull = np.array([-0.1, 0.0, 0.0, 0.0, 0.0, 0.0])  # away from the object (-x)
    return {
        "rope": (rope, rope_obj, rope_state, pull[None]),
        "cloth": (cloth, cloth_obj, cloth_state, np.stack([pull, pull])),
    }


def run(out_dir: Path) -> dict[str, dict[str, float]]:
    summary: dict[str, dict[str, float]] = {}
    results = {}
    models = {
        "directional": dj.DirectionalRigidity(k_r=10.0),
        "diminishing": dj.DiminishingRigidity(),
    }
    for name, (rest_pos, obj, state, pull) in _objects().items():
        for motion, twist in (("pull", pull), ("push", -pull)):
            for mname, params in models.items():
                v = np.asarray(dj.predict(params, obj, state, twist))
                speed = np.linalg.norm(v, axis=1) / np.linalg.norm(twist[0, :3])
                results[(name, motion, mname)] = (rest_pos, speed)
                summary[f"{name}/{motion}/{mname}"] = {
                    "mean_transmission": float(speed.mean()),
                    "min_transmission": float(speed.min()),
                }
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for col, motion in enumerate(("pull", "push")):
        ax = axes[0, col]
        for mname in models:
            rest_pos, speed = results[("rope", motion, mname)]
            ax.plot(rest_pos[:, 0], speed, "o-", ms=3, label=mname)
        ax.set_title(f"rope, gripper at x=0, {motion}")
        ax.set_xlabel("rest position x (m)")
        ax.set_ylabel("|pdot| / |v_gripper|")
        ax.set_ylim(0, 1.05)
        ax.legend()
        ax = axes[1, col]
        rest_pos, speed = results[("cloth", motion, "directional")]
        sc = ax.scatter(rest_pos[:, 0], rest_pos[:, 1], c=speed, vmin=0, vmax=1, s=12)
        ax.set_title(f"cloth 20x20, directional model, {motion}")
        ax.set_aspect("equal")
        fig.colorbar(sc, ax=ax, label="|pdot| / |v_gripper|")
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_dir / "demo.png", dpi=90)
    plt.close(fig)
    return summary


def closed_loop(out_dir: Path, seconds: float = 2.0, progress: bool = True) -> dict[str, float]:
    """The paper's controller on the MuJoCo rope-wrapping-cylinder scene for ``seconds``."""
    from dirigid_jax.experiments.common import plt
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.logs import save_log
    from dirigid_jax.loop import paper_controller, run_closed_loop
    from dirigid_jax.sim import make_scene

    scene = make_scene("rope-wrapping-cylinder")
    task = paper_task(scene)
    log = run_closed_loop(
        scene,
        paper_controller("new", scene),
        round(seconds / scene.dt),
        task=task,
        progress=progress,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    save_log(out_dir / "demo-closed-loop.npz", log)
    t = np.arange(len(log.gamma)) * scene.dt
    pyplot = plt()
    fig, (a, b) = pyplot.subplots(1, 2, figsize=(10, 3.5))
    a.plot(t, log.gamma, "b-", lw=1, label="new controller")
    a.axhline(scene.gamma_s, color="0.5", ls="--", lw=0.8, label="gamma_s")
    a.set_xlabel("time (s)")
    a.set_ylabel("stretch ratio gamma")
    a.legend()
    b.plot(t, log.task_error, "b-", lw=1)
    b.set_xlabel("time (s)")
    b.set_ylabel("task error (m)")
    fig.suptitle("rope-wrapping-cylinder, closed loop on MuJoCo")
    fig.tight_layout()
    fig.savefig(out_dir / "demo-closed-loop.png", dpi=90)
    pyplot.close(fig)
    return {
        "seconds": float(t[-1]),
        "gamma_max": float(np.max(log.gamma)),
        "task_error_start": float(log.task_error[0]),
        "task_error_end": float(log.task_error[-1]),
        "controller_ms_median": float(np.median(log.wall_ms)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.environ.get("DIRIGID_OUT", "out"), help="output folder")
    parser.add_argument(
        "--seconds", type=float, default=2.0, help="closed-loop duration in seconds (default 2)"
    )
    parser.add_argument("--no-loop", action="store_true", help="only the model predictions")
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds: expected a positive duration")
    os.environ.setdefault("MUJOCO_GL", "egl")
    jax.config.update("jax_enable_x64", True)  # an entry point, not an import side effect
    out = Path(args.out)
    summary = run(out)
    print(f"dirigid_jax demo (jax {jax.__version__}, {jax.default_backend()})")
    for key, val in summary.items():
        print(f"  {key:32s} mean {val['mean_transmission']:.3f}  min {val['min_transmission']:.3f}")
    print(f"wrote {out / 'demo.png'}")
    if not args.no_loop:
        loop = closed_loop(out, args.seconds)
        print(
            f"closed loop, rope-wrapping-cylinder, new controller, {loop['seconds']:.2f} s: "
            f"task error {loop['task_error_start']:.2f} -> {loop['task_error_end']:.2f} m, "
            f"gamma max {loop['gamma_max']:.3f}, controller {loop['controller_ms_median']:.2f} ms "
            "per call (median)"
        )
        print(f"wrote {out / 'demo-closed-loop.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
