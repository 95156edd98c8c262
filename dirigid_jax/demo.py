"""The main job on an embedded default: predict rope and cloth motion for a pull and a push.

``python -m dirigid_jax.demo [--out DIR]`` builds a 29-node rope held at one end and a 20 x 20 cloth
held at two corners, predicts point velocities with both models for a pull (away from the object)
and a push (into it), prints a summary and writes ``DIR/demo.png``.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import jax
import numpy as np

import dirigid_jax as dj

__all__ = ["main", "run"]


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.environ.get("DIRIGID_OUT", "out"), help="output folder")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    summary = run(Path(args.out))
    print(f"dirigid_jax demo (jax {jax.__version__}, {jax.default_backend()})")
    for key, val in summary.items():
        print(f"  {key:32s} mean {val['mean_transmission']:.3f}  min {val['min_transmission']:.3f}")
    print(f"wrote {Path(args.out) / 'demo.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
