"""MuJoCo ground truth: rope and cloth scenes with free grippers or iiwa-style arms.

The only part of dirigid_jax that imports MuJoCo.
"""

from dirigid_jax.sim.objects import ClothSpec, ObjectSpec, RopeSpec
from dirigid_jax.sim.scene import Health, Observation, Scene, SceneConfig
from dirigid_jax.sim.scenes import SCENE_NAMES, make_scene, scene_config

__all__ = [
    "SCENE_NAMES",
    "ClothSpec",
    "Health",
    "ObjectSpec",
    "Observation",
    "RopeSpec",
    "Scene",
    "SceneConfig",
    "make_scene",
    "scene_config",
]
