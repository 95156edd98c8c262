"""Shared pieces of the experiments: scenes, output files, plots, frames and the paper's tables."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dirigid_jax.logs import Log, save_log
from dirigid_jax.sim import make_scene
from dirigid_jax.sim.scene import Scene

__all__ = [
    "PAPER_TABLE_II_MS",
    "PAPER_TABLE_I_S",
    "FrameGrabber",
    "Output",
    "load_params",
    "quick_resolution",
    "scene_for",
    "series",
]

# Paper Table I: mean controller time per call (s), i7-8700K.
PAPER_TABLE_I_S = {
    "rope-wrapping-cylinder": {"benchmark": 0.0055, "new": 0.0342},
    "rope-matching-zig-path": {"benchmark": 0.0054, "new": 0.0834},
    "cloth-passing-single-pole": {"benchmark": 0.0153, "new": 0.2363},
    "cloth-covering-two-cylinders": {"benchmark": 0.0037, "new": 0.1008},
}
# Paper Table II: ms per prediction (Bullet simulator vs new model) and evaluations per call.
PAPER_TABLE_II_MS = {
    "rope-wrapping-cylinder": {"bullet": 0.686, "new_model": 0.029, "evals_per_call": 50.72},
    "rope-matching-zig-path": {"bullet": 0.571, "new_model": 0.014, "evals_per_call": 143.5},
    "cloth-passing-single-pole": {"bullet": 19.29, "new_model": 1.172, "evals_per_call": 83.81},
    "cloth-covering-two-cylinders": {"bullet": 3.680, "new_model": 0.339, "evals_per_call": 63.32},
}


def quick_resolution(quick: bool) -> float:
    """Cloth resolution of a run: the paper's 30 x 50 (1.0), or 15 x 25 for --quick."""
    return 0.5 if quick else 1.0


def scene_for(name: str, quick: bool, arms: bool) -> Scene:
    return make_scene(name, arms=arms, resolution=quick_resolution(quick))


def load_params(path: str | Path | None, kind: str) -> Any:
    """Model parameters from a ``dirigid fit`` JSON (``None``: the paper's defaults)."""
    if path is None:
        return None
    from dirigid_jax.models import DiminishingRigidity, DirectionalRigidity

    p = Path(path)
    if not p.exists():
        raise ValueError(f"--params: no file at {p}")
    data = json.loads(p.read_text())
    values = data.get("params", data)
    if kind == "new":
        missing = [k for k in ("k_g", "k_D", "k_r") if k not in values]
        if missing:
            raise ValueError(f"--params: {p} has no {missing} for the new model")
        return DirectionalRigidity(values["k_g"], values["k_D"], values["k_r"])
    missing = [k for k in ("k_trans", "k_rot") if k not in values]
    if missing:
        raise ValueError(f"--params: {p} has no {missing} for the benchmark model")
    return DiminishingRigidity(values["k_trans"], values["k_rot"])


def series(values: Sequence[float], dt: float, every: int = 1) -> dict[str, list[float | None]]:
    """A time series for the JSON: ``{"t": [...], "v": [...]}`` (every ``every``-th sample)."""
    v = np.asarray(values, dtype=float)[::every]
    t = np.arange(len(values))[::every] * dt
    return {
        "t": [round(float(x), 6) for x in t],
        "v": [None if not np.isfinite(x) else float(x) for x in v],
    }


class Output:
    """An experiment's output folder: ``DIR/NAME.json``, plots, logs, images, videos."""

    def __init__(self, out_dir: str | Path, name: str) -> None:
        self.dir = Path(out_dir)
        self.name = name
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            probe = self.dir / f".{name}.write-test"
            probe.write_text("")
            probe.unlink()
        except OSError as err:
            raise ValueError(f"--out: cannot write to {self.dir} ({err.strerror})") from None

    def path(self, suffix: str) -> Path:
        return self.dir / f"{self.name}{suffix}"

    def json(self, payload: dict[str, Any]) -> Path:
        p = self.path(".json")
        p.write_text(json.dumps(payload, indent=2, default=_jsonable))
        return p

    def log(self, log: Log, suffix: str = "") -> Path:
        return save_log(self.path(f"{suffix}.npz"), log)

    def figure(self, fig: Any, suffix: str) -> Path:
        p = self.path(f"{suffix}.png")
        fig.savefig(p, dpi=110, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(fig)
        return p


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return str(x)


def plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot

    return pyplot


class FrameGrabber:
    """Offscreen frames of a run (MuJoCo's renderer, matplotlib fallback) every ``every`` steps."""

    def __init__(self, scene: Scene, every: int = 5, width: int = 480, height: int = 360) -> None:
        from dirigid_jax.sim import render

        os.environ.setdefault("MUJOCO_GL", "egl")
        centre = np.asarray(scene.reset().points).mean(axis=0)
        self.rec = render.FrameRecorder(
            scene, width=width, height=height, camera={"distance": 1.3, "elevation": -35.0}
        )
        if self.rec._camera is not None:
            self.rec._camera.lookat[:] = centre
        self.every = every
        self.render = render
        self.rec.capture()  # the settled start (every run begins there)

    def __call__(self, k: int, obs: Any) -> None:
        if (k + 1) % self.every == 0:
            self.rec.capture()

    def first(self) -> np.ndarray:
        return self.rec.frames[0]

    def last(self) -> np.ndarray:
        return self.rec.frames[-1]

    def save(self, out: Output, suffix: str) -> dict[str, str]:
        """Write the start and end images and the MP4; their file names (in ``out``'s
        directory, beside the JSON that records them, so the record survives moving it)."""
        files = {}
        if self.rec.frames:
            files["start"] = self.render.save_png(
                self.first(), out.path(f"{suffix}-start.png")
            ).name
            files["end"] = self.render.save_png(self.last(), out.path(f"{suffix}-end.png")).name
            mp4 = self.render.save_mp4(self.rec.frames, out.path(f"{suffix}.mp4"), fps=20)
            if mp4 is not None:
                files["video"] = mp4.name
        self.rec.close()
        return files
