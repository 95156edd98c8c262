"""Offscreen images and MP4s of a scene: MuJoCo's renderer (EGL or OSMesa), matplotlib fallback.

:func:`renderer_backend` reports which one this machine gives. Set ``MUJOCO_GL`` before MuJoCo
is first imported to choose (``egl`` is tried first by :func:`prepare_gl`); on a machine with no
usable OpenGL, frames are drawn as a matplotlib 3-D scatter of the points and grippers.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

_BACKEND: str | None = None


def prepare_gl() -> None:
    """Pick EGL unless the caller chose a GL platform already (must run before rendering)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


def _try_mujoco(model: Any, width: int, height: int) -> Any:
    import mujoco

    return mujoco.Renderer(model, height=height, width=width)


def renderer_backend(model: Any) -> str:
    """``"mujoco-<platform>"`` if MuJoCo's offscreen renderer works here, else ``"matplotlib"``."""
    global _BACKEND
    if _BACKEND is None:
        try:
            r = _try_mujoco(model, 32, 32)
            r.close()
            _BACKEND = f"mujoco-{os.environ.get('MUJOCO_GL', 'default')}"
        except Exception:
            _BACKEND = "matplotlib"
    return _BACKEND


class FrameRecorder:
    """Collects frames of a scene (one per call) with whichever backend works."""

    def __init__(
        self,
        scene: Any,
        width: int = 480,
        height: int = 360,
        camera: dict[str, float] | None = None,
    ) -> None:
        self.scene = scene
        self.width, self.height = width, height
        self.frames: list[np.ndarray] = []
        self.backend = renderer_backend(scene.model)
        self._renderer = None
        self._canvas: _MatplotlibCanvas | None = None
        self._camera = None
        if self.backend != "matplotlib":
            import mujoco

            self._renderer = _try_mujoco(scene.model, width, height)
            cam = mujoco.MjvCamera()
            cam.lookat[:] = np.asarray(scene.observe().points).mean(axis=0)
            cam.distance = 1.6
            cam.azimuth = 60.0
            cam.elevation = -30.0
            for k, v in (camera or {}).items():
                setattr(cam, k, v)
            self._camera = cam

    def capture(self) -> np.ndarray:
        if self._renderer is not None:
            self._renderer.update_scene(self.scene.data, camera=self._camera)
            frame = self._renderer.render().copy()
        else:
            if self._canvas is None:
                self._canvas = _MatplotlibCanvas(self.width, self.height)
            frame = self._canvas.draw(self.scene.observe())
        self.frames.append(frame)
        return frame

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._canvas is not None:
            self._canvas.close()
            self._canvas = None


class _MatplotlibCanvas:
    """The fallback's frames: a 3-D scatter of the points (blue) and grippers (red) in a 1 m
    cube around the points' mean. One figure per recorder, its data replaced per frame (the same
    pixels as a fresh figure each time, in about half the time)."""

    def __init__(self, width: int, height: int) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self._plt = plt
        self.fig = plt.figure(figsize=(width / 100, height / 100), dpi=100)
        self.ax = self.fig.add_subplot(projection="3d")
        self.points: Any = None
        self.grippers: Any = None

    def draw(self, obs: Any) -> np.ndarray:
        p, g = np.asarray(obs.points), np.asarray(obs.gripper_pos)
        if self.points is None:
            self.points = self.ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=4, c="tab:blue")
            self.grippers = self.ax.scatter(g[:, 0], g[:, 1], g[:, 2], s=30, c="tab:red")
        else:
            # Matplotlib's public route to new 3-D scatter data: the x-y offsets, then the z
            # positions along "z" (which rebuild the 3-D offsets from them).
            for artist, x in ((self.points, p), (self.grippers, g)):
                artist.set_offsets(x[:, :2])
                artist.set_3d_properties(x[:, 2], "z")
        c = p.mean(axis=0)
        for f, k in ((self.ax.set_xlim, 0), (self.ax.set_ylim, 1), (self.ax.set_zlim, 2)):
            f(c[k] - 0.5, c[k] + 0.5)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]

    def close(self) -> None:
        self._plt.close(self.fig)


def save_png(frame: np.ndarray, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(p, frame)
    return p


def save_mp4(frames: Sequence[np.ndarray], path: str | Path, fps: int = 30) -> Path | None:
    """Write an MP4 with imageio-ffmpeg (its wheel carries ffmpeg); None if it is not installed."""
    try:
        import imageio.v2 as imageio
    except ImportError:
        return None
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # imageio-ffmpeg starts ffmpeg with subprocess (fork + exec); JAX warns about any fork in
    # a process that has started its threads. The child only execs ffmpeg, so the warning
    # does not apply: silence it here and only here.
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        with imageio.get_writer(p, fps=fps, codec="libx264", macro_block_size=8) as w:
            for f in frames:
                w.append_data(np.asarray(f, dtype=np.uint8))  # type: ignore[attr-defined]
    return p
