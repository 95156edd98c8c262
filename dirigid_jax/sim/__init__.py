"""MuJoCo ground truth: rope and cloth scenes with free grippers or iiwa-style arms."""

from dirigid_jax.sim.scene import ObjectSpec, Observation, Scene
from dirigid_jax.sim.scenes import SCENE_NAMES, make_scene

__all__ = ["SCENE_NAMES", "ObjectSpec", "Observation", "Scene", "make_scene"]
