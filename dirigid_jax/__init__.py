"""dirigid_jax: directional-rigidity models and constrained controllers for rope and cloth.

Public API (DESIGN §8 functions first). The library never changes global JAX settings: enable
float64 yourself (``jax.config.update("jax_enable_x64", True)``) when you need it.
"""

from dirigid_jax import obstacles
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

__all__ = [
    "DeformableObject",
    "DiminishingRigidity",
    "DirectionalRigidity",
    "GraspGeometry",
    "ObjectState",
    "StretchingPairs",
    "batch_predict",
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
    "project_onto_obstacles",
    "rope_edges",
    "rope_rest_positions",
    "stretch_ratio",
    "stretching_avoidance_vectors",
    "stretching_pairs",
]
