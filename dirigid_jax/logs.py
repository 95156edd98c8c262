"""The logged-trajectory format: one closed-loop or scripted run as a ``.npz`` file.

A :class:`Log` holds T steps (T + 1 observations). Arrays (conventions of ``docs/conventions.md``):

| key | shape | meaning |
|---|---|---|
| ``points`` | (T+1, P, 3) | observed points (m) |
| ``gripper_pos`` | (T+1, G, 3) | gripper centres (m) |
| ``gripper_rot`` | (T+1, G, 3, 3) | gripper rotations (columns: gripper axes in the world) |
| ``twist`` | (T, G, 6) | realised twist over each step, ``[v world, omega gripper]`` |
| ``twist_cmd`` | (T, G, 6) | commanded twist |
| ``gamma`` | (T+1,) | stretch ratio (Eq. 11) |
| ``task_error`` | (T+1,) | task error (m; NaN without a task) |
| ``rest_distances`` | (P, P) | geodesic rest distances (m) |
| ``grasp`` | (G, P) | held points |
| ``obstacles`` | JSON | the model-facing obstacles (rebuild with :func:`obstacles`) |
| ``dt``, ``gamma_s``, ``s_s``, ``dq_max`` | scalars | control step (s), stretching threshold, cone parameter, motion bound per step (m) |

Optional per-step records (written by the closed loop): ``status``, ``iterations``,
``model_evals``, ``wall_ms``, ``objective_start``, ``objective_end``, ``iteration_cap``,
``stretching_active``, ``clipped`` (T,); health ``grasp_error``, ``tear``, ``impossible``,
``warnings`` (T+1,) and ``gripper_penetration`` (T+1, G); and ``meta``, a JSON dict (scene,
controller, parameters, version).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dirigid_jax import obstacles as ob

__all__ = ["REQUIRED", "Log", "load_log", "save_log"]

REQUIRED: dict[str, tuple[str, ...]] = {
    "points": ("T1", "P", 3),  # type: ignore[dict-item]
    "gripper_pos": ("T1", "G", 3),  # type: ignore[dict-item]
    "gripper_rot": ("T1", "G", 3, 3),  # type: ignore[dict-item]
    "twist": ("T", "G", 6),  # type: ignore[dict-item]
    "twist_cmd": ("T", "G", 6),  # type: ignore[dict-item]
    "gamma": ("T1",),
    "task_error": ("T1",),
    "rest_distances": ("P", "P"),
    "grasp": ("G", "P"),
}
SCALARS = ("dt", "gamma_s", "s_s", "dq_max")


@dataclass
class Log:
    """One logged trajectory (see the module docstring for the keys)."""

    arrays: dict[str, np.ndarray]
    obstacles_description: list[dict[str, Any]] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> Any:
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    @property
    def num_steps(self) -> int:
        return int(self.arrays["twist"].shape[0])

    @property
    def dt(self) -> float:
        return float(self.arrays["dt"])

    def obstacles(self) -> tuple[Any, ...]:
        """The model-facing obstacles, rebuilt as :mod:`dirigid_jax.obstacles` primitives."""
        return ob.from_description(self.obstacles_description)

    def velocities(self) -> np.ndarray:
        """(T, P, 3) observed point velocities ``(points[t + 1] - points[t]) / dt``."""
        p = self.arrays["points"]
        return (p[1:] - p[:-1]) / self.dt


def _check(arrays: dict[str, np.ndarray], source: str) -> None:
    missing = [k for k in (*REQUIRED, *SCALARS) if k not in arrays]
    if missing:
        raise ValueError(f"{source}: missing array(s) {missing} of the log format")
    dims: dict[str, int] = {}
    for key, spec in REQUIRED.items():
        shape = arrays[key].shape
        if len(shape) != len(spec):
            raise ValueError(f"{source}: {key} has shape {shape}, expected {spec}")
        for size, s in zip(shape, spec, strict=True):
            if isinstance(s, int):
                if size != s:
                    raise ValueError(f"{source}: {key} has shape {shape}, expected {spec}")
            elif dims.setdefault(s, size) != size:
                raise ValueError(
                    f"{source}: {key} has shape {shape}; {s} = {dims[s]} from another array"
                )
    if dims["T1"] != dims["T"] + 1:
        raise ValueError(f"{source}: expected T + 1 observations for T = {dims['T']} steps")
    for key in SCALARS:
        if np.asarray(arrays[key]).shape != ():
            raise ValueError(f"{source}: {key} must be a scalar")


def save_log(path: str | Path, log: Log) -> Path:
    """Write ``log`` as a compressed ``.npz`` (validated first)."""
    p = Path(path)
    _check(log.arrays, str(p))
    extra = {
        "obstacles": np.asarray(json.dumps(log.obstacles_description)),
        "meta": np.asarray(json.dumps(log.meta, default=_jsonable)),
    }
    p.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(p, **log.arrays, **extra)
    return p


def load_log(path: str | Path) -> Log:
    """Read a log written by :func:`save_log`; a clear ``ValueError`` for anything else."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"path: no log file at {p}")
    try:
        z = np.load(p, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):  # a bare .npy array
            raise ValueError("one array, not an .npz archive")
        with z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        # EOFError: an empty file; BadZipFile: a damaged or non-zip file named .npz
        raise ValueError(f"{p}: not a readable .npz log ({err or type(err).__name__})") from None
    _check(arrays, str(p))
    desc = json.loads(str(arrays.pop("obstacles"))) if "obstacles" in arrays else []
    meta = json.loads(str(arrays.pop("meta"))) if "meta" in arrays else {}
    return Log(arrays=arrays, obstacles_description=desc, meta=meta)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return str(x)
