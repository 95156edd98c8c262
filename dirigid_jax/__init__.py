"""dirigid_jax: directional-rigidity models and constrained controllers for rope and cloth.

Public API (DESIGN §8 functions first). The library never changes global JAX settings: enable
float64 yourself (``jax.config.update("jax_enable_x64", True)``) when you need it.
"""

from dirigid_jax import obstacles
from dirigid_jax.constraints import ConstraintSet, ConstraintSettings, build_constraints
from dirigid_jax.controllers import (
    BenchmarkController,
    BenchmarkSettings,
    ControlInfo,
    NewController,
    OptimizerSettings,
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
from dirigid_jax.projection import ProjectionResult, Status, project

__all__ = [
    "BenchmarkController",
    "BenchmarkSettings",
    "ConstraintSet",
    "ConstraintSettings",
    "ControlInfo",
    "DeformableObject",
    "DiminishingRigidity",
    "DirectionalRigidity",
    "GraspGeometry",
    "NewController",
    "ObjectState",
    "OptimizerSettings",
    "ProjectionResult",
    "Status",
    "StretchingPairs",
    "batch_predict",
    "build_constraints",
    "cloth_edges",
    "cloth_rest_positions",
    "diminishing_rigidity_jacobian",
    "directional_rigidity_jacobian",
    "euclidean_rest_distances",
    "grasp_from_indices",
    "grasp_from_radius",
    "grasp_geometry",
    "mesh_rest_distances",
    "obstacles",
    "predict",
    "predict_velocities",
    "project",
    "project_onto_obstacles",
    "rope_edges",
    "rope_rest_positions",
    "stretch_ratio",
    "stretching_avoidance_vectors",
    "stretching_pairs",
]
