"""The public API composes with jax.jit, jax.vmap and jax.grad; the dtype policy holds."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import dirigid_jax as dj
from tests.helpers import compiles_nothing, rope_case

P = 12
REST_POS = dj.rope_rest_positions(P, 0.02)
REST = dj.euclidean_rest_distances(REST_POS)
GRASP = dj.grasp_from_indices(P, [[0], [P - 1]])
OBJ = dj.DeformableObject.create(REST, GRASP)
PAIRS = dj.stretching_pairs(REST_POS, REST, GRASP)
TABLE = dj.obstacles.Plane([0, 0, -0.05], [0, 0, 1])
PARAMS = dj.DirectionalRigidity()


def _state(stretch=1.05, dtype=np.float64):
    pts = REST_POS * stretch + 0.002 * np.random.default_rng(0).standard_normal(REST_POS.shape)
    pos = pts[[0, -1]] + np.array([0.0, 0.0, 0.1])
    rot = np.stack([np.eye(3)] * 2)
    return dj.ObjectState.create(*(np.asarray(a, dtype) for a in (pts, pos, rot)))


STATE = _state()
TWIST = jnp.asarray(0.05 * np.random.default_rng(1).standard_normal((2, 6)))
DESIRED = np.tile([0.0, 0.1, 0.0], (P, 1))


def test_predict_under_jit_vmap_grad():
    direct = dj.predict(PARAMS, OBJ, STATE, TWIST, TABLE)
    jitted = jax.jit(lambda t, s, p: dj.predict(p, OBJ, s, t, TABLE))(TWIST, STATE, PARAMS)
    np.testing.assert_allclose(jitted, direct, rtol=1e-12, atol=1e-15)
    twists = jnp.stack([TWIST, -TWIST, 2 * TWIST])
    mapped = jax.vmap(lambda t: dj.predict(PARAMS, OBJ, STATE, t, TABLE))(twists)
    np.testing.assert_allclose(mapped, dj.batch_predict(PARAMS, OBJ, STATE, twists, TABLE))
    states = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), STATE)
    assert jax.vmap(lambda s: dj.predict(PARAMS, OBJ, s, TWIST))(states).shape == (2, P, 3)
    # grad through the validated entry point: twist, parameters (fitting), points.
    check_grads(
        lambda t: dj.predict(PARAMS, OBJ, STATE, t, TABLE).sum(), (TWIST,), 1, modes=("rev",)
    )
    g = jax.grad(
        lambda k: dj.predict(dj.DirectionalRigidity(k, 10.0, 20.0), OBJ, STATE, TWIST).sum()
    )
    assert np.isfinite(float(g(4.0)))
    assert jax.jit(lambda t: dj.batch_predict(PARAMS, OBJ, STATE, t))(twists).shape == (3, P, 3)


def test_jacobians_stretch_ratio_and_projection_under_transforms():
    pts, rest, grasp, pos, rot = rope_case(np.random.default_rng(2), 8, 2)
    tw = jnp.asarray(0.1 * np.random.default_rng(3).standard_normal((2, 6)))

    def jac(p, t):
        return dj.directional_rigidity_jacobian(p, rest, grasp, pos, rot, t)

    j = jax.jit(jac)(jnp.asarray(pts), tw)
    np.testing.assert_allclose(j, jac(pts, tw), rtol=1e-12)
    assert jax.vmap(jac, in_axes=(None, 0))(pts, jnp.stack([tw, -tw])).shape == (2, 24, 12)
    jb = jax.jit(lambda p: dj.diminishing_rigidity_jacobian(p, rest, grasp, pos, rot))(pts)
    assert jb.shape == (24, 12)
    sr = jax.jit(lambda p: dj.stretch_ratio(p, rest))(jnp.asarray(pts))
    np.testing.assert_allclose(sr, dj.stretch_ratio(pts, rest))
    pd = jnp.asarray(np.tile([0.0, 0.0, -1.0], (8, 1)))
    proj = jax.jit(lambda p, v: dj.project_onto_obstacles(p, v, TABLE, 0.1))(jnp.asarray(pts), pd)
    assert proj.shape == (8, 3)
    g = jax.grad(lambda v: dj.project_onto_obstacles(pts, v, TABLE, 0.1).sum())(pd)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_controllers_jit_and_vmap_over_states_and_desired_motion():
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE)
    q, _info = ctrl(STATE, DESIRED)
    qj, _infoj = jax.jit(lambda d: ctrl(STATE, d))(DESIRED)
    np.testing.assert_allclose(qj, q, rtol=1e-9, atol=1e-12)
    desired = jnp.stack([DESIRED, -DESIRED, 2 * DESIRED])
    qs, _infos = jax.vmap(lambda d: ctrl(STATE, d))(desired)
    assert qs.shape == (3, 2, 6)
    for k in range(3):
        qk, _ = ctrl(STATE, desired[k])
        np.testing.assert_allclose(qs[k], qk, rtol=1e-7, atol=1e-10)
    states = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), STATE)
    qv, _ = jax.vmap(lambda s: ctrl(s, DESIRED))(states)
    np.testing.assert_allclose(qv[1], q, rtol=1e-7, atol=1e-10)
    # The pure function over the spec: vmapped over model parameters too.
    ks = jnp.asarray([2.0, 4.0, 8.0])

    def over_k(k):
        spec = ctrl.spec
        spec = type(spec)(
            spec.obj,
            spec.pairs,
            dj.DirectionalRigidity(k, 10.0, 20.0),
            spec.obstacles,
            spec.gripper_obstacles,
            spec.settings,
            spec.optimizer,
            spec.backend,
        )
        return dj.new_control(spec, STATE, DESIRED, jnp.ones(P), jnp.zeros(12))[0]

    assert jax.jit(jax.vmap(over_k))(ks).shape == (3, 2, 6)
    bench = dj.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS, obstacles=TABLE)
    qb, _ = bench(STATE, DESIRED)
    qbv, _ = jax.vmap(lambda d: bench(STATE, d))(desired)
    np.testing.assert_allclose(qbv[0], qb, rtol=1e-10)


def test_scoring_under_jit_and_vmap_over_desired_motion():
    """make_problem + score inside a caller's jit / vmap: the near-point list cannot be read on
    the host there, so every point is projected; the scores equal the eager ones (whose list
    holds the points near the table only) to rounding."""
    from dirigid_jax.scoring import make_problem, score

    low = float(np.asarray(STATE.points)[:, 2].min())
    table = dj.obstacles.Plane([0, 0, low - 0.001], [0, 0, 1])
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=table, gripper_obstacles=())
    cands = jnp.asarray(0.2 * np.random.default_rng(2).standard_normal((16, 2, 6)))
    cands = cands.at[:, :, 2].set(-0.19)  # down, into the table
    eager = make_problem(ctrl.spec, STATE, DESIRED)
    assert 0 < int(np.sum(np.asarray(eager.near) >= 0)) < P
    s = score(eager, cands)
    sj = jax.jit(lambda d: score(make_problem(ctrl.spec, STATE, d), cands))(jnp.asarray(DESIRED))
    np.testing.assert_allclose(sj.objective, s.objective, rtol=1e-12)
    np.testing.assert_array_equal(sj.feasible, s.feasible)
    desired = jnp.stack([DESIRED, -DESIRED])
    sv = jax.vmap(lambda d: score(make_problem(ctrl.spec, STATE, d), cands))(desired)
    np.testing.assert_allclose(sv.objective[0], s.objective, rtol=1e-12)
    s_neg = score(make_problem(ctrl.spec, STATE, -DESIRED), cands)
    np.testing.assert_allclose(sv.objective[1], s_neg.objective, rtol=1e-12)


def test_controller_gradients_raise_a_clear_error_and_objective_is_differentiable():
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE)
    with pytest.raises(ValueError, match="controller_objective"):
        jax.grad(lambda d: ctrl(STATE, d)[0].sum())(jnp.asarray(DESIRED))
    w = jnp.ones(P)
    # Jitted: the same checks, compiled once instead of dispatched operation by operation.
    check_grads(
        jax.jit(lambda t: dj.controller_objective(ctrl.spec, STATE, DESIRED, w, t)),
        (TWIST + 0.01,),
        1,
        modes=("rev",),
    )
    g = jax.jit(jax.grad(lambda d: dj.controller_objective(ctrl.spec, STATE, d, w, TWIST)))(DESIRED)
    assert bool(jnp.all(jnp.isfinite(g)))
    # Singular point: e = 0 (hold still, zero twist), where the norm has a kink. The gradient is
    # the subgradient 0 there, not NaN (sqrt's infinite derivative at 0 times a zero factor).
    zero = jnp.zeros((P, 3))
    grad_at_rest = jax.jit(
        jax.grad(lambda t: dj.controller_objective(ctrl.spec, STATE, zero, w, t))
    )
    for t0 in (jnp.zeros((2, 6)), jnp.zeros((2, 6)).at[0, 0].set(1e-30)):
        g0 = grad_at_rest(t0)
        assert bool(jnp.all(jnp.isfinite(g0))), g0


def test_feasible_set_outside_jit_compiles_once(caplog):
    """``build_constraints`` and ``NewController.constraints`` called eagerly, state after state
    (the way a user inspects C): one compilation for the first state, none for later ones. (The
    stretch ratio's row-block loop used to be traced and compiled again on every call.)"""
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE)
    rng = np.random.default_rng(4)

    def states():
        for _ in range(3):
            p = REST_POS * 1.15 + 0.001 * rng.standard_normal(REST_POS.shape)
            yield dj.ObjectState.create(p, p[[0, P - 1]], STATE.gripper_rot)

    def both(s):
        a = ctrl.constraints(s)
        b = dj.build_constraints(ctrl.spec.settings, s.points, s.gripper_pos, REST, PAIRS, TABLE)
        return a, b

    first = both(next(states()))
    assert bool(first[0].cone_active) and bool(first[1].cone_active)
    with compiles_nothing(caplog):
        for s in states():
            a, b = both(s)
            np.testing.assert_array_equal(a.cone_axis, b.cone_axis)


def test_pure_controllers_outside_jit_compile_once(caplog):
    """``new_control`` and ``benchmark_control`` called eagerly, state after state: compiled for
    the first call only (``new_control``'s loops over fresh closures used to be compiled again on
    every call, seconds each), and equal to the controller objects' commands."""
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE)
    bench = dj.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS, obstacles=TABLE)
    rng = np.random.default_rng(5)
    w = jnp.ones(P)

    def both():
        d = jnp.asarray(DESIRED + 0.01 * rng.standard_normal(DESIRED.shape))
        q, _ = dj.new_control(ctrl.spec, STATE, d, w, jnp.zeros(12))
        qb, _ = dj.benchmark_control(bench.spec, STATE, d, w)
        np.testing.assert_allclose(q, ctrl(STATE, d)[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(qb, bench(STATE, d)[0], rtol=1e-12, atol=1e-15)

    both()
    with compiles_nothing(caplog):
        both()
        both()


def test_changing_a_controller_returns_a_new_one():
    ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE)
    with pytest.raises(AttributeError):
        ctrl.obstacles = ()  # type: ignore[misc]
    wall = dj.obstacles.Plane([0.0, 0.2, 0.0], [0, -1, 0])
    other = ctrl.replace(obstacles=(TABLE, wall))
    assert len(other.obstacles) == 2 and len(ctrl.obstacles) == 1
    # The new obstacles take effect: the wall's collision half-space stops the push toward it.
    state = dj.ObjectState.create(
        REST_POS, REST_POS[[0, -1]] + np.array([0, 0.18, 0.1]), np.stack([np.eye(3)] * 2)
    )
    q0, _ = ctrl(state, DESIRED * 5)
    q1, _ = other(state, DESIRED * 5)
    assert float(q1[0, 1]) < float(q0[0, 1])


def test_stretch_ratio_gradient_is_finite_everywhere():
    grad = jax.grad(lambda p: dj.stretch_ratio(p, REST))
    coincident = REST_POS.copy()
    coincident[3] = coincident[4]
    stretched = REST_POS * np.array([1.2, 1.0, 1.0])
    stretched[5, 1] += 0.01
    for pts in (REST_POS, coincident, stretched, np.zeros_like(REST_POS)):
        assert bool(jnp.all(jnp.isfinite(grad(jnp.asarray(pts)))))
    # Away from ties the maximum is smooth: the gradient equals finite differences.
    rng = np.random.default_rng(4)
    generic = REST_POS * 1.1 + 0.003 * rng.standard_normal(REST_POS.shape)
    # (a finite-difference step of 1e-7 m stays inside the region of one maximising pair)
    check_grads(
        lambda p: dj.stretch_ratio(p, REST), (jnp.asarray(generic),), 1, modes=("rev",), eps=1e-7
    )
    check_grads(
        lambda p: dj.soft_stretch_ratio(p, REST, temperature=0.01),
        (jnp.asarray(generic),),
        1,
        modes=("fwd", "rev"),
        eps=1e-6,
    )
    soft = float(dj.soft_stretch_ratio(generic, REST, temperature=1e-3))
    hard = float(dj.stretch_ratio(generic, REST))
    assert hard <= soft <= hard + 1e-3 * np.log(P * (P - 1))
    # The subgradient at a tie is a convex combination of the tied pairs' gradients: its sum
    # over points is 0 (translation invariance) and it is finite at the all-collapsed state.
    g = grad(jnp.asarray(REST_POS))
    np.testing.assert_allclose(np.asarray(g).sum(axis=0), 0.0, atol=1e-9)


def test_stretch_ratio_float32_far_from_the_origin():
    far = (REST_POS + 100.0).astype(np.float32)
    got = float(dj.stretch_ratio(far, REST.astype(np.float32)))
    # float32 spacing at 100 m is 7.6e-6 m: on 2 cm segments that is a 4e-4 relative error in
    # the coordinates themselves; the old |a|^2 + |b|^2 - 2 a.b form returned 3.125 here.
    assert abs(got - 1.0) < 1e-3


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_results_come_back_in_the_inputs_dtype(dtype):
    state = _state(dtype=dtype)
    tw = np.zeros((2, 6), dtype)
    assert dj.predict(PARAMS, OBJ, state, tw, TABLE).dtype == dtype
    assert dj.batch_predict(PARAMS, OBJ, state, tw[None], TABLE).dtype == dtype
    assert dj.stretch_ratio(state.points, REST).dtype == dtype
    for backend in dj.Backend:
        ctrl = dj.NewController(OBJ, PAIRS, obstacles=TABLE, backend=backend)
        q, info = ctrl(state, DESIRED.astype(dtype))
        assert q.dtype == dtype
        assert int(info.status) == dj.Status.SOLVED
        assert float(jnp.abs(q).max()) > 0
    qb, _ = dj.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS)(state, DESIRED.astype(dtype))
    assert qb.dtype == dtype


def test_float32_with_x64_disabled():
    """In a fresh interpreter (x64 off, the JAX default) every entry point works in float32."""
    code = textwrap.dedent(
        """
        import numpy as np, jax, dirigid_jax as dj
        assert not jax.config.jax_enable_x64
        P = 12
        rest_pos = dj.rope_rest_positions(P, 0.02)
        rest = dj.euclidean_rest_distances(rest_pos)
        grasp = dj.grasp_from_indices(P, [[0], [P - 1]])
        obj = dj.DeformableObject.create(rest, grasp)
        pairs = dj.stretching_pairs(rest_pos, rest, grasp)
        pts = rest_pos * 1.2
        st = dj.ObjectState.create(pts, pts[[0, -1]] + [0, 0, 0.1], np.stack([np.eye(3)] * 2))
        table = dj.obstacles.Plane([0, 0, -0.05], [0, 0, 1])
        d = np.tile([0.3, 0.1, 0.0], (P, 1)); d[: P // 2, 0] *= -1
        for b in ("jax", "dykstra", "clarabel"):
            q, info = dj.NewController(obj, pairs, obstacles=table, backend=b)(st, d)
            assert q.dtype == np.float32, q.dtype
            assert dj.Status(int(info.status)) is dj.Status.SOLVED, (b, int(info.status))
            assert bool(info.stretching_active)
        out = dj.predict(dj.DirectionalRigidity(), obj, st, np.zeros((2, 6)), table)
        assert out.dtype == np.float32
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "ok" in out.stdout


def test_importing_the_library_does_not_import_mujoco():
    code = "import sys, dirigid_jax; print('mujoco' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_every_module_declares_its_public_names():
    import importlib
    import pkgutil

    import dirigid_jax

    for mod in pkgutil.walk_packages(dirigid_jax.__path__, "dirigid_jax."):
        if mod.name.split(".")[-1].startswith("_") or mod.name.startswith("dirigid_jax.sim"):
            continue
        m = importlib.import_module(mod.name)
        assert hasattr(m, "__all__"), mod.name
        for name in m.__all__:
            assert hasattr(m, name), (mod.name, name)
