"""Property-based input checks: malformed inputs to every public entry point raise a ValueError
naming the argument; valid inputs give finite outputs."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import dirigid_jax as dj

P = 6
REST_POS = dj.rope_rest_positions(P, 0.02)
REST = dj.euclidean_rest_distances(REST_POS)
GRASP = dj.grasp_from_indices(P, [[0], [P - 1]])
OBJ = dj.DeformableObject.create(REST, GRASP)
PAIRS = dj.stretching_pairs(REST_POS, REST, GRASP)
ROT = np.stack([np.eye(3)] * 2)
STATE = dj.ObjectState.create(REST_POS, REST_POS[[0, -1]] + [0, 0, 0.1], ROT)
NEW = dj.NewController(OBJ, PAIRS)
BENCH = dj.BenchmarkController(OBJ, dj.rope_edges(P), REST_POS)
TABLE = dj.obstacles.Plane([0, 0, -0.1], [0, 0, 1])


@dataclass(frozen=True)
class Arg:
    """A valid value and which mutations make it invalid."""

    value: Any
    array: bool = True  # shape and NaN mutations apply
    nonneg: bool = False  # a negative value is invalid
    positive: bool = False  # zero is invalid too
    label: str | None = None  # the name the error must mention (default: the argument's)


def _pts(p=P):
    return REST_POS.copy() if p == P else dj.rope_rest_positions(p, 0.02)


ENTRIES: dict[str, tuple[Callable[..., Any], dict[str, Arg]]] = {
    "predict": (
        lambda params, twist, dt: dj.predict(params, OBJ, STATE, twist, TABLE, dt),
        {
            "params": Arg(dj.DirectionalRigidity(), array=False),
            "twist": Arg(np.zeros((2, 6))),
            "dt": Arg(0.01, array=False, positive=True),
        },
    ),
    "batch_predict": (
        lambda twists: dj.batch_predict(dj.DiminishingRigidity(), OBJ, STATE, twists),
        {"twists": Arg(np.zeros((4, 2, 6)))},
    ),
    "directional_rigidity_jacobian": (
        lambda points, rest_distances, gripper_pos, gripper_rot, twist, k_g, k_D, k_r: (
            dj.directional_rigidity_jacobian(
                points, rest_distances, GRASP, gripper_pos, gripper_rot, twist, k_g, k_D, k_r
            )
        ),
        {
            "points": Arg(_pts()),
            "rest_distances": Arg(REST),
            "gripper_pos": Arg(REST_POS[[0, -1]]),
            "gripper_rot": Arg(ROT),
            "twist": Arg(np.zeros((2, 6))),
            "k_g": Arg(4.0, array=False, nonneg=True),
            "k_D": Arg(10.0, array=False, nonneg=True),
            "k_r": Arg(20.0, array=False, nonneg=True),
        },
    ),
    "diminishing_rigidity_jacobian": (
        lambda points, k_trans, k_rot: dj.diminishing_rigidity_jacobian(
            points, REST, GRASP, REST_POS[[0, -1]], ROT, k_trans, k_rot
        ),
        {
            "points": Arg(_pts()),
            "k_trans": Arg(10.0, array=False, nonneg=True),
            "k_rot": Arg(10.0, array=False, nonneg=True),
        },
    ),
    "stretch_ratio": (
        lambda points, rest_distances: dj.stretch_ratio(points, rest_distances),
        {"points": Arg(_pts()), "rest_distances": Arg(REST)},
    ),
    "project_onto_obstacles": (
        lambda points, pdot, dt: dj.project_onto_obstacles(points, pdot, TABLE, dt),
        {
            "points": Arg(_pts()),
            "pdot": Arg(np.zeros((P, 3))),
            "dt": Arg(0.01, array=False, positive=True),
        },
    ),
    "ObjectState.create": (
        lambda points, gripper_pos, gripper_rot: dj.ObjectState.create(
            points, gripper_pos, gripper_rot
        ),
        {
            "points": Arg(_pts()),
            "gripper_pos": Arg(REST_POS[[0, -1]]),
            "gripper_rot": Arg(ROT),
        },
    ),
    "DeformableObject.create": (
        lambda rest_distances: dj.DeformableObject.create(rest_distances, GRASP),
        {"rest_distances": Arg(REST)},
    ),
    "NewController": (
        lambda desired_velocity, weights, warm_start: NEW(
            STATE, desired_velocity, weights, warm_start
        ),
        {
            "desired_velocity": Arg(np.zeros((P, 3))),
            "weights": Arg(np.ones(P), nonneg=True),
            "warm_start": Arg(np.zeros(12)),
        },
    ),
    "BenchmarkController": (
        lambda desired_velocity, weights: BENCH(STATE, desired_velocity, weights),
        {"desired_velocity": Arg(np.zeros((P, 3))), "weights": Arg(np.ones(P), nonneg=True)},
    ),
    "Sphere": (
        lambda center, radius: dj.obstacles.Sphere(center, radius),
        {
            "center": Arg(np.zeros(3), label="Sphere.center"),
            "radius": Arg(0.1, array=False, positive=True, label="Sphere.radius"),
        },
    ),
    "Cylinder": (
        lambda center, radius, half_length: dj.obstacles.Cylinder(
            center, [0, 0, 1], radius, half_length
        ),
        {
            "center": Arg(np.zeros(3), label="Cylinder.center"),
            "radius": Arg(0.1, array=False, positive=True, label="Cylinder.radius"),
            "half_length": Arg(0.2, array=False, positive=True, label="Cylinder.half_length"),
        },
    ),
    "ConstraintSettings": (
        lambda dt, dq_max, l_c: dj.ConstraintSettings(dt=dt, dq_max=dq_max, l_c=l_c),
        {
            "dt": Arg(0.01, array=False, positive=True),
            "dq_max": Arg(0.002, array=False, positive=True),
            "l_c": Arg(0.023, array=False, nonneg=True),
        },
    ),
    "grasp_from_radius": (
        lambda points, gripper_pos, radius: dj.grasp_from_radius(points, gripper_pos, radius),
        {
            "points": Arg(_pts()),
            "gripper_pos": Arg(REST_POS[[0, -1]]),
            "radius": Arg(0.01, array=False, positive=True),
        },
    ),
}

MUTATIONS = ("drop_dim", "extra_dim", "resize", "nan", "inf", "string", "none", "negative", "zero")


def _mutate(arg: Arg, kind: str, rng: np.random.Generator) -> Any | None:
    """An invalid version of ``arg.value``, or None if ``kind`` does not apply to it."""
    v = arg.value
    if kind == "string":
        return "not a number"
    if kind == "none":
        return None
    if arg.array:
        a = np.array(v, dtype=float)
        if kind == "drop_dim":
            return a.reshape(-1)[:-1] if a.ndim == 1 else a[..., 0]
        if kind == "extra_dim":
            return a[..., None]
        if kind == "resize":  # the last axis is fixed (or tied to another) in every entry point
            return np.concatenate([a, a[..., :1]], axis=-1)
        if kind in ("nan", "inf"):
            a = a.copy()
            a.flat[int(rng.integers(a.size))] = np.nan if kind == "nan" else -np.inf
            return a
        if kind == "negative" and arg.nonneg:
            a = a.copy()
            a.flat[int(rng.integers(a.size))] = -1.0
            return a
        return None
    if not isinstance(v, float):
        return None
    if kind in ("nan", "inf"):
        return float("nan") if kind == "nan" else float("inf")
    if kind == "negative" and (arg.nonneg or arg.positive):
        return -abs(v) - 1.0
    if kind == "zero" and arg.positive:
        return 0.0
    if kind == "extra_dim":
        return np.array([v, v])
    return None


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    entry=st.sampled_from(sorted(ENTRIES)),
    which=st.integers(0, 10),
    kind=st.sampled_from(MUTATIONS),
    seed=st.integers(0, 2**16),
)
def test_malformed_inputs_raise_value_error_naming_the_argument(entry, which, kind, seed):
    fn, args = ENTRIES[entry]
    names = sorted(args)
    name = names[which % len(names)]
    bad = _mutate(args[name], kind, np.random.default_rng(seed))
    if bad is None and kind != "none":
        return
    if kind == "none" and name in ("weights", "warm_start"):
        return  # None means "default" for these optional arguments
    call = {k: a.value for k, a in args.items()}
    call[name] = bad
    label = args[name].label or name
    with pytest.raises(ValueError) as info:
        fn(**call)
    msg = str(info.value)
    assert re.search(rf"(^|[\s(.]){re.escape(label)}\b", msg), (entry, name, kind, msg)


def test_every_entry_point_accepts_its_valid_arguments():
    for entry, (fn, args) in ENTRIES.items():
        fn(**{k: a.value for k, a in args.items()}), entry


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.sampled_from([3, 7]),
    grippers=st.sampled_from([1, 2]),
    stretch=st.floats(0.5, 1.5),
    twist_scale=st.sampled_from([0.0, 1e-9, 0.01, 0.2, 5.0]),
)
def test_valid_inputs_give_finite_outputs(seed, n, grippers, stretch, twist_scale):
    rng = np.random.default_rng(seed)
    rest_pos = dj.rope_rest_positions(n, 0.02)
    rest = dj.euclidean_rest_distances(rest_pos)
    grasp = dj.grasp_from_indices(n, [[0], [n - 1]][:grippers])
    obj = dj.DeformableObject.create(rest, grasp)
    pts = rest_pos * stretch + 0.01 * rng.standard_normal(rest_pos.shape)
    held = [0, n - 1][:grippers]
    rot = np.linalg.qr(rng.standard_normal((grippers, 3, 3)))[0]
    rot = rot * np.sign(np.linalg.det(rot))[:, None, None]
    state = dj.ObjectState.create(pts, pts[held], rot)
    tw = twist_scale * rng.standard_normal((grippers, 6))
    for params in (dj.DirectionalRigidity(), dj.DiminishingRigidity()):
        out = dj.predict(params, obj, state, tw, TABLE)
        assert bool(jnp.all(jnp.isfinite(out)))
    assert np.isfinite(float(dj.stretch_ratio(pts, rest)))
    pairs = dj.stretching_pairs(rest_pos, rest, grasp)
    desired = rng.standard_normal((n, 3))
    q, info = dj.NewController(obj, pairs, obstacles=TABLE)(state, desired)
    assert bool(jnp.all(jnp.isfinite(q))) and np.isfinite(float(info.objective_end))
    qb, _ = dj.BenchmarkController(obj, dj.rope_edges(n), rest_pos, obstacles=TABLE)(state, desired)
    assert bool(jnp.all(jnp.isfinite(qb)))
