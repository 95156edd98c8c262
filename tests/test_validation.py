"""Bad input raises ValueError at the Python boundary, naming the argument; shapes via jaxtyping."""

from __future__ import annotations

import jax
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


@pytest.mark.parametrize("path", ["in_place", "host_copy", "host_flag", "read"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_jax_twist_is_rejected(rope, bad, path, monkeypatch):
    """A JAX-array twist on the CPU is read in place by NumPy while the call runs (the default here);
    off the host (forced below, as on a GPU) one read before is checked on the host copy JAX
    keeps on it, any other inside the compiled call and its flag read back (written into host
    memory by the program, or -- where a platform cannot -- read back as an ordinary array).
    Every path: NaN or inf raises for predict and batch_predict, a finite twist gives the NumPy
    twist's answer; under an outer jit the check steps aside."""
    from dirigid_jax import models

    assert models._placement(jnp.zeros(2)) == ("cpu", True)  # the default path here
    assert models._host_default()  # ... and without asking for the placement
    assert models._host_flag_works(jax.default_backend())  # the CPU could write the flag too
    calls = []
    if path != "in_place":
        placement = models._placement
        monkeypatch.setattr(models, "_host_default", lambda: False)  # as on a GPU's backend

        def off_host(x):  # type: ignore[no-untyped-def]
            calls.append(x.shape)
            return placement(x)[0], False

        monkeypatch.setattr(models, "_placement", off_host)
    if path == "read":
        monkeypatch.setattr(models, "_host_flag_works", lambda platform: False)
    flagged = []
    for flag, fn in list(models._predict_checked_jit.items()):
        monkeypatch.setitem(
            models._predict_checked_jit,
            flag,
            lambda *a, fn=fn: (flagged.append(1), fn(*a))[1],
        )
    pts, rest, grasp, pos, rot = rope
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    params = dj.DirectionalRigidity()
    tw = np.full((2, 6), 0.01)
    tw_bad = tw.copy()
    tw_bad[1, 4] = bad
    bad_one, bad_batch, good = (
        jnp.asarray(tw_bad),
        jnp.asarray(np.stack([tw, tw_bad])),
        jnp.asarray(tw),
    )
    if path == "host_copy":  # read once before, as a GPU's read leaves an array: with the host
        # copy JAX keeps on it (on the CPU NumPy views the buffer and JAX keeps no copy)
        for x in (bad_one, bad_batch, good):
            x._npy_value = np.array(x)
    with pytest.raises(ValueError, match="twist: expected finite"):
        dj.predict(params, obj, state, bad_one)
    with pytest.raises(ValueError, match="twists: expected finite"):
        dj.batch_predict(params, obj, state, bad_batch)
    np.testing.assert_array_equal(
        np.asarray(dj.predict(params, obj, state, good)),
        np.asarray(dj.predict(params, obj, state, tw)),
    )
    traced = jax.jit(lambda t: dj.predict(params, obj, state, t))(jnp.asarray(tw_bad))
    assert not np.all(np.isfinite(np.asarray(traced)))
    assert len(calls) == (0 if path == "in_place" else 3)  # the forced path was taken
    assert len(flagged) == (2 if path in ("host_flag", "read") else 0)  # the flag's program
    if path == "host_copy":
        assert isinstance(getattr(good, "_npy_value", None), np.ndarray)  # the copy was used


class _NdarraySubclass(np.ndarray):
    """Any NumPy subclass goes predict's general way (its shortcut takes plain arrays only)."""


def test_predict_plain_host_call_is_taken_only_where_the_general_path_changes_nothing(rope):
    """predict's shortcut (:func:`models._plain_host_call`) takes exactly the common case -- a
    float twist of shape (G, 6) in host memory (NumPy, or concrete JAX on the CPU backend), no
    obstacles, a positive finite Python float dt, shapes that match -- and gives the general
    path's answer to the bit; every other input goes the general way (and its errors), NaN and
    inf raise either way."""
    pts, rest, grasp, pos, rot = rope
    obj = dj.DeformableObject.create(rest, grasp)
    state = dj.ObjectState.create(pts, pos, rot)
    params = dj.DirectionalRigidity()
    tw = jnp.asarray(np.full((2, 6), 0.01))
    plain = models._plain_host_call
    assert plain(params, obj, state, tw, None, 0.01)
    assert plain(dj.DiminishingRigidity(), obj, state, tw.astype(jnp.float32), None, 1e-9)
    general = models._run_checked(
        "twist",
        models._predict_jit,
        models._predict_checked_jit,
        tw,
        params,
        obj,
        state,
        None,
        0.01,
    )
    np.testing.assert_array_equal(np.asarray(dj.predict(params, obj, state, tw)), general)
    for tw_np in (np.asarray(tw), np.asarray(tw, np.float32)):  # NumPy twists: taken too
        assert plain(params, obj, state, tw_np, None, 0.01)
        general_np = models._run_checked(
            "twist",
            models._predict_jit,
            models._predict_checked_jit,
            tw_np,
            params,
            obj,
            state,
            None,
            0.01,
        )
        np.testing.assert_array_equal(
            np.asarray(dj.predict(params, obj, state, tw_np)), np.asarray(general_np)
        )
        for bad in (np.nan, np.inf, -np.inf):
            t_bad = tw_np.copy()
            t_bad[0, 2] = bad
            with pytest.raises(ValueError, match="twist: expected finite"):
                dj.predict(params, obj, state, t_bad)
    other = dj.ObjectState.create(pts[:-1], pos, rot)
    sphere = dj.obstacles.Sphere(center=np.zeros(3), radius=0.1)
    declined = [
        (params, obj, state, np.asarray(tw).astype(np.int64), None, 0.01),  # NumPy integer
        (params, obj, state, np.asarray(tw).reshape(12), None, 0.01),  # NumPy (6G,)
        (params, obj, state, np.asarray(tw).view(_NdarraySubclass), None, 0.01),  # a subclass
        (params, obj, state, tw.reshape(12), None, 0.01),  # (6G,)
        (params, obj, state, tw.astype(jnp.int32), None, 0.01),  # integer
        (params, obj, state, tw[:1], None, 0.01),  # one gripper short
        (params, obj, state, tw, sphere, 0.01),  # obstacles
        (params, obj, state, tw, None, 1),  # int dt
        (params, obj, state, tw, None, np.float64(0.01)),  # NumPy dt
        (params, obj, state, tw, None, 0.0),
        (params, obj, state, tw, None, float("inf")),
        (params, obj, state, tw, None, float("nan")),
        (params, obj, other, tw, None, 0.01),  # state of another object
        (None, obj, state, tw, None, 0.01),
        (params, None, state, tw, None, 0.01),
        (params, obj, None, tw, None, 0.01),
    ]
    for args in declined:
        assert not plain(*args)
    seen = []
    jax.jit(lambda t: seen.append(plain(params, obj, state, t, None, 0.01)) or t)(tw)
    assert seen == [False]  # a tracer
    with pytest.raises(ValueError, match=r"state\.points: expected shape"):
        dj.predict(params, obj, other, tw)
    with pytest.raises(ValueError, match="dt"):
        dj.predict(params, obj, state, tw, dt=float("nan"))
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="twist: expected finite"):
            dj.predict(params, obj, state, tw.at[1, 5].set(bad))


def test_finite_check_agrees_on_both_sides_of_its_size_switch():
    """Up to SMALL_FINITE values the checks go through Python floats, past it through NumPy;
    both forms find NaN and inf (or a negative value) anywhere (first, last, inside a 2-D
    array) and accept the largest finite floats (and zeros)."""
    from dirigid_jax import _checks

    for n in (1, 12, _checks.SMALL_FINITE, _checks.SMALL_FINITE + 1, 1000):
        a = np.ones(n)
        assert _checks.all_finite(a)
        assert _checks.all_finite(np.full(n, np.finfo(float).max))
        assert _checks.all_finite(np.full(n, np.finfo(np.float32).max, np.float32))
        for bad in (np.nan, np.inf, -np.inf):
            for where in (0, n - 1):
                b = a.copy()
                b[where] = bad
                assert not _checks.all_finite(b)
                assert not _checks.all_finite(b.reshape(-1, 1))
                assert not _checks.all_finite(b.astype(np.float32))
        assert not _checks.any_negative(a) and not _checks.any_negative(0.0 * a)
        assert _checks.all_finite(a[:0]) and not _checks.any_negative(a[:0])
        for where in (0, n - 1):
            b = a.copy()
            b[where] = -1e-300
            assert _checks.any_negative(b) and _checks.any_negative(b.reshape(-1, 1))


def test_rotation_check_agrees_on_both_sides_of_its_size_switch():
    """Rotations of up to SMALL_FINITE values are checked through Python floats, more through
    NumPy: both accept random rotations (float32 rounding included) and reject the same
    perturbed, scaled, reflected, singular and NaN blocks, naming the same entry."""
    from dirigid_jax import _checks

    rng = np.random.default_rng(12)
    q, _ = np.linalg.qr(rng.standard_normal((40, 3, 3)))
    good = q * np.sign(np.linalg.det(q))[:, None, None]  # det +1
    tol = _checks.ROTATION_TOLERANCE
    bad = {
        "off": good[0] + np.diag([0.0, 3.0 * tol, 0.0]),
        "scaled": 1.001 * good[1],
        "reflected": good[2] @ np.diag([1.0, 1.0, -1.0]),
        "singular": np.zeros((3, 3)),
        "nan": np.full((3, 3), np.nan),
    }
    for n in (1, 2, _checks.SMALL_FINITE // 9, _checks.SMALL_FINITE // 9 + 1, 40):
        block = good[:n]
        assert (block.size <= _checks.SMALL_FINITE) == (n <= _checks.SMALL_FINITE // 9)
        _checks.rotations("r", block)
        _checks.rotations("r", block.astype(np.float32))
        _checks.rotations("r", block + 0.1 * tol)  # within the tolerance
        for m in bad.values():
            for at in {0, n - 1}:
                b = block.copy()
                b[at] = m
                with pytest.raises(ValueError, match=f"r: expected rotation.*entry {at} is"):
                    _checks.rotations("r", b)
    _checks.rotations("r", good[0])  # one (3, 3) matrix
    with pytest.raises(ValueError, match="entry 0 is not one"):
        _checks.rotations("r", bad["reflected"])


def test_as_jax_moves_host_arrays_as_jnp_asarray_does_and_keeps_jax_arrays():
    from dirigid_jax import _checks

    a, b = np.arange(6.0).reshape(2, 3), np.eye(3, dtype=np.float32)
    c = jnp.ones(4)
    out = _checks.as_jax(a, c, b)
    assert out[1] is c
    for got, ref in zip(out, (jnp.asarray(a), c, jnp.asarray(b)), strict=True):
        assert isinstance(got, jax.Array) and got.dtype == ref.dtype
        assert got.weak_type == ref.weak_type
        np.testing.assert_array_equal(got, ref)
    assert _checks.as_jax(c) == (c,)
    traced = jax.jit(lambda x: _checks.as_jax(x, a)[0] * 2.0)(c)  # a tracer passes through
    np.testing.assert_array_equal(traced, 2.0 * c)


def test_desired_velocity_of_nan_or_inf_is_rejected_on_both_sides_of_the_switch():
    """The controller's desired velocities go through the same check: small objects by Python
    floats, large ones by NumPy; either way a NaN names the argument."""
    from dirigid_jax import _checks

    for p in (8, _checks.SMALL_FINITE // 3 + 2):  # 24 and 261 desired values
        rest_pos, rest, grasp, obj = _rope_obj(p)
        ctrl = dj.NewController(obj, dj.stretching_pairs(rest_pos, rest, grasp))
        state = dj.ObjectState.create(rest_pos, rest_pos[[0, p - 1]], np.stack([np.eye(3)] * 2))
        desired = np.zeros((p, 3))
        ctrl(state, desired)
        for bad in (np.nan, np.inf):
            d = desired.copy()
            d[p // 2, 1] = bad
            with pytest.raises(ValueError, match="desired_velocity: expected finite"):
                ctrl(state, d)
        w = np.ones(p)
        w[-1] = -0.5
        with pytest.raises(ValueError, match="weights: expected non-negative"):
            ctrl(state, desired, w)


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


# ----------------------------------------------------------------------------------------------
# Nonsense that used to be accepted silently, and errors that used to be confusing
# ----------------------------------------------------------------------------------------------


def _rope_obj(n=8, grippers=2):
    rest_pos = dj.rope_rest_positions(n, 0.02)
    rest = dj.euclidean_rest_distances(rest_pos)
    held = [[0], [n - 1]][:grippers]
    grasp = dj.grasp_from_indices(n, held)
    return rest_pos, rest, grasp, dj.DeformableObject.create(rest, grasp)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: dj.OptimizerSettings(max_backtracks=-3), "max_backtracks"),
        (lambda: dj.OptimizerSettings(fd_step=0.0), "fd_step"),
        (lambda: dj.OptimizerSettings(max_iterations=2.5), "max_iterations"),
        (lambda: dj.OptimizerSettings(shrink=1.0), "shrink"),
        (lambda: dj.OptimizerSettings(gradient="numerical"), "gradient"),
        (lambda: dj.OptimizerSettings(rel_tol=float("nan")), "rel_tol"),
        (lambda: dj.ConstraintSettings(s_s=1.0), "s_s"),
        (lambda: dj.ConstraintSettings(gamma_s=0.9), "gamma_s"),
        (lambda: dj.ConstraintSettings(l_c="far"), "l_c"),
        (lambda: dj.ConstraintSettings(velocity_bound="both"), "velocity_bound"),
        (lambda: dj.BenchmarkSettings(damping=0.0), "damping"),
        (lambda: dj.BenchmarkSettings(beta_c=-1.0), "beta_c"),
        (lambda: dj.DirectionalRigidity(k_g=jnp.asarray(-1.0)), "k_g"),
        (lambda: dj.DirectionalRigidity(k_D=jnp.asarray(np.nan)), "k_D"),
        (lambda: dj.DiminishingRigidity(k_rot=jnp.asarray(-2.0)), "k_rot"),
        (lambda: dj.DirectionalRigidity(k_r="big"), "k_r"),
        (lambda: dj.obstacles.Sphere([0, 0, 0], jnp.asarray(-0.1)), "Sphere.radius"),
        (lambda: dj.obstacles.Sphere([0, 0, np.nan], 0.1), "Sphere.center"),
        (lambda: dj.obstacles.Capsule([0, 0, 0], [1, 0, 0], 0.0), "Capsule.radius"),
        (lambda: dj.obstacles.Cylinder([0, 0, 0], [0, 0, 0], 0.1, 0.1), "Cylinder.axis"),
        (lambda: dj.obstacles.Box([0, 0, 0], jnp.asarray([0.1, -0.1, 0.1])), "Box.half_extents"),
        (lambda: dj.obstacles.Plane([0, 0, 0], [0, 0, 0]), "Plane.normal"),
        (lambda: dj.obstacles.union(1, 2), "Union.primitives"),
        (lambda: dj.obstacles.union(), "union"),
        (lambda: dj.rope_rest_positions(2.5, 0.02), "num_points"),
        (lambda: dj.rope_rest_positions(10, -0.02), "segment_length"),
        (lambda: dj.cloth_rest_positions(3, 1, 0.1, 0.1), "num_y"),
        (lambda: dj.grasp_from_indices(5, [[0], [7]]), "indices_per_gripper"),
        (lambda: dj.grasp_from_indices(5, []), "indices_per_gripper"),
        (lambda: dj.grasp_from_radius(np.zeros((4, 3)), np.zeros((1, 3)), -1.0), "radius"),
        (lambda: dj.cloth_edges(3, 3, diagonals="yes"), "diagonals"),
    ],
)
def test_nonsense_settings_and_constructors_are_rejected(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_rest_distances_must_be_a_metric_of_distinct_points():
    _rest_pos, rest, grasp, _ = _rope_obj()
    lopsided = rest.copy()
    lopsided[0, 3] += 0.01
    with pytest.raises(ValueError, match="rest_distances: expected a symmetric"):
        dj.DeformableObject.create(lopsided, grasp)
    with pytest.raises(ValueError, match="rest_distances: expected positive distances"):
        dj.DeformableObject.create(np.zeros_like(rest), grasp)
    with pytest.raises(ValueError, match="rest_distances: expected a zero diagonal"):
        dj.DeformableObject.create(rest + np.eye(len(rest)), grasp)


def test_stretching_pairs_from_another_object_are_rejected():
    rest_pos, rest, _grasp, obj = _rope_obj(8)
    _, _, _, _other = _rope_obj(12)
    pairs12 = dj.stretching_pairs(
        dj.rope_rest_positions(12, 0.02),
        dj.euclidean_rest_distances(dj.rope_rest_positions(12, 0.02)),
        dj.grasp_from_indices(12, [[0], [11]]),
    )
    with pytest.raises(ValueError, match="pairs"):
        dj.NewController(obj, pairs12)
    three = dj.grasp_from_indices(8, [[0], [4], [7]])
    pairs3 = dj.stretching_pairs(rest_pos, rest, three)
    with pytest.raises(ValueError, match="pairs: expected 2 ordered gripper pairs"):
        dj.NewController(obj, pairs3)
    swapped = dj.StretchingPairs(
        gripper=jnp.asarray([0, 1]),
        other=jnp.asarray([1, 0]),
        anchor=jnp.asarray([7, 0]),  # anchors held by the *other* gripper
        neighbour=jnp.asarray([6, 1]),
    )
    with pytest.raises(ValueError, match=r"pairs\.anchor"):
        dj.NewController(obj, swapped)


def test_states_of_another_object_reach_the_controllers_with_a_clear_error():
    rest_pos, rest, grasp, obj = _rope_obj(8)
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    ctrl = dj.NewController(obj, pairs)
    bench = dj.BenchmarkController(obj, dj.rope_edges(8), rest_pos)
    wrong_p = dj.ObjectState.create(np.zeros((9, 3)), np.zeros((2, 3)), np.stack([np.eye(3)] * 2))
    wrong_g = dj.ObjectState.create(np.zeros((8, 3)), np.zeros((1, 3)), np.eye(3)[None])
    for c in (ctrl, bench):
        with pytest.raises(ValueError, match=r"state.points: expected shape \(8, 3\)"):
            c(wrong_p, np.zeros((8, 3)))
        with pytest.raises(ValueError, match=r"state.gripper_pos: expected shape \(2, 3\)"):
            c(wrong_g, np.zeros((8, 3)))
        with pytest.raises(ValueError, match="state: expected an ObjectState"):
            c("state", np.zeros((8, 3)))
    with pytest.raises(ValueError, match="dt: expected a number, got None"):
        dj.predict(
            dj.DirectionalRigidity(),
            obj,
            wrong_g.__class__.create(np.zeros((8, 3)), np.zeros((2, 3)), np.stack([np.eye(3)] * 2)),
            np.zeros(12),
            dt=None,
        )
    with pytest.raises(ValueError, match="chunk"):
        dj.stretch_ratio(rest_pos, rest, chunk=0)
    with pytest.raises(ValueError, match="settings: expected ConstraintSettings"):
        dj.NewController(obj, pairs, settings=dj.OptimizerSettings())
    with pytest.raises(ValueError, match="backend"):
        dj.NewController(obj, pairs, backend="gurobi")
    with pytest.raises(ValueError, match="warm_start"):
        ctrl(
            dj.ObjectState.create(rest_pos, rest_pos[[0, -1]], np.stack([np.eye(3)] * 2)),
            np.zeros((8, 3)),
            warm_start=np.zeros(7),
        )
