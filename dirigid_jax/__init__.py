"""dirigid_jax: directional-rigidity models and constrained controllers for rope and cloth.

Ruan, McConachie and Berenson (IROS 2018) with its benchmark, Berenson (IROS 2013), as pure
JAX: models (:mod:`dirigid_jax.models`), obstacles (:mod:`dirigid_jax.obstacles`), the feasible
set and its projection (:mod:`dirigid_jax.constraints`, :mod:`dirigid_jax.projection`), the
controllers (:mod:`dirigid_jax.controllers`). MuJoCo ground truth lives in
:mod:`dirigid_jax.sim`, which is the only module that imports MuJoCo (and is not imported here).

The library never changes global JAX settings: enable float64 yourself
(``jax.config.update("jax_enable_x64", True)``) when you need it; every function computes in the
dtype of its points.
"""

from dirigid_jax import obstacles
from dirigid_jax.constraints import ConstraintSet, ConstraintSettings, build_constraints
from dirigid_jax.controllers import (
    BenchmarkController,
    BenchmarkSettings,
    BenchmarkSpec,
    NewController,
    NewControllerSpec,
    benchmark_control,
    controller_objective,
    new_control,
)
from dirigid_jax.geometry import (
    GraspGeometry,
    StretchingPairs,
    cloth_edges,
    cloth_rest_positions,
    euclidean_rest_distances,
    grasp_from_indices,
    grasp_from_radius,
    grasp_geometry,
    mesh_rest_distances,
    rope_edges,
    rope_rest_positions,
    soft_stretch_ratio,
    stretch_ratio,
    stretching_avoidance_vectors,
    stretching_pairs,
)
from dirigid_jax.models import (
    DeformableObject,
    DiminishingRigidity,
    DirectionalRigidity,
    ObjectState,
    batch_predict,
    diminishing_rigidity_jacobian,
    directional_rigidity_jacobian,
    predict,
    predict_velocities,
)
from dirigid_jax.obstacles import project_onto_obstacles
from dirigid_jax.optimize import OptimizerSettings
from dirigid_jax.options import Backend, Gradient, Layout, VelocityBound
from dirigid_jax.projection import project
from dirigid_jax.results import BenchmarkInfo, ControlInfo, ProjectionResult, Status

__version__ = "0.2.0"

__all__ = [
    "Backend",
    "BenchmarkController",
    "BenchmarkInfo",
    "BenchmarkSettings",
    "BenchmarkSpec",
    "ConstraintSet",
    "ConstraintSettings",
    "ControlInfo",
    "DeformableObject",
    "DiminishingRigidity",
    "DirectionalRigidity",
    "Gradient",
    "GraspGeometry",
    "Layout",
    "NewController",
    "NewControllerSpec",
    "ObjectState",
    "OptimizerSettings",
    "ProjectionResult",
    "Status",
    "StretchingPairs",
    "VelocityBound",
    "batch_predict",
    "benchmark_control",
    "build_constraints",
    "cloth_edges",
    "cloth_rest_positions",
    "controller_objective",
    "diminishing_rigidity_jacobian",
    "directional_rigidity_jacobian",
    "euclidean_rest_distances",
    "grasp_from_indices",
    "grasp_from_radius",
    "grasp_geometry",
    "mesh_rest_distances",
    "new_control",
    "obstacles",
    "predict",
    "predict_velocities",
    "project",
    "project_onto_obstacles",
    "rope_edges",
    "rope_rest_positions",
    "soft_stretch_ratio",
    "stretch_ratio",
    "stretching_avoidance_vectors",
    "stretching_pairs",
]
