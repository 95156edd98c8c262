"""Bad input raises ValueError at the Python boundary, naming the argument; shapes via jaxtyping."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
from beartype import beartype
from jaxtyping import TypeCheckError, jaxtyped

import dirigid_jax as dj
from dirigid_jax import geometry, models
from tests.helpers import rope_case


@pytest.fixture
def rope():
    return rope_case(np.random.default_rng(0), 8, 2)


def _args(rope, **over):
    pts, rest, grasp, pos, rot = rope
    a = dict(
        points=pts,
        rest_distances=rest,
        grasp=grasp,
        gripper_pos=pos,
        gripper_rot=rot,
        twist=np.zeros((2, 6)),
    )
    a.update(over)
    return a


@pytest.mark.parametrize(
    "over, match",
    [
        (dict(points=np.zeros((8, 2))), "points: expected shape \\(P, 3\\)"),
        (dict(rest_distances=np.zeros((7, 7))), "rest_distances"),
        (dict(grasp=np.zeros((2, 9), bool)), "grasp"),
        (dict(gripper_pos=np.zeros((3, 3))), "gripper_pos"),
        (dict(gripper_rot=np.zeros((2, 3))), "gripper_rot"),
        (dict(twist=np.zeros((2, 5))), "twist"),
        (dict(points=np.full((8, 3), np.nan)), "points: expected finite"),
        (dict(twist=np.array([[np.inf, 0, 0, 0, 0, 0]] * 2)), "twist: expected finite"),
        (dict(grasp=np.array([[True] + [False] * 7, [False] * 8])), "gripper 1 holds no point"),
        (dict(gripper_rot=np.stack([np.eye(3), 2 * np.eye(3)])), "gripper_rot: expected rotation"),
        (dict(gripper_rot=np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0])])), "rotation"),
        (dict(k_g=-1.0), "k_g"),
        (dict(k_D=np.nan), "k_D"),
        (dict(k_r=-0.5), "k_r"),
    ],
)
def test_directional_jacobian_rejects(rope, over, match):
    with pytest.raises(ValueError, match=match):
        dj.directional_rigidity_jacobian(**_args(rope, **over))


def test_diminishing_and_others_reject(rope):
    pts, rest, grasp, pos, rot = rope
    with pytest.raises(ValueError, match="k_trans"):
        dj.diminishing_rigidity_jacobian(pts, rest, grasp, pos, rot, k_trans=-1.0)
    with pytest.raises(ValueError, match="rest_distances: expected non-negative"):
        dj.stretch_ratio(pts, -rest)
    with pytest.raises(ValueError, match="points"):
        dj.stretch_ratio(pts[:, :2], rest)
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    with pytest.raises(ValueError, match="twists"):
        dj.batch_predict(dj.DirectionalRigidity(), obj, state, np.zeros((4, 3, 6)))
    with pytest.raises(ValueError, match="k_g"):
        dj.DirectionalRigidity(k_g=-2.0)
    with pytest.raises(ValueError, match="dt"):
        dj.predict(dj.DirectionalRigidity(), obj, state, np.zeros((2, 6)), dt=0.0)
    with pytest.raises(ValueError, match="params"):
        dj.predict("rigid", obj, state, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="gripper 0 holds no point"):
        dj.grasp_from_radius(pts, pos + 10.0, 0.01)
    with pytest.raises(ValueError, match="connected"):
        dj.mesh_rest_distances(pts, np.array([[0, 1]]))


def test_jaxtyping_shapes_hold_for_core_functions(rope):
    pts, rest, grasp, pos, rot = rope
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    twist = jnp.zeros((2, 6))
    checked_terms = jaxtyped(typechecker=beartype)(models.directional_terms)
    alpha, beta, w_r = checked_terms(dj.DirectionalRigidity(), obj.geometry, state.points, twist)
    assert alpha.shape == beta.shape == w_r.shape == (8, 2)
    checked_geo = jaxtyped(typechecker=beartype)(geometry.grasp_geometry)
    assert checked_geo(obj.rest_distances, obj.grasp).theta.shape == (8, 2)
    with pytest.raises(TypeCheckError):
        checked_terms(dj.DirectionalRigidity(), obj.geometry, state.points, jnp.zeros((2, 5)))
