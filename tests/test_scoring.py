"""Batched scoring and the sampling controller: the batch equals the one-by-one objective and
constraint functions, sharding changes nothing, sampled twists are feasible."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dirigid_jax as dj
from dirigid_jax import obstacles as ob
from dirigid_jax import scoring
from dirigid_jax.constraints import ConstraintSettings, max_violation, violations
from dirigid_jax.sampling import (
    SamplingController,
    SamplingSettings,
    sample_feasible,
    sampling_control,
)
from dirigid_jax.scoring import make_problem, score
from tests.helpers import cloth_case, rope_case

SETTINGS = ConstraintSettings(dt=0.01, dq_max=0.002, l_c=0.023, gamma_s=1.1, s_s=0.4)


def _rope_problem(rng, stretch=1.0, obstacles=True):
    pts, rest, grasp, pos, rot = rope_case(rng, num_points=14)
    pts = pts * np.array([stretch, 1.0, 1.0])
    pos = pts[[0, -1]] + 0.001 * rng.standard_normal((2, 3))
    obj = dj.DeformableObject.create(rest, grasp)
    rest_pos = dj.rope_rest_positions(14, 0.02)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    obs = (
        (ob.Plane([0, 0, pts[:, 2].min() - 0.004], [0, 0, 1]), ob.Sphere([0.13, 0.0, 0.03], 0.025))
        if obstacles
        else ()
    )
    # The grippers sit 4 mm above the table, inside l_c: they keep clear of the sphere only.
    ctrl = dj.NewController(obj, pairs, obstacles=obs, gripper_obstacles=obs[1:], settings=SETTINGS)
    state = dj.ObjectState.create(pts, pos, rot)
    desired = 0.05 * rng.standard_normal(pts.shape)
    weights = rng.uniform(0.5, 2.0, pts.shape[0])
    return ctrl, state, desired, weights


def _objectives(ctrl, state, desired, weights, cands):
    """The controller's own objective (full model + full projection), candidate by candidate."""
    f = jax.jit(jax.vmap(lambda x: dj.controller_objective(ctrl.spec, state, desired, weights, x)))
    return f(jnp.asarray(cands))


def _candidates(rng, g, n, scale=0.3):
    return scale * rng.standard_normal((n, g, 6))


@pytest.mark.parametrize("stretch", [0.9, 1.25])
@pytest.mark.parametrize("obstacles", [True, False])
def test_batch_scores_equal_objective_and_violations_one_by_one(stretch, obstacles):
    rng = np.random.default_rng(int(stretch * 10) + obstacles)
    ctrl, state, desired, weights = _rope_problem(rng, stretch, obstacles)
    problem = make_problem(ctrl.spec, state, desired, weights)
    cands = _candidates(rng, 2, 37, scale=0.15)
    cands[0] = 0.0
    s = score(problem, cands, chunk=8)  # several chunks and a padded last one
    c = problem.constraints
    e = _objectives(ctrl, state, desired, weights, cands)
    np.testing.assert_allclose(s.objective, e, rtol=1e-12, atol=1e-14)
    mv = jax.vmap(lambda x: max_violation(x.reshape(-1), c))(jnp.asarray(cands))
    np.testing.assert_allclose(s.max_violation, mv, atol=1e-15)
    feas = np.asarray(s.feasible)
    assert feas[0] == (float(max_violation(jnp.zeros(12), c)) <= scoring.FEASIBLE_TOL)
    if feas.any():
        masked = np.where(feas, np.asarray(s.objective), np.inf)
        assert int(s.best) == int(np.argmin(masked))
        assert float(s.best_objective) == masked.min()
    assert bool(c.cone_active) == (stretch > 1.1)


@pytest.mark.parametrize("kernel", scoring.KERNELS)
@pytest.mark.parametrize("obstacles", [True, False])
def test_each_kernel_equals_the_objective_one_by_one(obstacles, kernel):
    # Both chunk kernels run here -- "fused" (reductions, (C, K, 3) projection) and "cpu", the
    # default on every backend (matrix-vector sums, pairwise maximum, (3, C, K) projection) --
    # against the controller's own objective and the plain constraint functions.
    rng = np.random.default_rng(7 + obstacles)
    ctrl, state, desired, weights = _rope_problem(rng, 1.25, obstacles)
    problem = make_problem(ctrl.spec, state, desired, weights)
    cands = _candidates(rng, 2, 37, scale=0.15)
    obj, viol = jax.jit(lambda b: scoring._chunk(problem, b, kernel))(jnp.asarray(cands))
    e = _objectives(ctrl, state, desired, weights, cands)
    np.testing.assert_allclose(obj, e, rtol=1e-12, atol=1e-14)
    mv = jax.vmap(lambda x: max_violation(x.reshape(-1), problem.constraints))(jnp.asarray(cands))
    np.testing.assert_allclose(viol, mv, atol=1e-15)
    assert scoring.DEFAULT_KERNEL == "cpu"
    with pytest.raises(ValueError, match="kernel: expected one of"):
        scoring._chunk(problem, jnp.asarray(cands), "gpu")


def test_default_chunk_by_backend_gives_the_same_scores():
    assert scoring.default_chunk("cpu") == scoring.CPU_CHUNK == 256
    assert scoring.default_chunk("gpu") == scoring.CHUNK == 65536
    assert scoring.default_chunk() == scoring.default_chunk(jax.default_backend())
    rng = np.random.default_rng(11)
    ctrl, state, desired, weights = _rope_problem(rng)
    problem = make_problem(ctrl.spec, state, desired, weights)
    cands = _candidates(rng, 2, 600, scale=0.15)  # three chunks of 256, the last one padded
    auto, whole = score(problem, cands), score(problem, cands, chunk=600)
    np.testing.assert_allclose(auto.objective, whole.objective, rtol=1e-13, atol=1e-15)
    np.testing.assert_array_equal(auto.feasible, whole.feasible)
    assert int(auto.best) == int(whole.best)


def test_objective_near_obstacles_equals_full_projection_inside_the_ball():
    """Only points within one step's reach are projected; inside the velocity ball that is exact."""
    rng = np.random.default_rng(3)
    ctrl, state, desired, weights = _rope_problem(rng)
    # The table 1 mm below the lowest point: within one step's reach of some points only.
    table = ob.Plane([0, 0, float(np.asarray(state.points)[:, 2].min()) - 0.001], [0, 0, 1])
    sphere = ctrl.spec.obstacles[1]
    ctrl = dj.NewController(
        ctrl.obj,
        ctrl.pairs,
        obstacles=(table, sphere),
        gripper_obstacles=(sphere,),
        settings=SETTINGS,
    )
    problem = make_problem(ctrl.spec, state, desired, weights)
    assert 0 < int(np.sum(np.asarray(problem.near) >= 0)) < state.points.shape[0]
    c = problem.constraints
    x = sample_feasible(jax.random.PRNGKey(0), c, 50).reshape(50, 2, 6)
    # and on the ball's boundary, every gripper as fast as C allows, straight down into the
    # table: each point then moves as far as it can in the step
    down = np.zeros((2, 6))
    down[:, 2] = -float(c.radius)
    edge = x / jnp.linalg.norm(x, axis=-1, keepdims=True) * c.radius
    x = jnp.concatenate([x, edge, jnp.asarray(down)[None]])
    s = score(problem, x)
    e = _objectives(ctrl, state, desired, weights, x)
    np.testing.assert_allclose(s.objective, e, rtol=1e-12, atol=1e-14)


def test_near_point_zero_with_padding_keeps_its_projection():
    """Regression: the near list is padded with -1, which maps to index 0; a valid near point 0
    must still be projected and must not also count unprojected."""
    rng = np.random.default_rng(5)
    ctrl, state, desired, weights = _rope_problem(rng, obstacles=False)
    p0 = np.asarray(state.points)[0]
    obs = (ob.Sphere(p0 - np.array([0.0, 0.0, 0.1005]), 0.1),)  # 0.5 mm below point 0
    ctrl = dj.NewController(ctrl.obj, ctrl.pairs, obstacles=obs, settings=SETTINGS)
    # padded as the sampling controller pads its lists (to at least MIN_NEAR entries)
    near = scoring.near_points(ctrl.spec, state, minimum=8)
    assert 0 in near[near >= 0] and (near < 0).any(), near
    d, w = jnp.asarray(desired), jnp.asarray(weights)
    problem = jax.jit(scoring.problem_core)(ctrl.spec, state, d, w, near)
    assert float(problem.far_weights[0]) == 0.0
    x = sample_feasible(jax.random.PRNGKey(1), problem.constraints, 40).reshape(40, 2, 6)
    x = x.at[:, 0, 2].set(-jnp.abs(x[:, 0, 2]))  # gripper 0 moves down: point 0 meets the sphere
    s = score(problem, x)
    e = _objectives(ctrl, state, desired, weights, x)
    np.testing.assert_allclose(s.objective, e, rtol=1e-12, atol=1e-14)


def test_near_list_without_obstacles_changes_nothing():
    """A near list handed to problem_core without obstacles projects nothing and must keep
    every point in the objective."""
    rng = np.random.default_rng(6)
    ctrl, state, desired, weights = _rope_problem(rng, obstacles=False)
    w = jnp.asarray(weights)
    d = jnp.asarray(desired)
    plain = scoring.problem_core(ctrl.spec, state, d, w, np.zeros(0, np.int32))
    listed = scoring.problem_core(ctrl.spec, state, d, w, np.arange(8, dtype=np.int32))
    x = _candidates(rng, 2, 16, scale=0.1)
    np.testing.assert_array_equal(score(listed, x).objective, score(plain, x).objective)


def test_cloth_problem_and_float32():
    rng = np.random.default_rng(4)
    pts, rest, grasp, pos, rot = cloth_case(rng)
    obj = dj.DeformableObject.create(rest, grasp)
    rest_pos = dj.cloth_rest_positions(6, 5, 0.3, 0.25)
    ctrl = dj.NewController(obj, dj.stretching_pairs(rest_pos, rest, grasp), settings=SETTINGS)
    state = dj.ObjectState.create(pts, pos, rot)
    desired = 0.05 * rng.standard_normal(pts.shape)
    cands = _candidates(rng, 2, 20, 0.1)
    s64 = score(make_problem(ctrl.spec, state, desired), cands)
    state32 = dj.ObjectState.create(*(np.asarray(a, np.float32) for a in (pts, pos, rot)))
    p32 = make_problem(ctrl.spec, state32, desired.astype(np.float32))
    s32 = score(p32, cands.astype(np.float32))
    assert s32.objective.dtype == jnp.float32
    np.testing.assert_allclose(s32.objective, s64.objective, rtol=2e-5)


def test_sampled_twists_lie_in_balls_and_cones():
    rng = np.random.default_rng(5)
    ctrl, state, desired, weights = _rope_problem(rng, stretch=1.3)
    c = make_problem(ctrl.spec, state, desired, weights).constraints
    assert bool(c.cone_active)
    x = sample_feasible(jax.random.PRNGKey(1), c, 400)
    viol = jax.vmap(lambda t: violations(t, c))(x)
    # Balls and cones (the collision half-spaces are left to the scoring).
    num_ball, num_half = c.num_balls, c.halfspace_normal.shape[0]
    assert c.cone_gripper.shape[0] > 0
    np.testing.assert_array_less(np.asarray(viol[:, :num_ball]), 1e-12)
    np.testing.assert_array_less(np.asarray(viol[:, num_ball + num_half :]), 1e-12)
    assert np.asarray(x).std() > 0.1 * float(c.radius)  # not collapsed onto a point


def test_sampling_controller_commands_are_feasible_and_reproducible():
    rng = np.random.default_rng(6)
    ctrl, state, desired, weights = _rope_problem(rng, stretch=1.2)
    a = SamplingController(ctrl, SamplingSettings(num_samples=64, num_refine=2), seed=3)
    b = SamplingController(ctrl, SamplingSettings(num_samples=64, num_refine=2), seed=3)
    c = make_problem(ctrl.spec, state, desired, weights).constraints
    # The checks as compiled programs (eagerly, each operation would compile on its own).
    objective, violation = jax.jit(dj.controller_objective), jax.jit(max_violation)
    x_new, _ = ctrl(state, desired, weights)
    e_new = objective(ctrl.spec, state, desired, weights, x_new)
    for _ in range(2):
        xa, info = a(state, desired, weights)
        xb, _ = b(state, desired, weights)
        np.testing.assert_array_equal(xa, xb)
        assert float(violation(xa.reshape(-1), c)) <= 1e-7
        assert float(info.objective_end) <= float(info.objective_start) + 1e-12
        # no worse than the new controller's own command
        e_s = objective(ctrl.spec, state, desired, weights, xa)
        assert float(e_s) <= float(e_new) + 1e-6
        # the refinement's objective (the search's, with the state's Eq. 9 terms made once) is
        # the controller objective at the command it returns
        np.testing.assert_allclose(float(info.objective_end), float(e_s), rtol=1e-12)


def test_sampling_refinement_objective_is_the_controller_objective_where_eq9_acts():
    """Desired motion into the table: Eq. 9 changes the predicted velocities at the command,
    and the objective the refinement reports there is the controller objective (the full
    model with Eq. 9 on every point), not the unprojected one."""
    rng = np.random.default_rng(11)
    ctrl, state, desired, weights = _rope_problem(rng, obstacles=False)
    table = ob.Plane([0, 0, float(np.asarray(state.points)[:, 2].min()) - 0.0005], [0, 0, 1])
    bare = ctrl
    ctrl = dj.NewController(
        ctrl.obj, ctrl.pairs, obstacles=(table,), gripper_obstacles=(), settings=SETTINGS
    )
    desired = desired + np.array([0.0, 0.0, -0.3])
    controller = SamplingController(ctrl, SamplingSettings(num_samples=32, num_refine=2), seed=5)
    x, info = controller(state, desired, weights)
    objective = jax.jit(dj.controller_objective)
    e = float(objective(ctrl.spec, state, desired, weights, x))
    e_unprojected = float(objective(bare.spec, state, desired, weights, x))
    assert int(info.status) == int(dj.Status.SOLVED)
    assert abs(e - e_unprojected) > 1e-2 * e  # Eq. 9 acts at this command
    np.testing.assert_allclose(float(info.objective_end), e, rtol=1e-12)


def test_sampling_controller_pads_the_near_points_without_changing_its_command():
    """The controller pads the near points with -1 (to MIN_NEAR or all points) so that a run
    compiles for a few sizes only; its commands must equal those of the unpadded call -- with
    some points near the table, and with none."""
    rng = np.random.default_rng(8)
    ctrl, state, desired, weights = _rope_problem(rng, obstacles=False)
    table = ob.Plane([0, 0, float(np.asarray(state.points)[:, 2].min()) - 0.0005], [0, 0, 1])
    ctrl = dj.NewController(ctrl.obj, ctrl.pairs, obstacles=(table,), settings=SETTINGS)
    up = np.array([0.0, 0.0, 0.5])
    lifted = dj.ObjectState.create(
        np.asarray(state.points) + up, np.asarray(state.gripper_pos) + up, state.gripper_rot
    )
    settings = SamplingSettings(num_samples=32, num_refine=2)
    controller = SamplingController(ctrl, settings, seed=4)
    direct = jax.jit(sampling_control, static_argnames=("settings",))
    key = jax.random.PRNGKey(4)
    for call, st in enumerate((state, lifted)):
        near = np.asarray(scoring.near_points(ctrl.spec, st))
        assert (near.shape[0] > 0) == (call == 0)  # some points near the table, then none
        x, info = controller(st, desired, weights)
        d = (jnp.asarray(desired), jnp.asarray(weights))
        xd, infod = direct(ctrl.spec, st, *d, near, jax.random.fold_in(key, call), settings)
        np.testing.assert_allclose(x, xd, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(info.objective_end, infod.objective_end, rtol=1e-9)


def test_bad_input():
    rng = np.random.default_rng(7)
    ctrl, state, desired, weights = _rope_problem(rng)
    with pytest.raises(ValueError, match="desired"):
        make_problem(ctrl.spec, state, desired[:3])
    with pytest.raises(ValueError, match="weights"):
        make_problem(ctrl.spec, state, desired, -weights)
    with pytest.raises(ValueError, match="spec"):
        make_problem(ctrl, state, desired)
    problem = make_problem(ctrl.spec, state, desired)
    with pytest.raises(ValueError, match="candidates"):
        score(problem, np.zeros((4, 3, 6)))
    with pytest.raises(ValueError, match="candidates"):
        score(problem, np.full((4, 2, 6), np.nan))
    with pytest.raises(ValueError, match="chunk"):
        score(problem, np.zeros((4, 2, 6)), chunk=0)
    with pytest.raises(ValueError, match="num_refine"):
        SamplingSettings(num_samples=4, num_refine=9)


def test_non_finite_jax_candidates_are_infeasible_and_never_best():
    """JAX-array candidates are not read back for a value check: a NaN or inf candidate comes
    out infeasible and is never chosen, the others are scored as without it."""
    rng = np.random.default_rng(11)
    ctrl, state, desired, weights = _rope_problem(rng, obstacles=False)
    problem = make_problem(ctrl.spec, state, desired, weights)
    # Inside the balls and the (active) cones: every clean candidate is feasible.
    x = sample_feasible(jax.random.PRNGKey(0), problem.constraints, 12)
    cands = np.asarray(x).reshape(12, 2, 6)
    clean = score(problem, jnp.asarray(cands))
    assert bool(np.all(np.asarray(clean.feasible)))
    best = int(clean.best)
    bad = cands.copy()
    bad[best, 0, 0] = np.nan
    bad[(best + 1) % 12, 1, 4] = np.inf
    s = score(problem, jnp.asarray(bad))
    assert not bool(s.feasible[best]) and not bool(s.feasible[(best + 1) % 12])
    assert int(s.best) not in (best, (best + 1) % 12) and np.isfinite(float(s.best_objective))
    keep = np.setdiff1d(np.arange(12), [best, (best + 1) % 12])
    np.testing.assert_array_equal(np.asarray(s.objective)[keep], np.asarray(clean.objective)[keep])


@pytest.mark.parametrize("kernel", scoring.KERNELS)
def test_scores_over_tables_and_walls_equal_the_objective_one_by_one(kernel):
    # Obstacles that are all half-spaces take the CPU kernel's elementwise Eq. 9
    # (obstacles.project_given_planes); a table 1 mm under the lowest point and a wall beside
    # the rope put points within a step's reach of both.
    rng = np.random.default_rng(5)
    pts, rest, grasp, pos, rot = rope_case(rng, num_points=14)
    pos = pts[[0, -1]] + 0.001 * rng.standard_normal((2, 3))
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(dj.rope_rest_positions(14, 0.02), rest, grasp)
    table = ob.Plane([0, 0, pts[:, 2].min() - 0.001], [0, 0, 1])
    wall = ob.Plane([pts[:, 0].max() + 0.001, 0, 0], [-1, 0, 0])
    ctrl = dj.NewController(obj, pairs, obstacles=(table, wall), settings=SETTINGS)
    state = dj.ObjectState.create(pts, pos, rot)
    desired = 0.05 * rng.standard_normal(pts.shape)
    problem = make_problem(ctrl.spec, state, desired)
    assert int(np.sum(np.asarray(problem.near) >= 0)) >= 2
    cands = _candidates(rng, 2, 37, scale=0.15)
    cands[1, :, 2] = -0.2  # straight down into the table
    obj_k, _ = jax.jit(lambda b: scoring._chunk(problem, b, kernel))(jnp.asarray(cands))
    e = _objectives(ctrl, state, desired, None, cands)
    np.testing.assert_allclose(obj_k, e, rtol=1e-12, atol=1e-14)
