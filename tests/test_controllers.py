"""Constraints, both projection backends (vs cvxpy + Clarabel), the new and benchmark controllers."""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dirigid_jax as dj
from dirigid_jax import controllers as ctl
from dirigid_jax import obstacles as ob
from dirigid_jax.constraints import ConstraintSet, ConstraintSettings
from dirigid_jax.constraints import max_violation as _max_violation
from dirigid_jax.optimize import central_gradient
from dirigid_jax.projection import (
    FEASIBILITY_TOL,
    ClarabelProjector,
    project,
    project_ball_halfspace,
    project_dykstra,
    project_in_jit,
    separable,
)
from dirigid_jax.results import Status
from tests import reference as ref

# The feasibility checks as one compiled program (eagerly each operation compiles on its own).
max_violation = jax.jit(_max_violation)

# Every returned command must lie in C within this (velocity units); the projections are solved
# to 1e-9 (Dykstra) and 1e-10 (Clarabel), so this leaves two orders of margin.
COMMAND_TOL = 1e-7
# Agreement of the two backends with each other and with the cvxpy + Clarabel oracle. Ours: Dykstra
# stops at exact fixed points, the Clarabel backend is Newton-polished (measured within 2.3e-8 of
# them over 120 random sets). The oracle is the epigraph SOCP (min t s.t. |x - x0| <= t) solved to
# 1e-12: within 4.4e-7 of the exact answers on these 30 sets (1.1e-6 on 2 of 60 further seeds;
# the QP form of the same oracle stalled at 3e-6).
BACKEND_TOL = 1e-6
REFERENCE_TOL = 1e-6

P = 15
REST_POS = dj.rope_rest_positions(P, 0.02)
REST = dj.euclidean_rest_distances(REST_POS)
GRASP = dj.grasp_from_indices(P, [[0], [P - 1]])
OBJ = dj.DeformableObject.create(REST, GRASP)
PAIRS = dj.stretching_pairs(REST_POS, REST, GRASP)
OBSTACLES = (ob.Plane([0, 0, -0.03], [0, 0, 1]), ob.Sphere([0.14, 0.0, 0.06], 0.03))
SETTINGS = ConstraintSettings(dt=0.01, dq_max=0.002, l_c=0.023, gamma_s=1.1, s_s=0.4)
CONTROLLERS = {
    b: ctl.NewController(OBJ, PAIRS, obstacles=OBSTACLES, settings=SETTINGS, backend=b)
    for b in ("jax", "clarabel")
}


def _state(rng, stretch, lift):
    """Rope points scaled by ``stretch`` along x, wiggled; gripper heights set by ``lift``."""
    pts = REST_POS * np.array([stretch, 1.0, 1.0]) + 0.003 * rng.standard_normal(REST_POS.shape)
    pos = pts[[0, -1]].copy()
    pos[:, 2] += lift
    rot = np.stack([np.eye(3)] * 2)
    return dj.ObjectState.create(pts, pos, rot)


def _desired(rng):
    d = 0.2 * rng.standard_normal((P, 3))
    d[:, 0] += np.linspace(-0.3, 0.3, P)  # pull the ends apart: fights the stretching cones
    return d


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    stretch=st.sampled_from([0.9, 1.0, 1.2, 1.3]),
    lift=st.sampled_from([-0.006, 0.0, 0.01, 0.3]),
)
def test_commands_lie_in_feasible_set(seed, stretch, lift):
    rng = np.random.default_rng(seed)
    state = _state(rng, stretch, lift)
    desired = _desired(rng)
    c = CONTROLLERS["jax"].constraints(state)
    assert bool(c.cone_active) == (float(dj.stretch_ratio(state.points, REST)) > 1.1)
    for backend in ("jax", "clarabel") if seed % 4 == 0 else ("jax",):
        q, info = CONTROLLERS[backend](state, desired)
        x = jnp.ravel(q)
        if int(info.status) == Status.INFEASIBLE:
            assert float(jnp.abs(x).max()) == 0.0
            continue
        assert int(info.status) in (Status.SOLVED, Status.FALLBACK)
        assert float(max_violation(x, c)) <= COMMAND_TOL
        if float(max_violation(jnp.zeros(12), c)) <= 0.0:  # e(0) is a bound only if 0 is in C
            assert float(info.objective_end) <= float(info.objective_start) + 1e-15


def test_eq9_is_skipped_exactly_where_no_point_can_reach_an_obstacle():
    """Far from every obstacle (the gate closed) the controller equals the one whose model sees
    no obstacles, to the bit; with the rope lowered onto the plane (the gate open) the
    projection acts and the command differs."""
    from dirigid_jax.models import reach_bound

    rng = np.random.default_rng(5)
    blind = CONTROLLERS["jax"].replace(obstacles=(), gripper_obstacles=OBSTACLES)
    for drop, gate_open in ((0.0, False), (0.03 - 1e-4, True)):
        state = _state(rng, 1.0, 0.01)
        pts = np.asarray(state.points) - np.array([0.0, 0.0, drop])
        pos = np.asarray(state.gripper_pos) + np.array([0.0, 0.0, 0.05])  # grippers clear
        state = dj.ObjectState.create(pts, pos, np.asarray(state.gripper_rot))
        sdf = np.array([float(ob.distance_and_normal(OBSTACLES, jnp.asarray(p))[0]) for p in pts])
        reach = SETTINGS.dt * np.asarray(
            reach_bound(dj.DirectionalRigidity(), OBJ, state, SETTINGS.radius)
        )
        assert bool(np.any(sdf <= reach)) == gate_open
        desired = _desired(rng)
        desired[:, 2] -= 0.3  # push the points down, into the plane
        # The search's objective (state terms made once, the gate) is the public one, squared,
        # on the velocity ball (the twists the search evaluates).
        spec = CONTROLLERS["jax"].spec
        w = jnp.ones(P)
        f2 = jax.jit(ctl.loop_objective2(spec, state, jnp.asarray(desired), w, SETTINGS.radius))
        for _ in range(5):
            x = rng.standard_normal(12)
            x *= SETTINGS.radius * rng.uniform(0, 1) / np.linalg.norm(x)
            want = float(dj.controller_objective(spec, state, jnp.asarray(desired), w, x)) ** 2
            np.testing.assert_allclose(float(f2(jnp.asarray(x))), want, rtol=1e-12)
        q, info = CONTROLLERS["jax"](state, desired)
        q0, info0 = blind(state, desired)
        if gate_open:
            assert np.any(np.asarray(q) != np.asarray(q0))
        else:
            np.testing.assert_array_equal(np.asarray(q), np.asarray(q0))
            assert float(info.objective_end) == float(info0.objective_end)


def _random_set(rng, n_grippers=2, cones=True, offset=0.05, bound=dj.VelocityBound.PER_GRIPPER):
    n = 6 * n_grippers
    normals = rng.standard_normal((n_grippers, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    a = np.zeros((n_grippers, n))
    for g in range(n_grippers):
        a[g, 6 * g : 6 * g + 3] = -normals[g]
    # Negative offsets (a gripper that must move away) only without cones: with cones they can
    # empty C, which test_infeasible_set_gives_status_and_zero_motion covers.
    b = rng.uniform(0.0 if cones else -offset, 0.2, n_grippers)
    u = rng.standard_normal((2, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return ConstraintSet(
        radius=jnp.asarray(0.2),
        halfspace_normal=jnp.asarray(a),
        halfspace_offset=jnp.asarray(b),
        cone_gripper=jnp.asarray([0, 1]),
        cone_axis=jnp.asarray(u),
        cone_active=jnp.asarray(cones),
        cone_cos=0.4,
        num_grippers=n_grippers,
        bound=bound,
    )


def _ball_blocks(c: ConstraintSet):
    n = c.dim
    if c.bound is dj.VelocityBound.PER_GRIPPER:
        return [slice(6 * g, 6 * g + 6) for g in range(c.num_grippers)]
    return [slice(0, n)]


def _cvxpy_projection(x0, c: ConstraintSet):
    """Reference: cvxpy + Clarabel, epigraph form with explicit second-order cones."""
    n = x0.shape[0]
    x = cp.Variable(n)
    t = cp.Variable()
    cons = [cp.SOC(cp.Constant(float(c.radius)), x[sl]) for sl in _ball_blocks(c)]
    a = np.asarray(c.halfspace_normal)
    b = np.asarray(c.halfspace_offset)
    cons += [a[h] @ x <= b[h] for h in range(a.shape[0])]
    if bool(c.cone_active):
        for m, g in enumerate(np.asarray(c.cone_gripper)):
            v = x[6 * g : 6 * g + 3]
            cons.append(cp.SOC(np.asarray(c.cone_axis)[m] @ v, c.cone_cos * v))
    prob = cp.Problem(cp.Minimize(t), [*cons, cp.SOC(t, x - x0)])
    prob.solve(
        solver=cp.CLARABEL,
        tol_gap_abs=1e-12,
        tol_gap_rel=1e-12,
        tol_feas=1e-12,
        tol_ktratio=1e-12,
        static_regularization_constant=1e-12,
        iterative_refinement_reltol=1e-15,
        iterative_refinement_abstol=1e-15,
    )
    return prob.status, (None if x.value is None else x.value), cons, float(t.value)


def _multiplier(con):
    d = con.dual_value
    return float(np.ravel(d[0] if isinstance(d, list) else d)[0])


# Seeds of _random_set (cones on) whose projection Dykstra's sweeps do not finish within their
# cap (all such seeds among 0-92, found by a search; the "jax" backend falls back to Clarabel there).
DYKSTRA_CAP_SEEDS = (24, 52, 65, 92)


def test_dykstra_backend_is_dykstra_alone_and_says_where_it_stops():
    stopped = 0
    for seed in DYKSTRA_CAP_SEEDS:
        rng = np.random.default_rng(seed)
        c = _random_set(rng, cones=True)
        x0 = rng.standard_normal(12) * rng.choice([0.05, 0.3, 1.0])
        alone = project(x0, c, backend="dykstra")
        sweeps = project_dykstra(jnp.asarray(x0), c)
        with_fallback = project(x0, c, backend="jax")
        assert int(alone.status) == int(sweeps.status)
        # The same sweeps, compiled as one branch of the closed form's lax.cond (the cones are
        # active here, so that branch runs): equal to rounding, as XLA may fuse them differently.
        np.testing.assert_allclose(np.asarray(alone.x), np.asarray(sweeps.x), rtol=0, atol=1e-15)
        if int(alone.status) == Status.NOT_CONVERGED:
            stopped += 1
            assert int(with_fallback.status) == Status.FALLBACK
        else:
            assert int(alone.status) == Status.SOLVED
            assert int(with_fallback.status) == Status.SOLVED
    assert stopped >= 1  # the cap is met somewhere, so the status is exercised


def test_dykstra_backend_compiles_without_a_host_callback_and_gives_the_same_command():
    rng = np.random.default_rng(3)
    state = _state(rng, 1.0, 0.01)
    desired = jnp.asarray(_desired(rng))
    weights = jnp.ones(P)
    warm = jnp.zeros(12)
    alone = CONTROLLERS["jax"].replace(backend="dykstra")

    def program(ctrl):
        args = (ctrl.spec, state, desired, weights, warm)
        return jax.jit(ctl.new_control).lower(*args).as_text().lower()

    # JAX's persistent compilation cache refuses programs with host callbacks.
    assert "callback" in program(CONTROLLERS["jax"])
    assert "callback" not in program(alone)
    q_j, info_j = CONTROLLERS["jax"](state, desired)
    q_d, info_d = alone(state, desired)
    assert int(info_j.status) == Status.SOLVED and int(info_d.status) == Status.SOLVED
    np.testing.assert_allclose(np.asarray(q_d), np.asarray(q_j), atol=1e-12)


@pytest.mark.parametrize("bound", list(dj.VelocityBound))
@pytest.mark.parametrize("seed", range(15))
def test_projection_backends_match_cvxpy_and_kkt(seed, bound):
    rng = np.random.default_rng(seed)
    c = _random_set(rng, cones=seed % 3 != 0, bound=bound)
    x0 = rng.standard_normal(12) * rng.choice([0.05, 0.3, 1.0])
    status, x_ref, cons, dist = _cvxpy_projection(x0, c)
    # "optimal_inaccurate" is cvxpy's name for Clarabel's AlmostSolved at these tight tolerances.
    assert status in ("optimal", "optimal_inaccurate")
    results = {b: project(x0, c, backend=b) for b in dj.Backend}
    np.testing.assert_allclose(
        results[dj.Backend.JAX].x, results[dj.Backend.CLARABEL].x, atol=BACKEND_TOL
    )
    balls = _ball_blocks(c)
    for res in results.values():
        assert int(res.status) in (Status.SOLVED, Status.FALLBACK)
        x = np.asarray(res.x)
        np.testing.assert_allclose(x, x_ref, atol=REFERENCE_TOL)
        assert float(max_violation(jnp.asarray(x), c)) <= 1e-8
        # KKT with the reference multipliers: stationarity and complementary slackness.
        # Epigraph multipliers mu relate to the QP's by lambda = mu * |x - x0| (= t at optimum).
        lam = [dist * _multiplier(k) for k in cons]
        grad = x - x0
        comp = []
        for k, sl in enumerate(balls):
            xb = np.zeros(12)
            xb[sl] = x[sl]
            grad = grad + lam[k] * xb / max(np.linalg.norm(xb), 1e-300)
            comp.append(lam[k] * (np.linalg.norm(xb) - float(c.radius)))
        nb = len(balls)
        a, b = np.asarray(c.halfspace_normal), np.asarray(c.halfspace_offset)
        for h in range(a.shape[0]):
            grad = grad + lam[nb + h] * a[h]
            comp.append(lam[nb + h] * (a[h] @ x - b[h]))
        at_apex = False
        if bool(c.cone_active):
            for m, g in enumerate(np.asarray(c.cone_gripper)):
                v = x[6 * g : 6 * g + 3]
                u = np.asarray(c.cone_axis)[m]
                nv = np.linalg.norm(v)
                k = nb + a.shape[0] + m
                comp.append(lam[k] * (c.cone_cos * nv - u @ v))
                if nv > 1e-7:
                    gv = np.zeros(12)
                    gv[6 * g : 6 * g + 3] = c.cone_cos * v / nv - u
                    grad = grad + lam[k] * gv
                elif lam[k] > 1e-9:
                    at_apex = True  # non-smooth point: checked by the variational inequality
        assert min(lam) >= -1e-7
        assert np.abs(comp).max() < 1e-6
        if not at_apex:
            assert np.abs(grad).max() < 1e-5
        # Optimality without multipliers: (x0 - x) . (y - x) <= 0 for feasible y.
        ys = rng.standard_normal((400, 12)) * 0.1
        for y in ys:
            if float(max_violation(jnp.asarray(y), c)) <= 0.0:
                assert (x0 - x) @ (y - x) <= 1e-7


def _ball_halfspace_case(x0, c) -> str:
    """Which of the closed form's four answers applies (plain NumPy, per the textbook cases)."""
    r = float(c.radius)
    a, b = np.asarray(c.halfspace_normal), np.asarray(c.halfspace_offset)
    cases = []
    for g in range(c.num_grippers):
        y, ag = x0[6 * g : 6 * g + 6], a[g, 6 * g : 6 * g + 6]
        if np.linalg.norm(y) <= r and ag @ y <= b[g]:
            cases.append("inside")
        elif np.linalg.norm(y - max(ag @ y - b[g], 0.0) / (ag @ ag) * ag) <= r:
            cases.append("half-space")
        elif ag @ (y * min(1.0, r / np.linalg.norm(y))) <= b[g]:
            cases.append("ball")
        else:
            cases.append("circle")
    return ",".join(cases)


def test_closed_form_projection_is_the_nearest_point_of_each_ball_and_half_space():
    # Offsets down to -0.3 (a gripper that must move away, down to an empty C) and starts from
    # inside to far outside: every one of the closed form's four answers and empty sets.
    seen, empty = set(), 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        c = _random_set(rng, cones=False, offset=0.3)
        x0 = rng.standard_normal(12) * rng.choice([0.05, 0.3, 1.0])
        assert bool(separable(c))
        res = project(x0, c, backend="jax")
        closed = project_ball_halfspace(jnp.asarray(x0), c)
        np.testing.assert_array_equal(np.asarray(res.x), np.asarray(closed.x))
        assert int(res.iterations) == 0  # no sweep ran: the closed form answered
        if np.any(np.asarray(c.halfspace_offset) < -float(c.radius)):
            assert int(res.status) == Status.INFEASIBLE
            np.testing.assert_array_equal(np.asarray(res.x), 0.0)
            empty += 1
            continue
        assert int(res.status) == Status.SOLVED
        seen.update(_ball_halfspace_case(x0, c).split(","))
        status, x_ref, _, _ = _cvxpy_projection(x0, c)
        assert status in ("optimal", "optimal_inaccurate")
        np.testing.assert_allclose(np.asarray(res.x), x_ref, atol=REFERENCE_TOL)
        assert float(max_violation(res.x, c)) <= 1e-15
        sweeps = project_dykstra(jnp.asarray(x0), c)
        if int(sweeps.status) == Status.SOLVED:
            np.testing.assert_allclose(np.asarray(res.x), np.asarray(sweeps.x), atol=1e-10)
    assert seen == {"inside", "half-space", "ball", "circle"} and empty >= 1


def test_closed_form_projection_at_its_singular_points():
    a = np.zeros((2, 12))
    a[0, 2] = -1.0  # gripper 0: a table below, v_z >= -b
    base = _random_set(np.random.default_rng(0), cones=False)

    def with_rows(rows, offsets):  # base: radius 0.2, cones off
        return dataclasses.replace(
            base, halfspace_normal=jnp.asarray(rows), halfspace_offset=jnp.asarray(offsets)
        )

    cases = [
        (np.zeros(12), with_rows(a, [0.1, 0.0])),  # the centre: itself
        (-np.eye(12)[2], with_rows(a, [0.2, 0.0])),  # along -a, the plane tangent to the ball
        (-np.eye(12)[2], with_rows(a, [-0.2, 0.0])),  # C one point, v = (0, 0, 0.2)
        (np.eye(12)[2], with_rows(a, [0.1, 0.0])),  # along a, the plane cuts the ball
        (np.ones(12), with_rows(np.zeros((2, 12)), [0.0, 0.1])),  # empty rows: the balls alone
    ]
    for x0, c in cases:
        res = project(x0, c, backend="jax")
        assert int(res.status) == Status.SOLVED and int(res.iterations) == 0
        x = np.asarray(res.x)
        assert np.all(np.isfinite(x))
        assert float(max_violation(res.x, c)) <= 1e-15
        ref_x = np.asarray(project(x0, c, backend="clarabel").x)
        np.testing.assert_allclose(x, ref_x, atol=REFERENCE_TOL)


def test_separable_is_decided_by_the_shapes_the_rows_and_the_cones():
    c = _random_set(np.random.default_rng(0), cones=False)
    assert bool(separable(c))
    assert not bool(separable(_random_set(np.random.default_rng(0), cones=True)))
    joint = _random_set(np.random.default_rng(0), cones=False, bound=dj.VelocityBound.JOINT)
    assert separable(joint) is False  # one ball over both grippers: known at trace time
    a = np.zeros((2, 12))
    a[0, 0], a[1, 0] = 1.0, -1.0  # both rows on gripper 0
    shared = dataclasses.replace(
        c, halfspace_normal=jnp.asarray(a), halfspace_offset=jnp.asarray([0.1, 0.1])
    )
    assert not bool(separable(shared))
    res = project(np.ones(12), shared, backend="jax")  # Dykstra's sweeps answer instead
    assert int(res.status) == Status.SOLVED and int(res.iterations) > 0


@pytest.mark.parametrize("backend", ["jax", "dykstra"])
def test_projection_in_jit_composes_with_vmap_over_twists_and_over_sets(backend):
    # Over twists the set is shared (its lax.cond stays a branch); over sets half have an active
    # cone, so the batched predicate runs both branches and selects: each item as alone.
    rng = np.random.default_rng(7)
    sets = [_random_set(rng, cones=bool(k % 2), offset=0.05) for k in range(6)]
    x0 = jnp.asarray(rng.standard_normal((6, 12)) * 0.3)
    one = jax.jit(lambda x, c: project_in_jit(x, c, backend))
    over_x = jax.jit(jax.vmap(lambda x: project_in_jit(x, sets[0], backend)))(x0)
    batched = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sets)
    over_c = jax.jit(jax.vmap(lambda x, c: project_in_jit(x, c, backend)))(x0, batched)
    for k in range(6):
        alone_x, alone_c = one(x0[k], sets[0]), one(x0[k], sets[k])
        assert int(over_x.status[k]) == int(alone_x.status) == Status.SOLVED
        assert int(over_c.status[k]) == int(alone_c.status)
        np.testing.assert_allclose(np.asarray(over_x.x[k]), np.asarray(alone_x.x), atol=1e-15)
        np.testing.assert_allclose(np.asarray(over_c.x[k]), np.asarray(alone_c.x), atol=1e-12)


# Seeds of _random_set(cones=False, offset=0.3) whose projection Clarabel at 1e-14 stopped with
# NumericalError or InsufficientProgress (found by a search over 400 seeds).
CLARABEL_RETRY_SEEDS = (46, 71, 126)


def test_clarabel_retries_a_numerical_stop_at_a_looser_tolerance():
    for seed in CLARABEL_RETRY_SEEDS:
        rng = np.random.default_rng(seed)
        c = _random_set(rng, cones=False, offset=0.3)
        x0 = rng.standard_normal(12) * rng.choice([0.05, 0.3, 1.0])
        projector = ClarabelProjector()
        x, status, _ = projector.solve(
            x0,
            float(c.radius),
            np.asarray(c.halfspace_normal),
            np.asarray(c.halfspace_offset),
            np.asarray(c.cone_gripper),
            np.asarray(c.cone_axis),
            c.cone_cos,
            False,
        )
        assert projector.retries == 1
        assert status == Status.SOLVED
        exact = np.asarray(project_ball_halfspace(jnp.asarray(x0), c).x)
        np.testing.assert_allclose(x, exact, atol=REFERENCE_TOL)


def test_float32_stretch_screen_gives_the_same_commands():
    rest_pos = dj.cloth_rest_positions(20, 20, 0.4, 0.4)
    rest = dj.euclidean_rest_distances(rest_pos)
    corners = rest_pos[[0, 19 * 20]]
    grasp = dj.grasp_from_radius(rest_pos, corners, 0.025)
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    table = ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    c = ctl.NewController(obj, pairs, obstacles=table, settings=ConstraintSettings(gamma_s=1.25))
    assert c.spec.stretch_screen is not None
    exact = dataclasses.replace(c.spec, stretch_screen=None)
    rng = np.random.default_rng(4)
    seen = set()
    for scale in (0.9, 1.3, 1.5):
        pts = rest_pos * np.array([scale, 1.0, 1.0]) + np.array([0.0, 0.0, 0.3])
        pts = pts + 1e-4 * rng.standard_normal(pts.shape)
        held = np.asarray(grasp)
        pos = np.stack([pts[h].mean(axis=0) for h in held])
        state = dj.ObjectState.create(pts, pos, np.stack([np.eye(3)] * 2))
        d = jnp.asarray(0.05 * rng.standard_normal(pts.shape))
        args = (state, d, jnp.ones(len(pts)), jnp.zeros(12))
        q_s, info_s = ctl.new_control(c.spec, *args)
        q_e, info_e = ctl.new_control(exact, *args)
        np.testing.assert_array_equal(np.asarray(q_s), np.asarray(q_e))
        assert bool(info_s.stretching_active) == bool(info_e.stretching_active)
        seen.add(bool(info_s.stretching_active))
    assert seen == {False, True}
    # replace() with another object makes that object's screen.
    other = dj.DeformableObject.create(rest * 1.1, grasp)
    moved = c.replace(obj=other)
    np.testing.assert_allclose(
        np.asarray(moved.spec.stretch_screen.rest_squared),
        (np.asarray(rest) * 1.1) ** 2,
        rtol=1e-7,
    )


def _reference_projected_gradient(f2, x0, c, step0, opt):
    """The documented loop written plainly (from 0, or its projection where 0 lies outside C):
    a fresh gradient at every iterate (jax.grad), trials
    x + t d (t = step0 shrink^k), each infeasible trial replaced by its projection, the first
    that lowers e accepted; stop on no decrease, a fixed point, rel_tol or the cap."""
    grad = jax.jit(jax.grad(f2))
    e = jax.jit(lambda x: jnp.sqrt(jnp.maximum(f2(x), 0.0)))
    x = np.asarray(x0, float)
    if float(max_violation(jnp.asarray(x), c)) > FEASIBILITY_TOL:
        x = np.asarray(project(x, c, backend="jax").x)  # the start moved into C
    fx = float(e(x))
    its = 0
    for _ in range(opt.max_iterations):
        g = np.asarray(grad(x))
        d = -g / np.linalg.norm(g)
        accepted = False
        step = step0
        for _ in range(opt.max_backtracks + 1):
            trial = x + step * d
            if float(max_violation(jnp.asarray(trial), c)) > FEASIBILITY_TOL:
                trial = np.asarray(project(trial, c, backend="jax").x)
            if np.linalg.norm(trial - x) <= opt.fixed_point_tol * step0:
                break
            f_try = float(e(trial))
            if f_try < fx:
                accepted = True
                break
            step *= opt.shrink
        its += 1
        if not accepted:
            break
        rel = (fx - f_try) / fx
        x, fx = trial, f_try
        if rel < opt.rel_tol:
            break
    return x, fx, its


def test_projected_gradient_equals_the_plain_loop():
    # The jitted while-loops of optimize.py against the documented algorithm written plainly.
    from dirigid_jax.optimize import OptimizerSettings, projected_gradient

    rng = np.random.default_rng(11)
    opt = OptimizerSettings(max_iterations=30)
    for seed in range(4):
        c = _random_set(np.random.default_rng(seed), cones=bool(seed % 2))
        a = jnp.asarray(rng.standard_normal((20, 12)))
        b = jnp.asarray(rng.standard_normal(20))

        def f2(x, a=a, b=b):
            r = a @ x - b
            return jnp.sum(r * r) + 0.3 * jnp.sum(jnp.sin(3.0 * x) ** 2)

        def proj(x, c=c):
            res = project_in_jit(x, c, "jax")
            return res.x, res.status

        def feasible(x, c=c):
            return _max_violation(x, c) <= FEASIBILITY_TOL

        step0 = float(c.radius) / 2.0
        run = jax.jit(projected_gradient, static_argnums=(0, 2, 3, 5))
        got = run(f2, jnp.zeros(12), proj, feasible, step0, opt)
        x_ref, f_ref, its = _reference_projected_gradient(f2, np.zeros(12), c, step0, opt)
        assert int(got.iteration) == its >= 3
        assert int(got.gradient_evals) == its  # one gradient per iteration
        np.testing.assert_allclose(np.asarray(got.x), x_ref, rtol=0, atol=1e-12)
        assert abs(float(got.f) - f_ref) <= 1e-12


def test_infeasible_set_gives_status_and_zero_motion():
    rng = np.random.default_rng(0)
    c = _random_set(rng, cones=False)
    # A half-space that excludes the whole velocity ball (gripper already deep inside l_c).
    c = ConstraintSet(
        radius=c.radius,
        halfspace_normal=c.halfspace_normal,
        halfspace_offset=jnp.asarray([-0.5, 0.1]),
        cone_gripper=c.cone_gripper,
        cone_axis=c.cone_axis,
        cone_active=c.cone_active,
        cone_cos=c.cone_cos,
        num_grippers=2,
    )
    for backend in ("clarabel", "jax"):
        res = project(np.ones(12), c, backend=backend)
        assert int(res.status) == Status.INFEASIBLE
        np.testing.assert_array_equal(np.asarray(res.x), 0.0)
    # Two half-spaces on one gripper that contradict within the ball: only Clarabel can tell.
    a = np.zeros((2, 12))
    a[0, 0], a[1, 0] = 1.0, -1.0
    c2 = ConstraintSet(
        radius=jnp.asarray(0.2),
        halfspace_normal=jnp.asarray(a),
        halfspace_offset=jnp.asarray([-0.1, -0.05]),
        cone_gripper=c.cone_gripper,
        cone_axis=c.cone_axis,
        cone_active=jnp.asarray(False),
        cone_cos=0.4,
        num_grippers=2,
    )
    for backend in ("clarabel", "jax"):
        res = project(np.ones(12), c2, backend=backend)
        assert int(res.status) == Status.INFEASIBLE
        np.testing.assert_array_equal(np.asarray(res.x), 0.0)


def test_controller_in_collision_returns_infeasible_and_zero():
    state = _state(np.random.default_rng(0), 1.0, 0.0)
    # Move the first gripper into the sphere: l - l_c < -dq_max, the ball is excluded.
    pos = state.gripper_pos.at[0].set(jnp.array([0.14, 0.0, 0.06]))
    bad = dj.ObjectState(state.points, pos, state.gripper_rot)
    for backend in ("jax", "clarabel"):
        q, info = CONTROLLERS[backend](bad, _desired(np.random.default_rng(1)))
        assert int(info.status) == Status.INFEASIBLE
        np.testing.assert_array_equal(np.asarray(q), 0.0)


def test_autodiff_gradient_equals_central_differences():
    rng = np.random.default_rng(3)
    state = _state(rng, 1.05, 0.01)
    desired = jnp.asarray(_desired(rng))
    w = jnp.asarray(rng.uniform(0.5, 2.0, P))

    spec = CONTROLLERS["jax"].spec

    @jax.jit
    def f(x):
        return dj.controller_objective(spec, state, desired, w, x) ** 2

    x = jnp.asarray(0.05 * rng.standard_normal(12))
    g = np.asarray(jax.grad(f)(x))
    h = 1e-6
    fd = np.array([(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(12)])
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)
    # The controller's numerical variant uses the same central differences.
    # Same formula, evaluated in jit vs eagerly: they differ by the FD round-off eps*|f|/h ~ 2e-10.
    np.testing.assert_allclose(np.asarray(central_gradient(f, x, h)), fd, rtol=0, atol=1e-9)


def test_cones_when_stretched_and_none_when_slack():
    rng = np.random.default_rng(5)
    desired = np.zeros((P, 3))
    desired[:, 0] = np.linspace(-0.3, 0.3, P)  # pull the ends apart
    taut = _state(rng, 1.25, 0.3)
    q, info = CONTROLLERS["jax"](taut, desired)
    assert bool(info.stretching_active)
    u = np.asarray(dj.stretching_avoidance_vectors(taut.points, PAIRS))
    for m, g in enumerate(np.asarray(PAIRS.gripper)):
        v = np.asarray(q[g, :3])
        assert 0.4 * np.linalg.norm(v) <= u[m] @ v + COMMAND_TOL
    pts = REST_POS * np.array([0.9, 1.0, 1.0])  # compressed: gamma = 1 for every pair
    pos = pts[[0, -1]] + np.array([0.0, 0.0, 0.3])
    slack = dj.ObjectState.create(pts, pos, np.stack([np.eye(3)] * 2))
    q2, info2 = CONTROLLERS["jax"](slack, desired)
    assert not bool(info2.stretching_active)
    # Without cones the grippers follow the pull outward, which the cones would forbid.
    u2 = np.asarray(dj.stretching_avoidance_vectors(slack.points, PAIRS))
    v0 = np.asarray(q2[0, :3])
    assert u2[0] @ v0 < 0.4 * np.linalg.norm(v0)


def test_warm_start_and_numerical_variant_agree():
    rng = np.random.default_rng(7)
    state = _state(rng, 1.0, 0.2)
    desired = _desired(rng)
    q, info = CONTROLLERS["jax"](state, desired)
    _, info2 = CONTROLLERS["jax"](state, desired, warm_start=q)
    assert float(info2.objective_end) <= float(info.objective_end) + 1e-12
    num = ctl.NewController(
        OBJ,
        PAIRS,
        obstacles=OBSTACLES,
        settings=SETTINGS,
        optimizer=ctl.OptimizerSettings(gradient="central"),
    )
    _, info3 = num(state, desired)
    assert int(info3.model_evals) >= 24 * int(info3.iterations)
    assert abs(float(info3.objective_end) - float(info.objective_end)) < 1e-3 * float(
        info.objective_start
    )


def test_default_weights_and_warm_start_are_ones_and_zeros_made_in_the_program():
    # new_control(weights=None, warm_start=None), which the wrapper passes for its defaults,
    # computes the commands of passed ones and zeros bit for bit (the stretched states open the
    # cones, the lifted ones the Eq. 9 gate), in both dtypes, also under vmap over states.
    rng = np.random.default_rng(11)
    spec = CONTROLLERS["jax"].spec
    states = []
    for stretch, lift in ((1.0, 0.2), (1.3, 0.2), (1.0, -0.006)):
        state = _state(rng, stretch, lift)
        states.append(state)
        desired = jnp.asarray(_desired(rng))
        for dtype in (jnp.float64, jnp.float32):
            st_d = dataclasses.replace(
                state,
                **{
                    f: getattr(state, f).astype(dtype)
                    for f in ("points", "gripper_pos", "gripper_rot")
                },
            )
            d = desired.astype(dtype)
            q0, i0 = ctl.new_control(spec, st_d, d, jnp.ones(P, dtype), jnp.zeros(12, dtype))
            q1, i1 = ctl.new_control(spec, st_d, d)
            np.testing.assert_array_equal(np.asarray(q1), np.asarray(q0))
            assert int(i1.iterations) == int(i0.iterations)
            assert int(i1.status) == int(i0.status)
            np.testing.assert_array_equal(
                np.asarray(i1.objective_end), np.asarray(i0.objective_end)
            )
            q2, _ = CONTROLLERS["jax"](st_d, np.asarray(d))  # the wrapper's defaults
            np.testing.assert_array_equal(np.asarray(q2), np.asarray(q0))
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    d = jnp.asarray(np.stack([_desired(rng) for _ in states]))
    qb, _ = jax.vmap(lambda s, dd: ctl.new_control(spec, s, dd))(batch, d)
    for k, state in enumerate(states):
        qk, _ = ctl.new_control(spec, state, d[k], jnp.ones(P), jnp.zeros(12))
        np.testing.assert_allclose(np.asarray(qb[k]), np.asarray(qk), atol=1e-12)


def test_cpu_split_of_large_objects_gives_the_one_program_commands(monkeypatch):
    # NewController's CPU split (the screen in a program of its own, the rest compiled without
    # YNNPACK fusions) from SPLIT_MIN_POINTS points on, lowered here to this 400-point cloth:
    # the commands of new_control's one program to rounding, the same iterations and statuses,
    # slack and stretched; not taken in float32, under a caller's jit or below the threshold.
    from dirigid_jax import _compile

    rest_pos = dj.cloth_rest_positions(20, 20, 0.4, 0.4)
    rest = dj.euclidean_rest_distances(rest_pos)
    grasp = dj.grasp_from_radius(rest_pos, rest_pos[[0, 19 * 20]], 0.025)
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    table = ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    c = ctl.NewController(obj, pairs, obstacles=table, settings=ConstraintSettings(gamma_s=1.25))
    rng = np.random.default_rng(5)
    held = np.asarray(grasp)
    states = []
    for scale in (0.9, 1.5):
        pts = rest_pos * np.array([scale, 1.0, 1.0]) + np.array([0.0, 0.0, 0.3])
        pts = pts + 1e-4 * rng.standard_normal(pts.shape)
        pos = np.stack([pts[h].mean(axis=0) for h in held])
        states.append(dj.ObjectState.create(pts, pos, np.stack([np.eye(3)] * 2)))
    assert not ctl._split_applies(c.spec, states[0])  # 400 < SPLIT_MIN_POINTS
    monkeypatch.setattr(ctl, "SPLIT_MIN_POINTS", 256)
    cones = set()
    for state in states:
        assert ctl._split_applies(c.spec, state)
        d = 0.05 * rng.standard_normal(np.asarray(state.points).shape)
        q, info = c(state, d)
        q0, info0 = ctl.new_control(c.spec, state, jnp.asarray(d))
        np.testing.assert_allclose(np.asarray(q), np.asarray(q0), rtol=0, atol=1e-13)
        assert int(info.iterations) == int(info0.iterations)
        assert int(info.status) == int(info0.status)
        cones.add(bool(info.stretching_active))
    assert cones == {False, True}
    f32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), states[0])
    assert not ctl._split_applies(c.spec, f32)
    assert not jax.jit(lambda s: jnp.asarray(ctl._split_applies(c.spec, s)))(states[0])  # traced
    # Under a caller's jit with the state concrete and the motion traced: the one program.
    d = 0.05 * rng.standard_normal(np.asarray(states[0].points).shape)
    qj = jax.jit(lambda d: c(states[0], d)[0])(jnp.asarray(d))
    np.testing.assert_allclose(np.asarray(qj), np.asarray(c(states[0], d)[0]), rtol=0, atol=1e-12)
    # A jaxlib that rejects the compile option gets the default compile of the same program.
    unknown = jax.jit(ctl._new_control_core, compiler_options={"xla_cpu_no_such_option_x": ""})
    monkeypatch.setattr(ctl, "_new_control_cpu", unknown)
    monkeypatch.setattr(_compile, "_REJECTED", [])
    d = 0.05 * rng.standard_normal(np.asarray(states[0].points).shape)
    q, _ = c(states[0], d)
    assert _compile._REJECTED == [True]
    q0, _ = ctl.new_control(c.spec, states[0], jnp.asarray(d))
    np.testing.assert_allclose(np.asarray(q), np.asarray(q0), rtol=0, atol=1e-13)


def test_small_objects_run_the_sequentially_scheduled_program_with_the_same_commands(monkeypatch):
    # NewController's validated call on objects of up to SEQUENTIAL_MAX_POINTS points runs the
    # program compiled with the memory-optimised (sequential) scheduler on the CPU: the same
    # operations, so new_control's commands, iterations and statuses to the last bit, slack and
    # stretched, with and without a warm start; not taken above the threshold or under a
    # caller's jit; a jaxlib that rejects the option gets new_control itself.
    from dirigid_jax import _compile

    c = CONTROLLERS["jax"]
    rng = np.random.default_rng(21)
    cones = set()
    pts = REST_POS * np.array([0.9, 1.0, 1.0])  # compressed, unwiggled: gamma = 1
    slack = dj.ObjectState.create(pts, pts[[0, -1]], np.stack([np.eye(3)] * 2))
    states = (slack, _state(rng, 1.3, 0.05), slack)
    for state, warm in zip(states, (None, None, 0.01 * rng.standard_normal(12)), strict=True):
        d = _desired(rng)
        assert ctl._sequential_applies(state)
        q, info = c(state, d, warm_start=warm)
        w0 = None if warm is None else jnp.asarray(warm)
        q0, info0 = ctl.new_control(c.spec, state, jnp.asarray(d), None, w0)
        np.testing.assert_array_equal(np.asarray(q), np.asarray(q0))
        assert int(info.iterations) == int(info0.iterations)
        assert int(info.status) == int(info0.status)
        assert float(info.objective_end) == float(info0.objective_end)
        cones.add(bool(info.stretching_active))
    assert cones == {False, True}
    assert not jax.jit(lambda s: jnp.asarray(ctl._sequential_applies(s)))(state)  # traced
    # A concrete state with a traced motion (a caller's jit over the desired velocities).
    assert not jax.jit(lambda d: jnp.asarray(ctl._sequential_applies(state, d)))(jnp.ones(3))
    monkeypatch.setattr(ctl, "SEQUENTIAL_MAX_POINTS", P - 1)
    assert not ctl._sequential_applies(state)
    monkeypatch.setattr(ctl, "SEQUENTIAL_MAX_POINTS", P)
    unknown = jax.jit(ctl._new_control_core, compiler_options={"xla_cpu_no_such_option_y": ""})
    monkeypatch.setattr(ctl, "_new_control_sequential", unknown)
    monkeypatch.setattr(_compile, "_REJECTED", [])
    q, _ = c(state, d)
    assert _compile._REJECTED == [True]
    np.testing.assert_array_equal(np.asarray(q), np.asarray(ctl.new_control(c.spec, state, d)[0]))


def test_benchmark_controller_on_small_objects_runs_the_sequential_program_to_the_same_command():
    # As the new controller's (above): the wrapper's sequentially scheduled program on the CPU
    # gives benchmark_control's command and info to the last bit.
    b = ctl.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS, obstacles=OBSTACLES)
    rng = np.random.default_rng(22)
    for stretch in (0.9, 1.3):
        state = _state(rng, stretch, 0.05)
        d = _desired(rng)
        assert ctl._sequential_applies(state)
        q, info = b(state, d)
        q0, info0 = ctl.benchmark_control(b.spec, state, jnp.asarray(d), jnp.ones(P))
        np.testing.assert_array_equal(np.asarray(q), np.asarray(q0))
        # weights None (ones made inside the program, as the wrapper passes them): the same bits
        q1, _ = ctl.benchmark_control(b.spec, state, jnp.asarray(d))
        np.testing.assert_array_equal(np.asarray(q1), np.asarray(q0))
        for f in ("stretched_edges", "severity", "clamped", "status"):
            np.testing.assert_array_equal(
                np.asarray(getattr(info, f)), np.asarray(getattr(info0, f))
            )


def test_benchmark_controller_equals_damped_least_squares():
    rng = np.random.default_rng(11)
    pts = REST_POS * np.array([0.9, 1.0, 1.0])
    pts[:, 1] += 0.02 * np.sin(np.linspace(0, np.pi, P))  # slack, smooth: no edge stretched
    state = dj.ObjectState.create(pts, pts[[0, -1]] + 0.3 * np.eye(3)[2], np.stack([np.eye(3)] * 2))
    desired = 0.001 * rng.standard_normal((P, 3))
    w = rng.uniform(0.5, 2.0, P)
    bench = ctl.BenchmarkController(
        OBJ, dj.rope_edges(P), REST_POS, settings=ctl.BenchmarkSettings(damping=1e-3)
    )
    q, info = bench(state, desired, w)
    assert int(info.stretched_edges) == 0 and not bool(np.any(info.clamped))
    jac = ref.diminishing_jacobian(
        np.asarray(state.points),
        REST,
        GRASP,
        np.asarray(state.gripper_pos),
        np.asarray(state.gripper_rot),
        10.0,
        10.0,
    )
    # The authors normalise the weights by their maximum before the least squares.
    wm = np.diag(np.repeat(w / w.max(), 3))
    want = np.linalg.solve(jac.T @ wm @ jac + 1e-3 * np.eye(12), jac.T @ wm @ desired.ravel())
    np.testing.assert_allclose(np.asarray(q).ravel(), want, rtol=1e-9, atol=1e-12)


def _authors_correction_in_scaled_world(points, edges, rest_lengths, gamma_s, dt):
    """Independent loop in the authors' x20 world: lengths scaled by 20, their formula applied
    there (0.5 * delta' * (p'_j - p'_i) per step, weight 2000 * delta', max per point), then the
    displacement scaled back to metres and divided by dt; weights divided by 20 like the task's."""
    s = 20.0
    pts = np.asarray(points) * s
    delta_out = np.zeros_like(pts)
    weight = np.zeros(len(pts))
    for (i, j), rest in zip(edges, np.asarray(rest_lengths) * s, strict=True):
        dist = np.linalg.norm(pts[j] - pts[i])
        if dist > gamma_s * rest:
            d = dist - rest
            vec = 0.5 * d * (pts[j] - pts[i])
            delta_out[i] += vec
            delta_out[j] -= vec
            weight[i] = max(weight[i], 2000.0 * d)
            weight[j] = max(weight[j], 2000.0 * d)
    return delta_out / s / dt, weight / s


def test_benchmark_stretching_correction_equals_the_authors_in_their_world():
    rng = np.random.default_rng(21)
    state = _state(rng, 1.3, 0.2)
    edges = dj.rope_edges(P)
    rest_lengths = np.linalg.norm(REST_POS[edges[:, 1]] - REST_POS[edges[:, 0]], axis=1)
    settings = ctl.BenchmarkSettings(gamma_s=1.1)
    corr, w, n = ctl.stretching_correction(
        state.points, jnp.asarray(edges), jnp.asarray(rest_lengths), settings
    )
    want_c, want_w = _authors_correction_in_scaled_world(
        state.points, edges, rest_lengths, 1.1, 0.01
    )
    assert int(n) > 0
    np.testing.assert_allclose(np.asarray(corr), want_c, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(w), want_w, rtol=1e-12, atol=1e-12)
    # Combination: correction + the task's part perpendicular to it, weights summed, max-normalised.
    task = rng.standard_normal((P, 3))
    tw = rng.uniform(0.1, 0.3, P)
    pd, wn = ctl.benchmark_desired_motion(jnp.asarray(task), jnp.asarray(tw), corr, w)
    for i in range(P):
        c = want_c[i]
        perp = task[i] - (task[i] @ c) / (c @ c) * c if c @ c > 0 else task[i]
        np.testing.assert_allclose(np.asarray(pd[i]), c + perp, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(wn), (tw + want_w) / (tw + want_w).max(), rtol=1e-12)


def test_benchmark_clamp_uses_the_authors_weighted_norm():
    q = jnp.asarray([[0.3, 0.0, 0.0, 0.0, 0.0, 2.0], [0.0, 0.1, 0.0, 10.0, 0.0, 0.0]])
    out, over = ctl.clamp_weighted(q, 0.2, 1.0 / 400.0)
    norms = np.sqrt(
        np.sum(np.asarray(out[:, :3]) ** 2, 1) + (np.linalg.norm(out[:, 3:], axis=1) / 400) ** 2
    )
    assert list(np.asarray(over)) == [True, False]
    np.testing.assert_allclose(norms[0], 0.2, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(q[1]))  # |v|=0.1, |w|/400=0.025


def test_benchmark_stretching_correction_and_obstacle_blend():
    rng = np.random.default_rng(12)
    state = _state(rng, 1.3, -0.025)  # stretched, grippers ~5 mm above the table plane
    bench = ctl.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS, obstacles=OBSTACLES)
    q, info = bench(state, np.zeros((P, 3)))
    assert int(info.stretched_edges) > 0
    assert float(np.max(info.severity)) > 0.5
    qa = np.asarray(q)
    weighted = np.sqrt(np.sum(qa[:, :3] ** 2, 1) + (np.linalg.norm(qa[:, 3:], axis=1) / 400) ** 2)
    assert np.all(weighted <= 0.2 + 1e-12)
    # The gripper nearest the table is pushed up, away from it.
    g = int(np.argmax(np.asarray(info.severity)))
    assert float(q[g, 2]) > 0


def test_bad_input():
    state = _state(np.random.default_rng(0), 1.0, 0.1)
    c = CONTROLLERS["jax"]
    with pytest.raises(ValueError, match="desired_velocity"):
        c(state, np.zeros((P, 2)))
    with pytest.raises(ValueError, match="desired_velocity: expected finite"):
        c(state, np.full((P, 3), np.nan))
    with pytest.raises(ValueError, match="weights"):
        c(state, np.zeros((P, 3)), weights=-np.ones(P))
    with pytest.raises(ValueError, match="warm_start"):
        c(state, np.zeros((P, 3)), warm_start=np.zeros(5))
    with pytest.raises(ValueError, match="dt"):
        ConstraintSettings(dt=-0.01)
    with pytest.raises(ValueError, match="dq_max"):
        ConstraintSettings(dq_max=-1.0)
    with pytest.raises(ValueError, match="dq_max"):
        ctl.BenchmarkSettings(dq_max=0.0)
    with pytest.raises(ValueError, match="backend"):
        ctl.NewController(OBJ, PAIRS, backend="gurobi")
    with pytest.raises(ValueError, match="x0"):
        project(np.zeros(5), CONTROLLERS["jax"].constraints(state))
    with pytest.raises(ValueError, match="x0: expected finite"):
        project(np.full(12, np.nan), CONTROLLERS["jax"].constraints(state))


def test_persistent_clarabel_solver_is_reused():
    proj = ClarabelProjector()
    rng = np.random.default_rng(0)
    c = _random_set(rng)
    for _ in range(3):
        project(rng.standard_normal(12), c, backend="clarabel", projector=proj)
    assert proj.solves == 3 and proj.cached_structures == 1
