"""Both Jacobian models against the NumPy loop references; gradients; singular points; properties."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

import dirigid_jax as dj
from dirigid_jax import obstacles as ob
from dirigid_jax.models import directional_terms
from tests import reference as ref
from tests.helpers import cloth_case, rope_case

# Float64 agreement with the loop reference: only summation order differs.
REFERENCE_TOL = 1e-10


def _cases():
    rng = np.random.default_rng(0)
    out = []
    for kind, grippers, slack in [
        ("rope", 1, 0.0),
        ("rope", 1, 0.3),
        ("rope", 2, 0.0),
        ("rope", 2, 0.4),
        ("cloth", 2, 0.0),
        ("cloth", 2, 0.3),
    ]:
        for zero_twist in (False, True):
            if kind == "rope":
                pts, rest, grasp, pos, rot = rope_case(rng, 11, grippers, slack)
            else:
                pts, rest, grasp, pos, rot = cloth_case(rng, slack=slack)
            g = grasp.shape[0]
            twist = np.zeros((g, 6)) if zero_twist else rng.standard_normal((g, 6)) * 0.1
            out.append((pts, rest, grasp, pos, rot, twist))
    return out


CASES = _cases()


def _random_object(rng, kind, slack):
    """A cloth (two corner grasps) or a 9-point rope held at one end ("rope1") or both."""
    if kind == "cloth":
        return cloth_case(rng, slack=slack)
    return rope_case(rng, 9, 1 if kind == "rope1" else 2, slack)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_directional_jacobian_matches_reference(case):
    pts, rest, grasp, pos, rot, twist = CASES[case]
    for k in [(4.0, 10.0, 20.0), (2.5, 3.0, 10.0), (0.0, 0.0, 0.0)]:
        got = np.asarray(dj.directional_rigidity_jacobian(pts, rest, grasp, pos, rot, twist, *k))
        want = ref.directional_jacobian(pts, rest, grasp, pos, rot, twist, *k)
        assert got.shape == (3 * len(pts), 6 * len(grasp))
        np.testing.assert_allclose(got, want, atol=REFERENCE_TOL, rtol=0)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_diminishing_jacobian_matches_reference(case):
    pts, rest, grasp, pos, rot, _ = CASES[case]
    for k in [(10.0, 10.0), (14.0, 3.0)]:
        got = np.asarray(dj.diminishing_rigidity_jacobian(pts, rest, grasp, pos, rot, *k))
        want = ref.diminishing_jacobian(pts, rest, grasp, pos, rot, *k)
        np.testing.assert_allclose(got, want, atol=REFERENCE_TOL, rtol=0)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_predict_equals_jacobian_times_twist(case):
    pts, rest, grasp, pos, rot, twist = CASES[case]
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    for params, jac in [
        (
            dj.DirectionalRigidity(4.0, 10.0, 20.0),
            ref.directional_jacobian(pts, rest, grasp, pos, rot, twist, 4.0, 10.0, 20.0),
        ),
        (
            dj.DiminishingRigidity(10.0, 10.0),
            ref.diminishing_jacobian(pts, rest, grasp, pos, rot, 10.0, 10.0),
        ),
    ]:
        got = np.asarray(dj.predict(params, obj, state, twist))
        np.testing.assert_allclose(got.ravel(), jac @ twist.ravel(), atol=REFERENCE_TOL, rtol=0)
        # Flattened (6G,) twists are accepted too.
        flat = np.asarray(dj.predict(params, obj, state, twist.ravel()))
        np.testing.assert_array_equal(flat, got)


def test_batch_predict_matches_single():
    pts, rest, grasp, pos, rot, _ = CASES[10]
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    twists = np.random.default_rng(1).standard_normal((7, 2, 6)) * 0.1
    obs = ob.union(ob.Plane([0, 0, -0.001], [0, 0, 1]), ob.Sphere([0.15, 0.1, 0.05], 0.04))
    params = dj.DirectionalRigidity()
    batch = np.asarray(dj.batch_predict(params, obj, state, twists, obs, 0.05))
    assert batch.shape == (7, len(pts), 3)
    for n in range(7):
        single = np.asarray(dj.predict(params, obj, state, twists[n], obs, 0.05))
        np.testing.assert_allclose(batch[n], single, atol=1e-12, rtol=0)


@pytest.mark.parametrize("case", [4, 10])  # a two-gripper rope and a cloth
def test_component_major_layout_is_the_transpose(case):
    """component_predict (the controllers' (3, P) layout, the obstacle terms made once or inside)
    equals predict_velocities transposed, for both models, with obstacles; its twist gradient
    matches finite differences."""
    from dirigid_jax.models import component_predict

    pts, rest, grasp, pos, rot, twist = CASES[case]
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    pts_t = jnp.asarray(pts).T
    # A plane the rope or cloth straddles (inside, entering and clear points) and a sphere.
    obs = ob.as_primitives(
        ob.union(ob.Plane([0, 0, float(np.median(pts[:, 2]))], [0, 0, 1]), ob.Sphere(pts[3], 0.03))
    )
    terms = ob.component_point_terms(pts_t, obs)
    for k in range(len(pts)):
        inside, normal = ob.point_terms(obs, jnp.asarray(pts[k]))
        assert bool(terms[0][k]) == bool(inside)
        np.testing.assert_array_equal(np.asarray(terms[1][:, k]), np.asarray(normal))
    acted = []  # whether the obstacles changed any velocity (the case tests the projection)
    for params in (dj.DirectionalRigidity(4.0, 10.0, 20.0), dj.DiminishingRigidity(10.0, 14.0)):
        for obstacles in ((), obs):
            rows = np.asarray(dj.predict_velocities(params, obj, state, twist, obstacles, 0.05))
            cols = np.asarray(component_predict(params, obj, state, twist, obstacles, 0.05, pts_t))
            np.testing.assert_allclose(cols.T, rows, atol=1e-13, rtol=0)
        given_terms = component_predict(params, obj, state, twist, obs, 0.05, pts_t, terms)
        np.testing.assert_array_equal(np.asarray(given_terms), cols)
        acted.append(np.any(np.asarray(dj.predict_velocities(params, obj, state, twist)) != cols.T))

        def f(t, params=params):  # type: ignore[no-untyped-def]
            return component_predict(params, obj, state, t, obs, 0.05, pts_t, terms)

        check_grads(jax.jit(f), (jnp.asarray(twist),), order=1, modes=("fwd", "rev"), eps=1e-6)
    assert any(acted)


def test_near_points_run_eq9_only_where_a_point_can_reach_and_change_nothing():
    """obstacles.near_points (what lets the controllers run Eq. 9 on the points near an
    obstacle only): for a 160-point cloth over a plane (capacity 32), no point near (level 0),
    a few (level 1: gathered in ascending order, padded with P) and a hundred (level 2: all
    points), exactly the points whose signed distance is within their reach; component_predict
    with it equals the full projection to the bit for twists within the speed bound, both
    models, eagerly and with the level decided inside jit; the projection acts at level 1; its
    gradients match finite differences there; the search's objective (loop_objective2) on this
    cloth equals the public one squared."""
    from dirigid_jax import controllers as ctl
    from dirigid_jax.models import component_predict, reach_bound

    rng = np.random.default_rng(11)
    pts, rest, grasp, pos, rot = cloth_case(rng, 16, 10)
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    num_p = len(pts)
    assert ob.near_capacities(num_p) == (32,)
    speed, dt = 0.3, 0.002
    pts_t = jnp.asarray(pts).T
    params_all = (dj.DirectionalRigidity(4.0, 10.0, 20.0), dj.DiminishingRigidity(10.0, 14.0))
    for params in params_all:
        reach = np.asarray(reach_bound(params, obj, state, speed)) * dt
        gap = np.sort(pts[:, 2] - reach)
        low = np.sort(pts[:, 2])[2]  # three points on or under the plane
        for want_level, h in ((0, gap[0] - 0.01), (1, low + 1e-9), (2, gap[99] + 1e-7)):
            obs = ob.as_primitives(
                ob.union(ob.Plane([0, 0, h], [0, 0, 1]), ob.Sphere([5.0, 5.0, 5.0], 0.1))
            )
            terms = ob.component_point_terms(pts_t, obs)
            near = ob.near_points(pts_t, terms, jnp.asarray(reach))
            sdf = np.asarray(terms[2])
            mask = sdf <= reach * (1.0 + 1e-3) + 1e-9
            assert int(near.level) == want_level
            assert int(mask.sum()) in ((0,), range(3, 33), (100,))[want_level]
            idx = np.asarray(near.index[0])
            k = min(int(mask.sum()), 32)
            np.testing.assert_array_equal(idx[:k], np.nonzero(mask)[0][:k])
            if want_level < 2:
                assert np.all(idx[k:] == num_p)
            for got, full in zip(near.terms[0], terms, strict=True):
                np.testing.assert_array_equal(
                    np.asarray(got)[..., :k], np.asarray(full)[..., idx[:k]]
                )

            def jitted(t, s, r, params=params, obs=obs, cull=True):  # type: ignore[no-untyped-def]
                terms = ob.component_point_terms(s, obs)
                near = ob.near_points(s, terms, r) if cull else None
                return component_predict(params, obj, state, t, obs, dt, s, terms, near=near)

            in_jit = jax.jit(jitted)
            in_jit_full = jax.jit(functools.partial(jitted, cull=False))
            acted = False
            for _ in range(6):
                twist = rng.standard_normal((2, 6))
                twist[:, 2] -= 3.0  # mostly downwards, into the plane
                twist *= (
                    speed * rng.uniform(0.2, 1.0) / np.linalg.norm(twist, axis=1, keepdims=True)
                )
                tw = jnp.asarray(twist)
                full = np.asarray(component_predict(params, obj, state, tw, obs, dt, pts_t, terms))
                culled = component_predict(params, obj, state, tw, obs, dt, pts_t, terms, near=near)
                np.testing.assert_array_equal(np.asarray(culled), full)
                r = jnp.asarray(reach)
                np.testing.assert_array_equal(
                    np.asarray(in_jit(tw, pts_t, r)), np.asarray(in_jit_full(tw, pts_t, r))
                )
                blind = np.asarray(component_predict(params, obj, state, tw, (), dt, pts_t))
                acted |= bool(np.any(blind != full))
            assert acted == (want_level > 0)
            if want_level == 1:

                def f(t, params=params, obs=obs, terms=terms, near=near):  # type: ignore[no-untyped-def]
                    return component_predict(
                        params, obj, state, t, obs, dt, pts_t, terms, near=near
                    )

                check_grads(jax.jit(f), (tw,), order=1, modes=("fwd", "rev"), eps=1e-6)
    # The controller's search objective on this cloth (level 1 for the plane as placed last).
    rest_pos = dj.cloth_rest_positions(16, 10, 0.3, 0.25)
    settings_ = dj.ConstraintSettings(dt=dt, dq_max=speed * dt / 1.5)
    h = np.sort(pts[:, 2])[5]
    ctrl = dj.NewController(
        obj,
        dj.stretching_pairs(rest_pos, rest, grasp),
        obstacles=ob.Plane([0, 0, h], [0, 0, 1]),
        settings=settings_,
    )
    desired = jnp.asarray(0.1 * rng.standard_normal((num_p, 3)))
    w = jnp.ones(num_p)
    f2 = jax.jit(ctl.loop_objective2(ctrl.spec, state, desired, w, settings_.radius))
    for _ in range(4):
        x = rng.standard_normal(12)
        x *= settings_.radius * rng.uniform(0, 1) / np.linalg.norm(x)
        want = float(dj.controller_objective(ctrl.spec, state, desired, w, x)) ** 2
        np.testing.assert_allclose(float(f2(jnp.asarray(x))), want, rtol=1e-12)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["rope1", "rope2", "cloth"]),
    slack=st.floats(0.0, 0.6),
    share=st.floats(0.0, 1.0),
)
def test_reach_bound_bounds_every_point_speed(seed, kind, slack, share):
    """models.reach_bound (what lets the controller skip Eq. 9 far from obstacles) is at least
    every point's speed, both models, for twists on the speed ball's surface split between v and
    omega in any proportion (the extremes included)."""
    from dirigid_jax.models import reach_bound

    rng = np.random.default_rng(seed)
    pts, rest, grasp, pos, rot = _random_object(rng, kind, slack)
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    g = grasp.shape[0]
    speed = 0.2
    for params in (dj.DirectionalRigidity(4.0, 10.0, 20.0), dj.DiminishingRigidity(10.0, 14.0)):
        bound = np.asarray(reach_bound(params, obj, state, speed))
        for _ in range(8):
            v = rng.standard_normal((g, 3))
            w = rng.standard_normal((g, 3))
            v *= np.sqrt(1.0 - share) / np.linalg.norm(v, axis=1, keepdims=True)
            w *= np.sqrt(share) / np.linalg.norm(w, axis=1, keepdims=True)
            twist = speed * np.concatenate([v, w], axis=1)  # |twist_g| = speed
            got = np.linalg.norm(np.asarray(dj.predict(params, obj, state, twist)), axis=1)
            assert np.all(got <= bound * (1 + 1e-12))


def test_stretch_ratio_matches_reference_and_chunks():
    rng = np.random.default_rng(2)
    pts, rest, *_ = cloth_case(rng)
    pts = pts * np.array([1.2, 0.9, 1.0])
    want = ref.stretch_ratio(pts, rest)
    for chunk in (1, 7, 30, 256):
        got = float(dj.stretch_ratio(pts, rest, chunk=chunk))
        assert abs(got - want) < REFERENCE_TOL
    # Few blocks: each pair once, through static triangle slices; many blocks (chunk 1 here):
    # the loop over full rows. Same value and the same (sub)gradient.
    from dirigid_jax.geometry import MAX_TRIANGLE_BLOCKS, stretch_ratio_core

    assert len(pts) > MAX_TRIANGLE_BLOCKS >= -(-len(pts) // 7)
    grads = [
        np.asarray(jax.grad(stretch_ratio_core)(jnp.asarray(pts), jnp.asarray(rest), chunk))
        for chunk in (1, 7)
    ]
    np.testing.assert_allclose(grads[0], grads[1], rtol=0, atol=1e-12)
    assert np.abs(grads[0]).max() > 0


def _cloth_400():
    rest_pos = dj.cloth_rest_positions(20, 20, 0.4, 0.4)
    return rest_pos, np.asarray(dj.euclidean_rest_distances(rest_pos))


def test_stretch_screen_decides_as_the_exact_test_and_falls_back_near_the_threshold():
    from dirigid_jax.geometry import (
        _screen_margin,
        stretch_exceeds_core,
        stretch_ratio_core,
        stretch_screen,
    )

    rest_pos, rest = _cloth_400()
    screen = stretch_screen(rest)
    assert screen is not None and screen.rest_squared.dtype == jnp.float32
    rng = np.random.default_rng(5)
    decided = fallback = 0
    for scale in (0.9, 1.0, 1.2):
        for offset in (0.0, 50.0):  # far from the origin: the centring keeps float32 exact enough
            pts = rest_pos * np.array([scale, 1.0, 1.0]) + offset
            pts = pts + 1e-4 * rng.standard_normal(pts.shape)
            p, r = jnp.asarray(pts), jnp.asarray(rest)
            gamma = float(stretch_ratio_core(p, r))
            # The margin against a plain NumPy maximum over all pairs, in float64.
            d2 = np.sum((pts[:, None] - pts[None]) ** 2, axis=-1)
            for factor in (0.99, 1.0 - 1e-9, 1.0 + 1e-9, 1.01):
                gamma_s = gamma * factor
                m, delta = _screen_margin(p, screen, gamma_s)
                exact = np.max(np.where(rest > 0, d2 - gamma_s**2 * rest**2, -np.inf))
                assert abs(float(m) - exact) <= float(delta) / 8  # the bound holds, 8x over
                got = bool(jax.jit(stretch_exceeds_core, static_argnums=3)(p, r, screen, gamma_s))
                assert got == bool(gamma > gamma_s) == (factor < 1)
                if abs(float(m)) <= float(delta):
                    fallback += 1
                else:
                    decided += 1
    assert decided >= 12 and fallback >= 12  # both ways of deciding ran


def _deformed_cloths(rest_pos, rng):
    """Current shapes of a flat cloth: scaled, jittered, folded over, bent far from the origin."""
    mid = np.median(rest_pos[:, 0])
    for kind in range(4):
        for _ in range(3):
            p = rest_pos.copy()
            if kind == 0:
                p = p * rng.uniform(0.8, 1.3, 3)
            elif kind == 1:
                p = p + 0.01 * rng.standard_normal(p.shape)
            elif kind == 2:  # half of it folded up by 90 degrees about x = mid
                m = p[:, 0] > mid
                p[m, 2], p[m, 0] = p[m, 0] - mid, mid
                p = p + 1e-4 * rng.standard_normal(p.shape)
            else:
                p = p + 0.02 * np.sin(7.0 * p[:, [1, 0, 0]] + rng.uniform(0, 6, 3)) + 50.0
            yield p


def test_planar_bound_bounds_gamma_and_decides_as_the_exact_test():
    """For a flat cloth the largest triangle stretch bounds Eq. 11's gamma from above and the
    largest edge ratio from below (on folded and far-off shapes too); the screen built on them
    answers gamma > gamma_s exactly as the exact test, deciding by the bound where it clears
    gamma_s and by the float32 screen in between."""
    from dirigid_jax.geometry import (
        PLANAR_MARGIN,
        PLANAR_REST_TOLERANCE,
        planar_edge_ratio,
        planar_sigma_max,
        stretch_exceeds_core,
        stretch_ratio_core,
        stretch_screen,
    )

    rest_pos, rest = _cloth_400()
    screen = stretch_screen(rest)
    assert screen is not None and screen.planar is not None
    exceeds = jax.jit(stretch_exceeds_core, static_argnums=3)
    rng = np.random.default_rng(11)
    paths = {"slack": 0, "stretched": 0, "screen": 0}
    for pts in _deformed_cloths(rest_pos, rng):
        p, r = jnp.asarray(pts), jnp.asarray(rest)
        gamma = float(stretch_ratio_core(p, r))
        sigma = float(planar_sigma_max(p, screen.planar))
        edge = float(planar_edge_ratio(p, screen.planar))
        # A plain NumPy maximum over all pairs, against both bounds.
        d = np.sqrt(np.sum((pts[:, None] - pts[None]) ** 2, axis=-1))
        plain = np.max(d[rest > 0] / rest[rest > 0])
        assert plain == pytest.approx(gamma, rel=1e-12)
        assert edge <= gamma * (1 + 1e-12) and gamma <= sigma * (1 + PLANAR_REST_TOLERANCE + 1e-12)
        for gamma_s in (
            0.9 * gamma,
            gamma * (1 - 1e-9),
            gamma * (1 + 1e-9),
            0.5 * (gamma + sigma),
            1.1 * sigma,
        ):
            got = bool(exceeds(p, r, screen, gamma_s))
            assert got == (gamma > gamma_s)
            if sigma <= gamma_s / (1 + PLANAR_REST_TOLERANCE + PLANAR_MARGIN):
                paths["slack"] += 1
            elif edge > gamma_s * (1 + PLANAR_MARGIN):
                paths["stretched"] += 1
            else:
                paths["screen"] += 1
    assert min(paths.values()) >= 5, paths  # every way of deciding ran
    # Under vmap over states (the condition batched: both ways run) the same answers.
    states = jnp.asarray(np.stack([rest_pos * 1.1, rest_pos * 0.95]))
    got = jax.vmap(lambda q: stretch_exceeds_core(q, jnp.asarray(rest), screen, 1.05))(states)
    assert got.tolist() == [True, False]


def test_planar_bound_only_for_flat_rest_distances():
    from dirigid_jax.geometry import mesh_rest_distances, planar_bound

    rest_pos, rest = _cloth_400()
    assert planar_bound(rest) is not None
    rope = np.abs(np.arange(300.0)[:, None] - np.arange(300.0)[None]) * 0.02
    assert planar_bound(rope) is None  # collinear: no plane
    ang = np.linspace(0.0, np.pi, 20)  # the 20 x 20 sheet rolled onto a half cylinder
    curved = np.stack(
        [
            np.repeat(0.1 * np.cos(ang), 20),
            np.repeat(0.1 * np.sin(ang), 20),
            np.tile(np.linspace(0, 0.4, 20), 20),
        ],
        axis=1,
    )
    assert planar_bound(np.asarray(dj.euclidean_rest_distances(curved))) is None
    geodesic = np.asarray(mesh_rest_distances(rest_pos, dj.cloth_edges(20, 20)))
    assert planar_bound(geodesic) is None  # along the mesh edges: longer than straight lines
    u = np.triu(np.random.default_rng(2).random(rest.shape), 1)
    noisy = rest * (1.0 + 1e-6 * (u + u.T))  # symmetric, off by up to 1e-6: not a flat sheet
    assert planar_bound(noisy) is None


def test_stretch_screen_only_where_it_applies():
    from dirigid_jax.geometry import stretch_screen

    _, rest = _cloth_400()
    assert stretch_screen(rest) is not None
    assert stretch_screen(rest[:255, :255]) is None  # below one row block
    assert stretch_screen(rest.astype(np.float32)) is None
    tiny = rest.copy()
    tiny[0, 1] = tiny[1, 0] = 1e-16  # its square would flush to zero in float32
    assert stretch_screen(tiny) is None


# ---------------------------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------------------------


def _setup(case=4):
    pts, rest, grasp, pos, rot, twist = CASES[case]
    obj = dj.DeformableObject.create(rest, grasp)
    return obj, jnp.asarray(pts), jnp.asarray(pos), jnp.asarray(rot), jnp.asarray(twist)


OBSTACLES = ob.union(
    ob.Plane([0.0, 0.0, -0.004], [0.0, 0.0, 1.0]),
    ob.Sphere([0.1, 0.03, 0.0], 0.02),
    ob.Box([0.05, -0.05, 0.0], [0.02, 0.03, 0.02], np.eye(3)),
    ob.Capsule([0.15, -0.02, -0.02], [0.15, 0.02, 0.03], 0.01),
    ob.Cylinder([0.2, 0.0, 0.0], [0.0, 1.0, 0.0], 0.01, 0.05),
)


@pytest.mark.parametrize(
    "params, obstacles",
    [
        (dj.DirectionalRigidity(), None),
        (dj.DiminishingRigidity(), None),
        (dj.DirectionalRigidity(), OBSTACLES),
        # The projection's derivatives do not depend on the model: the second model with
        # obstacles is the same check again (25 s), in the slow selection.
        pytest.param(dj.DiminishingRigidity(), OBSTACLES, marks=pytest.mark.slow),
    ],
    ids=["new", "benchmark", "new-obstacles", "benchmark-obstacles"],
)
def test_predict_gradients_match_finite_differences(params, obstacles):
    obj, pts, pos, rot, twist = _setup()

    def f_twist(t):
        return dj.predict_velocities(params, obj, dj.ObjectState(pts, pos, rot), t, obstacles, 0.05)

    def f_points(p):
        return dj.predict_velocities(
            params, obj, dj.ObjectState(p, pos, rot), twist, obstacles, 0.05
        )

    # jit: the same checks, compiled once instead of dispatched op by op (3x faster here).
    check_grads(jax.jit(f_twist), (twist,), order=1, modes=("fwd", "rev"), eps=1e-6)
    check_grads(jax.jit(f_points), (pts,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_gradients_with_respect_to_parameters():
    obj, pts, pos, rot, twist = _setup(6)
    state = dj.ObjectState(pts, pos, rot)

    def f(k):
        return dj.predict_velocities(dj.DirectionalRigidity(k[0], k[1], k[2]), obj, state, twist)

    check_grads(
        jax.jit(f), (jnp.array([4.0, 10.0, 20.0]),), order=1, modes=("fwd", "rev"), eps=1e-6
    )


def _all_finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree))


@pytest.mark.parametrize("obstacles", [None, OBSTACLES])
def test_finite_at_zero_twist_held_and_coincident_points(obstacles):
    obj, pts, pos, rot, _ = _setup(6)
    params = dj.DirectionalRigidity()
    # Coincident points: point 1 on top of held point 0; gripper centred on the held point.
    pts = pts.at[1].set(pts[0])
    pos = pos.at[0].set(pts[0])
    zero = jnp.zeros((2, 6))

    def f(t, p, k):
        prm = dj.DirectionalRigidity(k[0], k[1], k[2])
        return dj.predict_velocities(prm, obj, dj.ObjectState(p, pos, rot), t, obstacles, 0.01)

    k = jnp.array([params.k_g, params.k_D, params.k_r])
    fwd = jax.jit(jax.jacfwd(f, argnums=(0, 1, 2)))
    rev = jax.jit(jax.jacrev(f, argnums=(0, 1, 2)))
    for t in (zero, zero.at[0, 0].set(1e-9), jnp.ones((2, 6)) * 0.1):
        assert _all_finite(jax.jit(f)(t, pts, k))
        assert _all_finite(fwd(t, pts, k))
        assert _all_finite(rev(t, pts, k))
    # Every point coincident (a rope collapsed to a point): still finite.
    same = jnp.broadcast_to(pts[0], pts.shape)
    assert _all_finite(rev(zero, same, k))
    # k_D = 0 with coincident points: 0 ** 0 = 1, finite derivative in k_D.
    k0 = k.at[1].set(0.0)
    assert _all_finite(rev(jnp.ones((2, 6)), same, k0))


# ---------------------------------------------------------------------------------------------
# Properties
# ---------------------------------------------------------------------------------------------


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["rope1", "rope2", "cloth"]),
    slack=st.floats(0.0, 0.6),
    k=st.tuples(st.floats(0, 20), st.floats(0, 20), st.floats(0, 40)),
)
def test_weight_ranges(seed, kind, slack, k):
    rng = np.random.default_rng(seed)
    pts, rest, grasp, _, _ = _random_object(rng, kind, slack)
    obj = dj.DeformableObject.create(rest, grasp)
    theta = np.asarray(obj.geometry.theta)
    np.testing.assert_allclose(theta.sum(axis=1), 1.0, atol=1e-12)
    assert np.all((theta >= 0) & (theta <= 1))
    twist = jnp.asarray(rng.standard_normal((grasp.shape[0], 6)))
    alpha, beta, w_r = directional_terms(
        dj.DirectionalRigidity(*k), obj.geometry, jnp.asarray(pts), twist
    )
    alpha, beta, w_r = map(np.asarray, (alpha, beta, w_r))
    assert np.all((alpha > 0) & (alpha <= 1))
    assert np.all((beta >= 0) & (beta <= 1))
    assert np.all((w_r > 0) & (w_r <= 1))


@settings(max_examples=30, deadline=None)
@given(
    # Representative lengths (each new length compiles anew): the shortest, short, long.
    n=st.sampled_from([2, 3, 4, 7, 16, 40]),
    spacing=st.floats(0.005, 0.1),
    speed=st.floats(1e-3, 1.0),
    direction=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda d: np.linalg.norm(d) > 0.1
    ),
)
def test_pulling_taut_rope_away_moves_every_point_with_gripper(n, spacing, speed, direction):
    d = np.asarray(direction) / np.linalg.norm(direction)
    rest_pos = dj.rope_rest_positions(n, spacing, direction=d)
    obj = dj.DeformableObject.create(
        dj.euclidean_rest_distances(rest_pos), dj.grasp_from_indices(n, [[0]])
    )
    state = dj.ObjectState.create(rest_pos, rest_pos[:1], np.eye(3)[None])
    v = -speed * d  # away from the rope, along its axis
    twist = np.concatenate([v, np.zeros(3)])[None]
    pdot = np.asarray(dj.predict(dj.DirectionalRigidity(), obj, state, twist))
    np.testing.assert_allclose(pdot, np.broadcast_to(v, pdot.shape), atol=1e-9 * speed + 1e-12)


def test_pushing_slack_rope_moves_far_points_less():
    """The directional effect of Fig. 1: pushing toward the rope transmits less than pulling."""
    rest_pos = dj.rope_rest_positions(20, 0.02)
    obj = dj.DeformableObject.create(
        dj.euclidean_rest_distances(rest_pos), dj.grasp_from_indices(20, [[0]])
    )
    state = dj.ObjectState.create(rest_pos, rest_pos[:1], np.eye(3)[None])
    pull = np.asarray(dj.predict(dj.DirectionalRigidity(), obj, state, [[-0.1, 0, 0, 0, 0, 0]]))
    push = np.asarray(dj.predict(dj.DirectionalRigidity(), obj, state, [[0.1, 0, 0, 0, 0, 0]]))
    assert np.all(np.abs(push[1:, 0]) < np.abs(pull[1:, 0]))
    assert np.all(np.diff(np.abs(push[1:, 0])) < 0)  # diminishing along the rope
