"""SDF primitives: signs, unit normals, exact ray entries vs a brute-force march, Eq. 9."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import dirigid_jax as dj
from dirigid_jax import obstacles as ob
from tests import reference as ref

# Bisection in the brute-force march resolves the entry fraction to ~1e-15; the normal from
# central differences (h = 1e-7) carries ~1e-8 error, which bounds the projected velocity error.
MARCH_TOL = 1e-6
# Rounding of the exact entry point onto the surface.
SURFACE_TOL = 1e-9

ROT = Rotation.from_euler("xyz", [0.3, -0.5, 0.9]).as_matrix()

PRIMS = {
    "sphere": (
        ob.Sphere([0.1, 0.0, 0.2], 0.15),
        lambda x: ref.sdf_sphere(x, np.array([0.1, 0.0, 0.2]), 0.15),
    ),
    "plane": (
        ob.Plane([0, 0, -0.1], [0.2, 0.1, 1.0]),
        lambda x: ref.sdf_plane(x, np.array([0, 0, -0.1]), np.array([0.2, 0.1, 1.0])),
    ),
    "capsule": (
        ob.Capsule([-0.1, 0.0, 0.0], [0.2, 0.1, 0.1], 0.08),
        lambda x: ref.sdf_capsule(x, np.array([-0.1, 0.0, 0.0]), np.array([0.2, 0.1, 0.1]), 0.08),
    ),
    "cylinder": (
        ob.Cylinder([0.0, 0.1, 0.0], [0.3, 0.0, 1.0], 0.1, 0.2),
        lambda x: ref.sdf_cylinder(
            x, np.array([0.0, 0.1, 0.0]), np.array([0.3, 0.0, 1.0]), 0.1, 0.2
        ),
    ),
    "box": (
        ob.Box([0.0, 0.0, 0.1], [0.1, 0.2, 0.05], ROT),
        lambda x: ref.sdf_box(x, np.array([0.0, 0.0, 0.1]), np.array([0.1, 0.2, 0.05]), ROT),
    ),
}


def _center(name):
    prim = PRIMS[name][0]
    return np.asarray(getattr(prim, "center", getattr(prim, "point", getattr(prim, "a", None))))


@pytest.mark.parametrize("name", list(PRIMS))
def test_sdf_matches_reference_and_normals_are_unit(name):
    prim, f = PRIMS[name]
    rng = np.random.default_rng(0)
    xs = _center(name) + rng.uniform(-0.4, 0.4, (200, 3))
    got = np.asarray(jax.vmap(prim.sdf)(jnp.asarray(xs)))
    want = np.array([f(x) for x in xs])
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert (got < 0).any() and (got > 0).any()
    n = np.asarray(jax.vmap(prim.outward_normal)(jnp.asarray(xs)))
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    # Outward: stepping along the normal increases the signed distance.
    got2 = np.asarray(jax.vmap(prim.sdf)(jnp.asarray(xs + 1e-4 * n)))
    assert np.all(got2 > got)


@pytest.mark.parametrize("name", list(PRIMS))
def test_ray_entry_matches_brute_force_march(name):
    prim, f = PRIMS[name]
    rng = np.random.default_rng(1)
    c = _center(name)
    entry, sdf = jax.jit(prim.ray_entry), jax.jit(prim.sdf)
    checked = hits = 0
    for _ in range(60):
        p = c + rng.uniform(-0.5, 0.5, 3)
        if f(p) <= 0.01:
            continue
        aim = c + rng.uniform(-0.1, 0.1, 3) - p
        delta = aim * rng.uniform(0.2, 1.6)
        hit, t = entry(jnp.asarray(p), jnp.asarray(delta))
        t_ref = ref.march_entry(f, p, delta)
        checked += 1
        if t_ref is None:
            assert not bool(hit)
        else:
            hits += 1
            assert bool(hit)
            assert abs(float(t) - t_ref) < 1e-9
            assert abs(float(sdf(jnp.asarray(p + float(t) * delta)))) < SURFACE_TOL
    assert checked > 20 and hits > 5 and hits < checked


def test_reference_march_skips_only_grid_points_it_may_skip():
    """The brute-force march skips grid points by the SDFs' Lipschitz bound; it must return
    exactly what evaluating every grid point returns, hits (some grazing) and misses alike."""
    fs = [PRIMS[k][1] for k in PRIMS]

    def f(x):
        return ref.union_sdf(x, fs)

    rng = np.random.default_rng(5)
    results = []
    for _ in range(40):
        p = rng.uniform(-0.5, 0.5, 3)
        if f(p) <= 0:
            continue
        centre = _center(list(PRIMS)[len(results) % len(PRIMS)])
        delta = (centre + rng.uniform(-0.25, 0.25, 3) - p) * rng.uniform(0.3, 1.5)
        fast = ref.march_entry(f, p, delta, steps=1000)
        full = ref.uniform_march_entry(f, p, delta, steps=1000)
        assert fast == full, (p, delta, fast, full)
        results.append(fast)
    hits = sum(t is not None for t in results)
    assert len(results) > 20 and 5 < hits < len(results)


def _aimed_steps(f, centres, seed, inside_every):
    """60 points outside the solid ``f`` (every ``inside_every``-th may be anywhere; 0: none)
    with velocities aimed at the centres in turn, reaching them within 0.3-2 steps of 0.1 s."""
    rng = np.random.default_rng(seed)
    pts, vel = [], []
    while len(pts) < 60:
        p = rng.uniform(-0.5, 0.5, 3)
        anywhere = inside_every and len(pts) % inside_every == 0
        if f(p) <= 0.01 and not anywhere:
            continue
        target = centres[len(pts) % len(centres)] + rng.uniform(-0.05, 0.05, 3)
        pts.append(p)
        vel.append((target - p) * rng.uniform(0.3, 2.0) / 0.1)
    return np.array(pts), np.array(vel)


def test_project_onto_obstacles_matches_brute_force_union():
    prims = [PRIMS[k][0] for k in PRIMS]
    fs = [PRIMS[k][1] for k in PRIMS]
    obs = ob.union(*prims)

    def f(x):
        return ref.union_sdf(x, fs)

    pts, vel = _aimed_steps(f, [_center(k) for k in PRIMS], seed=2, inside_every=5)
    got = np.asarray(dj.project_onto_obstacles(pts, vel, obs, 0.1))
    want = np.array([ref.project_point(f, p, v, 0.1) for p, v in zip(pts, vel, strict=True)])
    np.testing.assert_allclose(got, want, atol=MARCH_TOL * np.abs(vel).max())
    changed = np.linalg.norm(got - vel, axis=1) > 1e-9
    assert changed.sum() > 10 and (~changed).sum() > 3


def test_point_inside_moving_inward_slides_and_outward_is_unchanged():
    plane = ob.Plane([0, 0, 0], [0, 0, 1])
    pts = np.array([[0.0, 0, -0.01], [0.0, 0, 0.0], [0.0, 0, -0.01]])
    vel = np.array([[1.0, 0, -1], [1.0, 2, -3], [1.0, 0, 1]])
    got = np.asarray(dj.project_onto_obstacles(pts, vel, plane, 0.01))
    np.testing.assert_allclose(got, [[1, 0, 0], [1, 2, 0], [1, 0, 1]], atol=1e-15)


def test_no_obstacles_is_identity_and_zero_velocity_is_finite():
    pts = np.zeros((3, 3))
    vel = np.ones((3, 3))
    np.testing.assert_array_equal(dj.project_onto_obstacles(pts, vel, None, 0.01), vel)
    sphere = ob.Sphere([0, 0, 0.5], 0.1)

    def f(v):
        return ob.project_velocities(jnp.asarray(pts), v, sphere, 0.01)

    g = jax.jit(jax.jacrev(f))(jnp.zeros((3, 3)))
    assert bool(jnp.all(jnp.isfinite(g)))
    # A query exactly at a sphere's centre: normal is 0, value and gradient stay finite.
    h = jax.jit(jax.jacrev(lambda x: ob.project_velocities(x, jnp.ones((1, 3)), sphere, 0.01)))(
        jnp.array([[0, 0, 0.5]])
    )
    assert bool(jnp.all(jnp.isfinite(h)))


@settings(max_examples=60, deadline=None)
@given(
    name=st.sampled_from(list(PRIMS)),
    p=st.tuples(*[st.floats(-0.6, 0.6)] * 3),
    v=st.tuples(*[st.floats(-3, 3)] * 3),
)
def test_projected_step_never_ends_inside(name, p, v):
    prim, _ = PRIMS[name]
    p = np.asarray(p)
    if float(prim.sdf(jnp.asarray(p))) < 0:
        return
    v = np.asarray(v)
    dt = 0.1
    out = np.asarray(dj.project_onto_obstacles(p[None], v[None], prim, dt))[0]
    end = p + out * dt
    assert float(prim.sdf(jnp.asarray(end))) >= -SURFACE_TOL


def test_constructors_validate():
    with pytest.raises(ValueError, match=r"Sphere\.radius"):
        ob.Sphere([0, 0, 0], -1.0)
    with pytest.raises(ValueError, match=r"Sphere\.center"):
        ob.Sphere([0, 0], 1.0)
    with pytest.raises(ValueError, match=r"Plane\.normal"):
        ob.Plane([0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match=r"Box\.rotation"):
        ob.Box([0, 0, 0], [1, 1, 1], np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"Box\.half_extents"):
        ob.Box([0, 0, 0], [1, -1, 1])
    with pytest.raises(ValueError, match=r"Cylinder\.center"):
        ob.Cylinder([0, 0, np.nan], [0, 0, 1], 0.1, 0.2)
    with pytest.raises(ValueError, match="obstacles"):
        dj.project_onto_obstacles(np.zeros((2, 3)), np.zeros((2, 3)), "table", 0.01)
    with pytest.raises(ValueError, match="dt"):
        dj.project_onto_obstacles(np.zeros((2, 3)), np.zeros((2, 3)), None, -0.01)
    with pytest.raises(ValueError, match="pdot"):
        dj.project_onto_obstacles(np.zeros((2, 3)), np.zeros((3, 3)), None, 0.01)


def test_distance_and_normal_of_union():
    obs = ob.union(ob.Sphere([0, 0, 0], 0.1), ob.Plane([0, 0, -1], [0, 0, 1]))
    d, n = ob.distance_and_normal(obs, jnp.array([0.3, 0.0, 0.0]))
    assert abs(float(d) - 0.2) < 1e-12
    np.testing.assert_allclose(n, [1, 0, 0], atol=1e-12)


def test_zero_length_capsule_is_a_sphere_with_finite_gradients():
    c = np.array([0.1, -0.2, 0.3])
    cap = ob.Capsule(c, c, 0.05)
    sph = ob.Sphere(c, 0.05)
    rng = np.random.default_rng(4)
    sdf_c, sdf_s = jax.jit(cap.sdf), jax.jit(sph.sdf)
    ray_c, ray_s = jax.jit(cap.ray_entry), jax.jit(sph.ray_entry)
    for _ in range(20):
        x = jnp.asarray(c + rng.uniform(-0.3, 0.3, 3))
        assert abs(float(sdf_c(x)) - float(sdf_s(x))) < 1e-12
        delta = jnp.asarray(c - np.asarray(x)) * 2.0
        (h1, t1), (h2, t2) = ray_c(x, delta), ray_s(x, delta)
        assert bool(h1) == bool(h2)
        if bool(h1):
            assert abs(float(t1) - float(t2)) < 1e-12
    pts = jnp.asarray(c + 0.1 * rng.standard_normal((4, 3)))
    g = jax.jit(jax.jacrev(lambda v: ob.project_velocities(pts, v, cap, 0.1)))(jnp.ones((4, 3)))
    assert bool(jnp.all(jnp.isfinite(g)))


def _singular_points(name):
    """(kinks, degenerate): points where the SDF has a kink (edges, rims, corners, ties between
    faces: the normal follows JAX's conventions there) and points where its gradient is 0/0
    (centres, axes, the capsule's segment: any unit vector or zero is acceptable)."""
    prim = PRIMS[name][0]
    if name == "sphere":
        c = np.asarray(prim.center)
        return [c + np.array([0.15, 0.0, 0.0])], [c]
    if name == "plane":
        return [np.asarray(prim.point)], []
    if name == "capsule":
        a, b = np.asarray(prim.a), np.asarray(prim.b)
        return [a + np.array([0.0, 0.0, 0.08])], [a, b, 0.5 * (a + b)]
    if name == "cylinder":
        c, ax = np.asarray(prim.center), np.asarray(prim.axis)
        perp = np.cross(ax, [0.0, 1.0, 0.0])
        perp = perp / np.linalg.norm(perp)
        r, h = float(prim.radius), float(prim.half_length)
        kinks = [
            c + 0.3 * ax,  # on the axis beyond a cap (radial part 0, axial excess > 0)
            c + h * ax,  # cap centre
            c + r * perp + h * ax,  # rim
            c + (h - 0.05) * ax + (r - 0.05) * perp,  # inside, tie between cap and side
            c + 0.25 * ax + 0.2 * perp,  # outside, beyond the rim
        ]
        return kinks, [c, c + 0.1 * ax]
    c, he, rot = np.asarray(prim.center), np.asarray(prim.half_extents), np.asarray(prim.rotation)
    local = [
        he,  # corner
        [he[0], he[1], 0.0],  # edge
        [he[0], 0.0, 0.0],  # face centre
        [0.0, 0.0, 0.3],  # outside over a face, on an axis
        [he[0] - 0.02, 0.0, he[2] - 0.02],  # inside, tie between two faces
    ]
    return [c + rot @ np.asarray(x, float) for x in local], [c]


@pytest.mark.parametrize("name", list(PRIMS))
def test_closed_form_normals_equal_the_autodiff_normal_with_finite_jacobians(name):
    """Every primitive's closed-form outward normal against safe_normalize(grad sdf) at random
    points inside and outside and at the kinks (rims, edges, corners, ties between faces); at
    the degenerate points (centres, axes) a unit or zero vector; the closed form's Jacobian is
    finite at all of them."""
    prim = PRIMS[name][0]
    kinks, degenerate = _singular_points(name)
    rng = np.random.default_rng(7)
    x = jnp.asarray(np.concatenate([_center(name) + rng.uniform(-0.4, 0.4, (300, 3)), kinks]))
    got = np.asarray(jax.jit(jax.vmap(prim.outward_normal))(x))
    want = np.asarray(jax.jit(jax.vmap(prim.autodiff_normal))(x))
    np.testing.assert_allclose(got, want, atol=1e-12)
    special = jnp.asarray(np.array(kinks + degenerate))
    lengths = np.linalg.norm(np.asarray(jax.jit(jax.vmap(prim.outward_normal))(special)), axis=1)
    assert np.all((np.abs(lengths - 1.0) < 1e-12) | (lengths == 0.0)), lengths
    jac = jax.jit(jax.vmap(jax.jacfwd(prim.outward_normal)))(special)
    assert bool(jnp.all(jnp.isfinite(jac)))


def test_runs_of_one_primitive_type_match_the_brute_force_union():
    """Consecutive primitives of one type are evaluated as one batched primitive: Eq. 9 over
    (cylinder, cylinder, sphere, box, box, plane) equals the brute-force march of their union,
    and its gradient matches finite differences."""
    from jax.test_util import check_grads

    cyls = [
        (
            ob.Cylinder([0.0, 0.1, 0.0], [0.3, 0.0, 1.0], 0.1, 0.2),
            ([0.0, 0.1, 0.0], [0.3, 0.0, 1.0], 0.1, 0.2),
        ),
        (
            ob.Cylinder([0.3, -0.2, 0.1], [0.0, 1.0, 0.2], 0.06, 0.15),
            ([0.3, -0.2, 0.1], [0.0, 1.0, 0.2], 0.06, 0.15),
        ),
    ]
    boxes = [
        (
            ob.Box([-0.3, 0.2, 0.0], [0.05, 0.1, 0.08], ROT),
            ([-0.3, 0.2, 0.0], [0.05, 0.1, 0.08], ROT),
        ),
        (
            ob.Box([0.0, -0.35, 0.2], [0.1, 0.05, 0.05], None),
            ([0.0, -0.35, 0.2], [0.1, 0.05, 0.05], np.eye(3)),
        ),
    ]
    sph = ob.Sphere([-0.2, -0.2, -0.2], 0.1)
    plane = ob.Plane([0, 0, -0.35], [0.1, 0.0, 1.0])
    prims = (cyls[0][0], cyls[1][0], sph, boxes[0][0], boxes[1][0], plane)
    fs = [
        *[
            lambda x, a=a: ref.sdf_cylinder(x, np.array(a[0]), np.array(a[1]), a[2], a[3])
            for _, a in cyls
        ],
        lambda x: ref.sdf_sphere(x, np.array([-0.2, -0.2, -0.2]), 0.1),
        *[lambda x, a=a: ref.sdf_box(x, np.array(a[0]), np.array(a[1]), a[2]) for _, a in boxes],
        lambda x: ref.sdf_plane(x, np.array([0, 0, -0.35]), np.array([0.1, 0.0, 1.0])),
    ]
    centres = (
        [np.array(a[0]) for _, a in cyls]
        + [np.array([-0.2, -0.2, -0.2])]
        + [np.array(a[0]) for _, a in boxes]
    )

    def f(x):
        return ref.union_sdf(x, fs)

    pts, vel = _aimed_steps(f, centres, seed=11, inside_every=0)
    got = np.asarray(dj.project_onto_obstacles(pts, vel, prims, 0.1))
    want = np.array([ref.project_point(f, p, v, 0.1) for p, v in zip(pts, vel, strict=True)])
    np.testing.assert_allclose(got, want, atol=MARCH_TOL * np.abs(vel).max())
    changed = np.linalg.norm(got - vel, axis=1) > 1e-9
    assert changed.sum() > 10
    hit_types = {
        type(prims[int(np.argmin([fs[k](p + 0.1 * v * 0.999) for k in range(6)]))])
        for p, v, c in zip(pts, vel, changed, strict=True)
        if c
    }
    assert ob.Cylinder in hit_types and ob.Box in hit_types
    # Derivatives away from kinks: points and velocities nudged so no entry sits on an edge.
    sel = jnp.asarray(pts[changed][:8]), jnp.asarray(vel[changed][:8])
    check_grads(
        jax.jit(lambda p, v: ob.project_velocities(p, v, prims, 0.1)),
        sel,
        order=1,
        modes=["rev"],
        atol=1e-5,
        rtol=1e-5,
    )


def test_half_space_projection_on_components_equals_the_general_one():
    """``project_given_planes`` (the scoring's elementwise Eq. 9 for tables and walls) gives
    :func:`project_given`'s velocities: one plane and three (two of them parallel, so entries
    tie and the first plane must win), points outside, on and inside, velocities toward, along
    (rate 0) and away from the planes, and zero."""
    from dirigid_jax.obstacles import point_terms, project_given, project_given_planes

    rng = np.random.default_rng(42)
    floor = ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    twin = ob.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 2.0])  # the same half-space: ties
    wall = ob.Plane([0.3, 0.0, 0.0], [-1.0, 0.2, 0.1])
    points = rng.uniform([-0.1, -0.2, -0.01], [0.4, 0.2, 0.05], (40, 3))
    points[:4, 2] = 0.0  # on the floor
    vel = rng.standard_normal((25, 40, 3))
    vel[0] = 0.0
    vel[1, :, 2] = 0.0  # along the floor
    vel[2] *= 50.0  # steps that cross within dt
    dt = 0.01
    for planes in ((floor,), (floor, twin, wall), (wall, floor)):
        inside, n_in = jax.vmap(point_terms, in_axes=(None, 0))(planes, jnp.asarray(points))
        general = jax.vmap(
            jax.vmap(project_given, in_axes=(None, 0, 0, None, 0, 0)),
            in_axes=(None, None, 0, None, None, None),
        )(planes, jnp.asarray(points), jnp.asarray(vel), dt, inside, n_in)
        comps = project_given_planes(
            planes, jnp.asarray(points.T), jnp.asarray(np.moveaxis(vel, -1, 0)), dt, inside, n_in.T
        )
        np.testing.assert_allclose(np.stack(comps, -1), general, rtol=1e-12, atol=1e-15)
        assert np.any(np.asarray(general) != vel)  # the projection acted somewhere
