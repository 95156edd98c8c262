"""The horizon controller: SE(3) integration, the per-step feasible map, rollout gradients
against finite differences, H = 1 against the one-step objective, plans inside their constraints."""

from __future__ import annotations

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

import dirigid_jax as dj
from dirigid_jax import _compile
from dirigid_jax import horizon as hz
from dirigid_jax import obstacles as ob
from dirigid_jax.constraints import ConstraintSettings, build_constraints, max_violation
from dirigid_jax.tasks import trilinear
from tests.helpers import compiles_nothing, rope_case, task_spec

SETTINGS = ConstraintSettings(dt=0.01, dq_max=0.002, l_c=0.023, gamma_s=1.1, s_s=0.4)


def _rope(rng, slack=0.1):
    pts, rest, grasp, pos, rot = rope_case(rng, num_points=12, slack=slack)
    pos = pts[[0, -1]] + np.array([0.0, 0.0, 0.002])
    obj = dj.DeformableObject.create(rest, grasp)
    pairs = dj.stretching_pairs(dj.rope_rest_positions(12, 0.02), rest, grasp)
    table = ob.Plane([0, 0, pts[:, 2].min() - 0.004], [0, 0, 1])
    sphere = ob.Sphere([0.11, 0.0, 0.05], 0.02)
    ctrl = dj.NewController(
        obj, pairs, obstacles=(table, sphere), gripper_obstacles=(sphere,), settings=SETTINGS
    )
    return ctrl, dj.ObjectState.create(pts, pos, rot)


def _rope_task(ctrl, state, rows, offset, name):
    """A small coverage task over a test rope: cover points beside its points ``rows``."""
    from dirigid_jax.tasks import Task

    cover = np.asarray(state.points)[rows] + np.asarray(offset)
    spec = task_spec(
        cover=cover,
        name=name,
        grid_step=0.04,
        workspace=((-0.1, -0.15, -0.1), (0.35, 0.15, 0.15)),
        done_threshold=0.01,
    )
    return Task(spec, ctrl.obstacles)


def _field_cost(rng, num_p, cover=5, k=3):
    grid = rng.uniform(0.0, 0.3, (cover, 6, 5, 4))
    return hz.TaskCost(
        grid=jnp.asarray(grid),
        origin=jnp.asarray([-0.05, -0.05, -0.05]),
        targets=jnp.zeros((cover, 3)),
        candidates=jnp.asarray(rng.integers(0, num_p, (cover, k)), jnp.int32),
        desired=jnp.zeros((num_p, 3)),
        weights=jnp.zeros(num_p),
        anchor=jnp.zeros((num_p, 3)),
        step=0.06,
        temperature=0.02,
        mode=hz.FIELD,
    )


def test_so3_exp_matches_scipy_and_is_smooth_at_zero():
    rng = np.random.default_rng(0)
    for w in [*rng.normal(size=(5, 3)) * 3.0, np.array([1e-6, -2e-6, 0.0])]:
        np.testing.assert_allclose(
            hz.so3_exp(jnp.asarray(w), 0.1), Rotation.from_rotvec(0.1 * w).as_matrix(), atol=1e-13
        )
    f = jax.jit(lambda w: hz.so3_exp(w, 0.1))
    check_grads(f, (jnp.zeros(3),), order=2, modes=["fwd", "rev"])
    check_grads(f, (jnp.asarray([0.3, -1.0, 2.0]),), order=1)


@pytest.mark.parametrize("seed", range(12))
def test_ball_halfspace_projection_equals_cvxpy(seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=6) * rng.choice([0.05, 0.3, 1.0])
    a = np.concatenate([rng.normal(size=3), np.zeros(3)])
    a /= np.linalg.norm(a)
    b = rng.uniform(-0.15, 0.3)
    r = 0.2
    got = np.asarray(
        hz._ball_halfspace(jnp.asarray(x), jnp.asarray(r), jnp.asarray(a), jnp.asarray(b))
    )
    y = cp.Variable(6)
    cp.Problem(cp.Minimize(cp.sum_squares(y - x)), [cp.norm(y) <= r, a @ y <= b]).solve(
        solver=cp.CLARABEL
    )
    # Feasible, no farther from x than the oracle's answer (which is only accurate to ~1e-6),
    # and a KKT point: x - y = l1 y + l2 a with l1, l2 >= 0 on the active constraints.
    assert np.linalg.norm(got) <= r + 1e-12 and a @ got <= b + 1e-12
    np.testing.assert_allclose(got, y.value, atol=2e-5)
    assert np.linalg.norm(got - x) <= np.linalg.norm(y.value - x) + 1e-9
    active = [v for v, on in ((got, np.linalg.norm(got) > r - 1e-9), (a, a @ got > b - 1e-9)) if on]
    if active:
        m = np.stack(active, axis=1)
        lam, *_ = np.linalg.lstsq(m, x - got, rcond=None)
        np.testing.assert_allclose(m @ lam, x - got, atol=1e-10)
        assert np.all(lam >= -1e-10)
    else:
        np.testing.assert_allclose(got, x, atol=1e-15)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_ball_halfspace_gradient_is_finite_where_the_half_space_is_far(dtype):
    """Singular point: with b >= r the clipped b equals r and the ring radius sqrt(r^2 - b^2)
    is exactly 0 or a rounding error either side of it; its derivative there must not turn the
    (unselected) ring branch's zero cotangent into NaN. Swept over radii, because whether
    r * r - r * r rounds to +0, a tiny positive or a tiny negative depends on r and on the
    compiler's use of fused multiply-adds."""
    x = jnp.asarray([0.01, 0.02, -0.01, 0.1, 0.0, 0.0], dtype)
    a = jnp.asarray([0.0, 0.0, -1.0, 0.0, 0.0, 0.0], dtype)

    @jax.jit
    def grads(r, b):
        return jax.grad(
            lambda x, a, b: jnp.sum(hz._ball_halfspace(x, r, a, b) ** 2), argnums=(0, 1, 2)
        )(x, a, b)

    for r in np.linspace(0.15, 2.0, 120):  # |x| = 0.103: x lies inside every ball
        for b in (r, 2.0 * r, 5.0):  # touching the ball's surface, and far beyond it
            gx, ga, gb = grads(jnp.asarray(r, dtype), jnp.asarray(b, dtype))
            assert np.all(np.isfinite(gx)) and np.all(np.isfinite(ga)) and np.isfinite(gb), r
            # Inside the ball and far inside the half-space: the projection is x itself.
            np.testing.assert_allclose(gx, 2.0 * x, rtol=1e-6)


def test_field_values_equal_trilinear():
    rng = np.random.default_rng(1)
    tc = _field_cost(rng, 10)
    x = rng.uniform(-0.1, 0.35, (7, 3))
    cover = rng.integers(0, 5, 7)
    got = hz.field_values(tc.grid, tc.origin, tc.step, jnp.asarray(cover), jnp.asarray(x))
    for m in range(7):
        np.testing.assert_allclose(
            got[m], trilinear(tc.grid, tc.origin, tc.step, x[m])[cover[m]], rtol=1e-12
        )


def test_rollout_moves_held_points_rigidly_and_keeps_twists_feasible():
    rng = np.random.default_rng(2)
    ctrl, state = _rope(rng)
    spec = ctrl.spec
    raw = jnp.asarray(rng.normal(size=(6, 2, 6)))  # far outside the balls
    ro = hz.rollout(spec, state, raw, 0.05)
    norms = np.linalg.norm(np.asarray(ro.twist), axis=-1)
    assert np.all(norms <= SETTINGS.radius + 1e-12)
    sphere = spec.gripper_obstacles[0]
    clear = [float(sphere.sdf(x)) for x in np.asarray(ro.gripper_pos).reshape(-1, 3)]
    assert (
        min(clear) >= SETTINGS.l_c - 1e-9
        or min(clear) >= float(sphere.sdf(state.gripper_pos[0])) - 1e-9
    )
    for t in range(7):
        for g, i in ((0, 0), (1, 11)):
            local0 = np.asarray(state.gripper_rot[g]).T @ np.asarray(
                state.points[i] - state.gripper_pos[g]
            )
            local = np.asarray(ro.gripper_rot[t, g]).T @ np.asarray(
                ro.points[t, i] - ro.gripper_pos[t, g]
            )
            np.testing.assert_allclose(local, local0, atol=1e-12)
        r = np.asarray(ro.gripper_rot[t])
        np.testing.assert_allclose(
            np.einsum("gji,gjk->gik", r, r), np.tile(np.eye(3), (2, 1, 1)), atol=1e-12
        )
    zero = hz.rollout(spec, state, jnp.zeros((3, 2, 6)), 0.05)
    np.testing.assert_allclose(zero.points[-1], state.points, atol=1e-15)


def test_rollout_and_plan_cost_outside_jit_compile_once(caplog):
    """Called eagerly plan after plan, the pure ``rollout`` and ``plan_cost`` compile for the first
    call only (the rollout's step loop, a closure, used to be compiled again every call) and give
    the values of the caller's own ``jit``."""
    rng = np.random.default_rng(7)
    ctrl, state = _rope(rng)
    tc = hz.tracking_cost(state.points, 0.05 * rng.normal(size=(12, 3)))
    s = hz.HorizonSettings(horizon=3, substeps=2)
    own_rollout = jax.jit(lambda x: hz.rollout(ctrl.spec, state, x, 0.05).points)
    own_cost = jax.jit(lambda x: hz.plan_cost(ctrl.spec, s, tc, state, x))

    def both():  # equal up to rounding (h is an argument of one program, a constant of the other)
        raw = jnp.asarray(0.05 * rng.normal(size=(3, 2, 6)))
        got = hz.rollout(ctrl.spec, state, raw, 0.05).points
        np.testing.assert_allclose(got, own_rollout(raw), rtol=1e-12, atol=1e-15)
        cost = hz.plan_cost(ctrl.spec, s, tc, state, raw)
        np.testing.assert_allclose(cost, own_cost(raw), rtol=1e-12)

    both()
    with compiles_nothing(caplog):
        both()
        both()


def test_unrolled_rollout_equals_the_rolled_one_and_the_automatic_choice():
    rng = np.random.default_rng(2)
    ctrl, state = _rope(rng)
    raw = jnp.asarray(0.1 * rng.normal(size=(4, 2, 6)))
    rolled = hz.rollout(ctrl.spec, state, raw, 0.05)
    for unroll in (2, 4):
        got = hz.rollout(ctrl.spec, state, raw, 0.05, unroll)
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(rolled), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    s = hz.HorizonSettings(horizon=4)
    assert hz.resolved_unroll(s, "cpu") == 1
    assert hz.resolved_unroll(s, "gpu") == hz.resolved_unroll(s, "tpu") == 4
    assert hz.resolved_unroll(hz.HorizonSettings(horizon=4, unroll=2), "gpu") == 2
    with pytest.raises(ValueError, match="unroll"):
        hz.HorizonSettings(unroll=-1)


@pytest.mark.parametrize("mode", ["field", "tracking"])
def test_plan_cost_gradient_equals_finite_differences(mode):
    rng = np.random.default_rng(3)
    ctrl, state = _rope(rng, slack=0.05)
    if mode == "field":
        tc = _field_cost(rng, 12)
    else:
        tc = hz.tracking_cost(state.points, 0.05 * rng.normal(size=(12, 3)))
    s = hz.HorizonSettings(horizon=3, substeps=2, stretch_weight=50.0, effort_weight=1e-2)
    raw = jnp.asarray(0.05 * rng.normal(size=(3, 2, 6)))  # inside the balls and half-spaces
    f = jax.jit(lambda x: hz.plan_cost(ctrl.spec, s, tc, state, x))
    check_grads(f, (raw,), order=1, modes=["rev"], atol=1e-7, rtol=1e-5, eps=1e-6)


def test_one_step_horizon_is_the_one_step_objective():
    """H = 1, one substep, tracking cost, no penalties: dt^2 e(q)^2 for twists inside C."""
    rng = np.random.default_rng(4)
    ctrl, state = _rope(rng)
    desired = 0.05 * rng.normal(size=(12, 3))
    weights = np.r_[0.0, rng.uniform(0.5, 2.0, 10), 0.0]  # held points: see the module note
    tc = hz.tracking_cost(state.points, desired, weights)
    s = hz.HorizonSettings(horizon=1, substeps=1, stretch_weight=0.0, effort_weight=0.0)
    q = jnp.asarray(0.04 * rng.normal(size=(5, 2, 6)))
    e = jax.jit(jax.vmap(lambda x: dj.controller_objective(ctrl.spec, state, desired, weights, x)))(
        q
    )
    got = jax.jit(jax.vmap(lambda x: hz.plan_cost(ctrl.spec, s, tc, state, x[None])))(q)
    np.testing.assert_allclose(got, SETTINGS.dt**2 * e**2, rtol=1e-10)


def test_plan_command_lies_in_the_feasible_set_and_lowers_the_cost():
    rng = np.random.default_rng(5)
    ctrl, state = _rope(rng, slack=0.0)
    stretched = dj.ObjectState.create(
        np.asarray(state.points) * np.array([1.3, 1.0, 1.0]),
        np.asarray(state.gripper_pos) * np.array([1.3, 1.0, 1.0]),
        state.gripper_rot,
    )
    tc = _field_cost(rng, 12)
    s = hz.HorizonSettings(horizon=4, substeps=2, iterations=10, num_samples=8)
    for st in (state, stretched):
        cmd, new_plan, info = hz.plan(
            ctrl.spec, s, tc, st, jnp.zeros((4, 2, 6)), jax.random.PRNGKey(0)
        )
        c = build_constraints(
            SETTINGS,
            st.points,
            st.gripper_pos,
            ctrl.obj.rest_distances,
            ctrl.spec.pairs,
            ctrl.spec.gripper_obstacles,
        )
        assert float(max_violation(cmd.reshape(-1), c)) <= 1e-7
        assert float(info.cost_end) <= float(info.cost_start) + 1e-15
        assert int(info.nonfinite_gradients) == 0  # every Adam step had a finite gradient
        assert new_plan.shape == (4, 2, 6)
    assert bool(c.cone_active)


def test_horizon_controller_bad_input():
    rng = np.random.default_rng(6)
    ctrl, state = _rope(rng)
    with pytest.raises(ValueError, match="controller"):
        hz.HorizonController(object(), None)
    with pytest.raises(ValueError, match="horizon"):
        hz.HorizonSettings(horizon=0)
    with pytest.raises(ValueError, match="learning_rate"):
        hz.HorizonSettings(learning_rate=-1.0)
    h = hz.HorizonController(ctrl, None, hz.HorizonSettings(horizon=2, iterations=2, num_samples=2))
    with pytest.raises(ValueError, match="desired"):
        h(state)
    with pytest.raises(ValueError, match="desired"):
        h(state, np.zeros((3, 3)))
    cmd, info = h(state, 0.05 * np.ones((12, 3)))
    assert cmd.shape == (2, 6) and info["status"] in (0, 1) and info["nonfinite_gradients"] == 0


def test_horizon_controller_call_is_the_plan_at_its_state():
    """The controller's one compiled call (host arrays in, key folded inside) gives exactly
    what :func:`horizon.plan` gives at the state in the plan's precision, compiled with the same
    options (on the CPU ``_compile.CPU_COMPILE_OPTIONS``), for host and JAX inputs, call
    after call (the warm start carried over)."""
    rng = np.random.default_rng(7)
    ctrl, state = _rope(rng)
    task = _rope_task(ctrl, state, [3, 6, 9], [0.0, 0.05, 0.02], "test-horizon-call")
    s = hz.HorizonSettings(horizon=2, substeps=1, iterations=2, num_samples=2, candidates=3)
    host_state = dj.ObjectState.create(
        np.asarray(state.points), np.asarray(state.gripper_pos), np.asarray(state.gripper_rot)
    )
    h = hz.HorizonController(ctrl, task, s, seed=3)
    h_jax = hz.HorizonController(ctrl, task, s, seed=3)
    f32 = dj.ObjectState(
        points=jnp.asarray(state.points, jnp.float32),
        gripper_pos=jnp.asarray(state.gripper_pos, jnp.float32),
        gripper_rot=jnp.asarray(state.gripper_rot, jnp.float32),
    )
    warm = jnp.zeros((2, 2, 6), jnp.float32)
    assert jax.default_backend() == "cpu" and not _compile._REJECTED
    plan = jax.jit(hz.plan, static_argnames=("settings",), compiler_options=hz.CPU_COMPILE_OPTIONS)
    for k in range(2):
        cmd, info = h(host_state)
        cmd_jax, _ = h_jax(state)
        tc = hz.make_task_cost(task, f32.points, s.candidates, s.temperature)
        key = jax.random.fold_in(jax.random.PRNGKey(3), k)
        ref_cmd, ref_plan, ref_info = plan(ctrl.spec, s, tc, f32, warm, key)
        np.testing.assert_array_equal(cmd, cmd_jax)
        np.testing.assert_array_equal(
            cmd, hz._within_speed_bound(np.asarray(ref_cmd, float), ctrl.spec.settings)
        )
        ref_plan = hz._shift(np.asarray(ref_plan, float))  # substeps = 1: shifted every call
        np.testing.assert_array_equal(h._plan, ref_plan)
        assert info["objective_end"] == float(ref_info.cost_end)
        assert h.last_info is not None and float(h.last_info.cost_end) == info["objective_end"]
        # Every field of the info comes back through the call's one packed reply unchanged.
        for f in hz._INFO_FIELDS:
            got, want = getattr(h.last_info, f), np.asarray(getattr(ref_info, f))
            assert np.asarray(got).dtype.kind == want.dtype.kind, f
            assert got == want, (f, got, want)
        warm = jnp.asarray(ref_plan, jnp.float32)


def test_horizon_controller_falls_back_where_the_cpu_compile_option_is_unknown(monkeypatch):
    """A jaxlib that rejects ``_compile.CPU_COMPILE_OPTIONS`` gets the default compile (once
    detected, always), and the same plan as the default compile gives; other errors are raised."""
    rng = np.random.default_rng(8)
    ctrl, state = _rope(rng)
    s = hz.HorizonSettings(horizon=2, substeps=1, iterations=2, num_samples=2)
    desired = 0.05 * rng.standard_normal(np.asarray(state.points).shape)
    unknown = jax.jit(
        hz._replan_impl,
        static_argnames=("settings",),
        compiler_options={"xla_cpu_no_such_option_for_this_test": ""},
    )
    monkeypatch.setattr(hz, "_replan_cpu", unknown)
    monkeypatch.setattr(_compile, "_REJECTED", [])
    cmd, _ = hz.HorizonController(ctrl, None, s, seed=1)(state, desired)
    assert _compile._REJECTED == [True]
    monkeypatch.setattr(_compile, "_REJECTED", [True])  # the default compile from here
    ref, _ = hz.HorizonController(ctrl, None, s, seed=1)(state, desired)
    np.testing.assert_array_equal(cmd, ref)

    def broken(*args):  # type: ignore[no-untyped-def]
        raise ValueError("something else")

    monkeypatch.setattr(hz, "_replan_cpu", broken)
    monkeypatch.setattr(_compile, "_REJECTED", [])
    with pytest.raises(ValueError, match="something else"):
        hz.HorizonController(ctrl, None, s, seed=1)(state, desired)


def test_task_candidates_are_the_task_costs_candidates_and_check_their_count():
    """The public per-call candidate search equals what :func:`make_task_cost` stores: for each
    cover point its K nearest object points by the task's correspondence distance."""
    rng = np.random.default_rng(11)
    ctrl, state = _rope(rng)
    pts = np.asarray(state.points)
    task = _rope_task(ctrl, state, [2, 5, 8], [0.0, 0.04, 0.03], "test-task-candidates")
    got = hz.task_candidates(task, pts, 3)
    assert got.shape == (3, 3) and got.dtype == np.int32
    np.testing.assert_array_equal(got, np.asarray(hz.make_task_cost(task, pts, 3).candidates))
    d = task.correspondence_distances(pts)
    np.testing.assert_array_equal(got, np.argsort(d, axis=1, kind="stable")[:, :3])
    for bad in (0, -2, 1.5, True, "4"):
        with pytest.raises(ValueError, match="candidates"):
            hz.task_candidates(task, pts, bad)
