"""MuJoCo ground truth: the real simulator behaves like rope and cloth, and says when it does not.

Behaviours, not constants: a rope pushed along its axis buckles, a gripper spin turns the rope
end, a drag moves the whole rope, every scene starts at rest, resting points lie on the model's
obstacle surfaces, the paper-resolution cloth hangs unstretched, the arms track without drift.
"""

from __future__ import annotations

import dataclasses
import functools
from types import SimpleNamespace

import jax
import mujoco
import numpy as np
import pytest

import dirigid_jax as dj
from dirigid_jax.sim import SCENE_NAMES, Scene, make_scene, scene_config
from dirigid_jax.sim import render as rd
from dirigid_jax.sim.arms import arm_names
from dirigid_jax.sim.objects import ClothSpec

HELD_TOL = 1e-3  # m: held points stay on their gripper (measured: 0 for free grippers)
MAX_POINT_SPEED = 3.0  # m/s: a scene driven gently never moves faster (no explosion)
AT_REST = 5e-3  # m/s: every point of a settled start is slower than this
SURFACE_TOL = 2e-3  # m: resting points lie on the model's obstacle surfaces within this


@functools.cache
def scene(name: str, arms: bool = False, resolution: float = 0.5):
    """Scenes are built (and settled) once per test session; tests reset them."""
    return make_scene(name, arms=arms, resolution=resolution)


def _fresh(name: str, arms: bool = False, resolution: float = 0.5):
    s = scene(name, arms, resolution)
    s.reset()
    return s


def _gentle_twist(k: int, num_grippers: int) -> np.ndarray:
    t = np.zeros((num_grippers, 6))
    t[:, 1] = 0.1 * np.cos(0.02 * k)
    t[:, 2] = 0.05 * np.sin(0.03 * k)
    t[:, 5] = 0.3 * np.sin(0.01 * k)
    return t


@pytest.mark.parametrize("arms", [False, True], ids=["free", "arms"])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_starts_at_rest_and_runs(name, arms):
    s = _fresh(name, arms)
    start = s.observe()
    assert start.time == 0.0
    obs = s.step(np.zeros((s.num_grippers, 6)))
    speed = np.abs(obs.points - start.points).max() / s.dt
    assert speed < AT_REST, f"not at rest: {speed * 1000:.2f} mm/s"
    prev = obs.points
    for k in range(40):
        tw = _gentle_twist(k, s.num_grippers)
        obs = s.step(tw)
        assert np.all(np.isfinite(obs.points)), f"NaN at step {k}"
        assert np.abs(obs.points - prev).max() / s.dt < MAX_POINT_SPEED
        assert obs.health.grasp_error < HELD_TOL
        assert not obs.health.warnings, obs.health.warnings
        # The realised twist: exact for free grippers; for arms the hands' measured motion,
        # close to the command once the servos are under way (a start transient of ~0.1 s).
        if not arms:
            np.testing.assert_allclose(obs.twist, tw, atol=1e-9)
        elif k >= 15:
            np.testing.assert_allclose(obs.twist, tw, atol=0.01)
        prev = obs.points
    assert obs.points.shape == (s.num_points, 3)
    assert obs.gripper_rot.shape == (s.num_grippers, 3, 3)
    assert isinstance(s.object_state(obs), dj.ObjectState)
    # The health's gripper penetration is minus the nearest obstacle's signed distance; the
    # reference is the obstacles' own JAX sdf (the health check computes it in NumPy).
    want = [-min(float(p.sdf(x)) for p in s.obstacles) for x in obs.gripper_pos]
    np.testing.assert_allclose(obs.health.gripper_penetration, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "name, arms",
    [(n, False) for n in SCENE_NAMES] + [("cloth-covering-two-cylinders", True)],
    ids=lambda v: v if isinstance(v, str) else ("arms" if v else "free"),
)
def test_a_settled_start_stays_at_rest(name, arms):
    # Not only its first step: with the grippers still for 3 s no point speeds up (a stick-slip
    # cycle -- the two-cylinder cloth under MuJoCo's default contact reached 8-18 mm/s -- or a
    # slow slide off an obstacle would).
    s = _fresh(name, arms)
    prev = s.observe().points
    fastest = 0.0
    for _ in range(300):
        obs = s.step(np.zeros((s.num_grippers, 6)))
        fastest = max(fastest, float(np.abs(obs.points - prev).max()) / s.dt)
        prev = obs.points
    assert fastest < AT_REST, f"moved at {fastest * 1000:.2f} mm/s"


def test_rope_buckles_under_an_axial_push():
    s = _fresh("rope-accuracy")
    p0 = s.observe().points
    push = np.zeros((1, 6))
    push[0, 0] = 0.05  # into the rope, along its axis: 10 cm in 2 s
    for _ in range(200):
        obs = s.step(push)
    far = slice(s.num_points // 2, s.num_points)
    travel = np.mean(obs.points[far, 0] - p0[far, 0])
    lateral = np.abs(obs.points[:, 1] - p0[:, 1]).max()
    assert travel < 0.1 / 3, f"far half moved {travel * 100:.1f} cm of 10 (slid as a rod)"
    assert lateral > 0.01, f"lateral deviation {lateral * 100:.2f} cm (did not buckle)"


def test_a_gripper_spin_turns_the_rope_end():
    s = _fresh("rope-accuracy")
    p0 = s.observe().points
    spin = np.zeros((1, 6))
    spin[0, 5] = np.pi / 2  # 90 degrees about the gripper z axis (vertical) in 1 s
    for _ in range(100):
        obs = s.step(spin)
    d0 = (p0[3] - p0[0])[:2]
    d1 = (obs.points[3] - obs.points[0])[:2]
    angle = np.degrees(np.arccos(d0 @ d1 / np.linalg.norm(d0) / np.linalg.norm(d1)))
    assert angle >= 45.0, f"the rope's first 6 cm turned {angle:.1f} degrees of 90"


def test_a_drag_moves_every_node():
    s = _fresh("rope-accuracy")
    p0 = s.observe().points
    pull = np.zeros((1, 6))
    pull[0, 0] = -0.05  # away from the rope: 5 cm in 1 s
    for _ in range(100):
        obs = s.step(pull)
    moved = p0[:, 0] - obs.points[:, 0]
    assert moved.min() >= 0.8 * 0.05, f"a node moved only {moved.min() * 100:.2f} cm of 5"
    assert np.all(obs.points[:, 2] > 0.0)  # on, not through, the table


@pytest.mark.parametrize("name", ["rope-wrapping-cylinder", "rope-matching-zig-path"])
def test_a_hanging_rope_at_rest_is_unstretched(name):
    obs = _fresh(name).observe()
    gamma = float(dj.stretch_ratio(obs.points, scene(name).rest_distances))
    assert gamma <= 1.01
    assert obs.health.stretch_ratio == pytest.approx(gamma, abs=1e-9)


def test_the_paper_resolution_cloth_hangs_unstretched():
    s = _fresh("cloth-passing-single-pole", resolution=1.0)
    assert s.num_points == 30 * 50
    obs = s.observe()
    gamma = float(dj.stretch_ratio(obs.points, s.rest_distances))
    assert gamma <= 1.05, gamma
    assert obs.health.stretch_ratio == pytest.approx(gamma, rel=1e-5)


def test_the_paper_resolution_cloth_dragged_on_the_table_is_solved_to_convergence_and_smooth():
    # CG stopped at its iteration cap on every step here and the cloth jittered at 0.092 m/s RMS
    # (each step's velocity minus its centred 0.1 s mean) under this 0.1 m/s drag; the scene's
    # Newton solve converges in a few iterations and jitters at 0.050 (docs/ground_truth.md).
    s = _fresh("cloth-accuracy", resolution=1.0)
    assert s.num_points == 30 * 50
    free = ~s.grasp.any(axis=0)
    drag = np.zeros((2, 6))
    drag[:, 0] = -0.1
    pts = [s.observe().points[free]]
    for _ in range(40):
        pts.append(s.step(drag).points[free])
        assert s.data.solver_niter[0] < s.model.opt.iterations, "the solve stopped at its cap"
    v = np.diff(np.array(pts), axis=0) / s.dt
    k = 10
    mean = np.stack([v[i - k // 2 : i + k // 2].mean(axis=0) for i in range(k, len(v) - k)])
    jitter = float(np.sqrt(np.mean(np.sum((v[k:-k] - mean) ** 2, axis=-1))))
    assert jitter < 0.07, f"jitter {jitter:.3f} m/s"


@pytest.mark.parametrize(
    "name, twist",
    [
        ("cloth-passing-single-pole", (-0.2, 0.0, 0.0)),  # pulled across its pole
        ("cloth-covering-two-cylinders", (-0.1, 0.0, -0.05)),  # dragged down over them
    ],
)
def test_cloth_pressed_against_its_obstacles_is_solved_to_convergence(name, twist):
    # CG stopped at its iteration cap on most of these steps (every step on the cylinders);
    # Newton converges in a few iterations (docs/ground_truth.md, "Options compared").
    s = _fresh(name)
    command = np.zeros((2, 6))
    command[:, :3] = twist
    contacts = 0
    for _ in range(50):
        s.step(command)
        contacts += int(s.data.ncon) > 0
        assert s.data.solver_niter[0] < s.model.opt.iterations, "the solve stopped at its cap"
    assert contacts >= 25, f"in contact on {contacts} of 50 steps"


@pytest.mark.parametrize("name", ["rope-accuracy", "cloth-covering-two-cylinders"])
def test_resting_points_lie_on_the_model_obstacle_surfaces(name):
    s = _fresh(name)
    pts = s.observe().points
    sdf = np.min(np.stack([np.asarray(jax.vmap(p.sdf)(pts)) for p in s.model_obstacles]), axis=0)
    # Points are vertex centres: in contact they sit on the surfaces grown by the vertex radius,
    # never deeper than SURFACE_TOL inside them.
    assert sdf.min() >= -SURFACE_TOL, f"a point sits {-sdf.min() * 1000:.2f} mm inside"
    on = np.abs(sdf) <= SURFACE_TOL
    assert on.sum() >= 3, "nothing rests on an obstacle"
    if name == "rope-accuracy":
        assert on.all(), "every node of a rope lying on the table rests on it"
    # The model-facing obstacles are the contact surfaces grown by the radius: exactly on faces
    # (and for planes, spheres, capsules everywhere); near box and cylinder edges the grown
    # solid keeps its sharp edge, so it is a little larger than the rounded offset surface.
    for bare, grown in zip(s.obstacles, s.model_obstacles, strict=True):
        g = np.asarray(jax.vmap(grown.sdf)(pts))
        b = np.asarray(jax.vmap(bare.sdf)(pts)) - s.spec_object.radius
        assert np.all(g <= b + 1e-12)
        if isinstance(bare, (dj.obstacles.Plane, dj.obstacles.Sphere, dj.obstacles.Capsule)):
            np.testing.assert_allclose(g, b, atol=1e-12)


def _table_contacts(model, data):
    """(positions, distances, normals) of the contacts in ``data``, the normal from the table."""
    pos = np.array([data.contact.pos[i] for i in range(data.ncon)])
    dist = np.array(data.contact.dist[: data.ncon])
    normal = np.array([data.contact.frame[i][:3] for i in range(data.ncon)])
    table = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "obstacle0")
    flip = np.array([data.contact.geom[i][0] != table for i in range(data.ncon)])
    return pos, dist, np.where(flip[:, None], -normal, normal)


def test_vertex_spheres_touch_the_table_where_the_rope_elements_do_without_duplicates():
    # rope-accuracy touches its table through one sphere per node (SceneConfig.vertex_contact);
    # the same state under the flex's own capsule elements has the same contacts, each interior
    # node reported twice (once per capsule sharing it).
    s = _fresh("rope-accuracy")
    for k in range(60):
        t = np.zeros((1, 6))
        t[0, 0], t[0, 1], t[0, 5] = 0.05, 0.03 * np.cos(0.05 * k), 0.5
        obs = s.step(t)
    assert np.all(obs.contacts.geoms.min(axis=1) == -1), "contacts report the object as -1"
    elements = Scene(dataclasses.replace(s.config, vertex_contact=()))
    d = mujoco.MjData(elements.model)
    mujoco.mj_setState(
        elements.model, d, s.save_state()["physics"], mujoco.mjtState.mjSTATE_INTEGRATION
    )
    for f in (mujoco.mj_kinematics, mujoco.mj_flex, mujoco.mj_collision):
        f(elements.model, d)
    np.testing.assert_allclose(d.flexvert_xpos, obs.points, atol=1e-12)
    pe, de, ne = _table_contacts(elements.model, d)
    ps, ds, ns = _table_contacts(s.model, s.data)
    assert len(ps) >= 25, f"the rope touches the table at {len(ps)} nodes"
    assert len(np.unique(ps.round(9), axis=0)) == len(ps), "one contact per node"
    assert len(pe) >= 1.8 * len(ps), f"{len(pe)} element contacts for {len(ps)} nodes"
    gap = np.linalg.norm(pe[:, None] - ps[None], axis=2)
    assert gap.min(axis=0).max() < 1e-12, "a sphere contact the elements do not have"
    near = gap.argmin(axis=1)
    deep = de < -1e-9  # exact touches (dist ~ 1e-18) may fall either side of zero
    assert gap.min(axis=1)[deep].max() < 1e-12, "an element contact the spheres do not have"
    np.testing.assert_allclose(de[deep], ds[near[deep]], atol=1e-12)
    np.testing.assert_allclose(ne[deep], ns[near[deep]], atol=1e-12)


def test_a_rope_past_the_table_edge_is_flagged():
    s = _fresh("rope-accuracy")
    pull = np.zeros((1, 6))
    pull[0, 0] = -0.5  # toward the table's edge at x = -1.0: the gripper reaches it after 1.24 s
    flagged = []
    for _ in range(150):
        obs = s.step(pull)
        flagged.append(obs.health.warnings.get("vertex_contact_off_face", 0))
    first = int(np.argmax(np.asarray(flagged) > 0))
    # Flagged: nodes past the edge near enough to the table (an element's length plus the
    # radius) that an element could touch the edge between its spheres.
    reach = s.spec_object.spacing + s.spec_object.radius
    near = np.asarray(jax.vmap(s.obstacles[0].sdf)(obs.points)) < reach
    past = int(np.sum((obs.points[:, 0] < -1.0) & near))
    assert past >= 1 and flagged[-1] == past, f"{past} nodes past the edge, {flagged[-1]} flagged"
    assert not any(flagged[:100]), f"flagged at step {first} with every node over the table"
    assert "warning:vertex_contact_off_face" in obs.health.flags()


def test_health_reports_each_new_mujoco_warning_once():
    """MuJoCo counts warnings in mjData; an observation reports the ones new since the last,
    by name and count, and a reset starts the counts again."""
    s = _fresh("rope-accuracy")
    still = np.zeros((1, 6))
    assert s.step(still).health.warnings == {}
    w = s.data.warning
    w[int(mujoco.mjtWarning.mjWARN_BADQACC)].number += 2  # as MuJoCo's own increments would
    w[int(mujoco.mjtWarning.mjWARN_CONTACTFULL)].number += 1
    obs = s.step(still)
    assert obs.health.warnings == {"mjWARN_BADQACC": 2, "mjWARN_CONTACTFULL": 1}
    assert "warning:mjWARN_BADQACC" in obs.health.flags()
    assert s.step(still).health.warnings == {}  # reported once
    w[int(mujoco.mjtWarning.mjWARN_BADQACC)].number += 1
    s.reset()  # the counts start again: nothing from before the reset is reported
    assert s.step(still).health.warnings == {}


@pytest.mark.parametrize(
    "index, match",
    [
        ((1,), r"vertex_contact: obstacle 1 must be a plane or a box with its \+z face up"),
        ((7,), r"vertex_contact: expected obstacle indices in \[0, 2\)"),
        ((True,), r"vertex_contact: expected obstacle indices"),
        (0, r"vertex_contact: expected a tuple of obstacle indices, got 0"),
    ],
)
def test_bad_vertex_contact_obstacles_are_named(index, match):
    cfg = scene_config("rope-wrapping-cylinder", False, 1.0)  # table, cylinder
    with pytest.raises(ValueError, match=match):
        Scene(dataclasses.replace(cfg, vertex_contact=index))


@pytest.mark.parametrize("name", ["rope-wrapping-cylinder", "cloth-covering-two-cylinders"])
def test_an_observation_is_one_instant(name):
    s = _fresh(name)
    obs = s.step(_gentle_twist(0, 2))
    d = mujoco.MjData(s.model)
    mujoco.mj_setState(s.model, d, s.save_state()["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(s.model, d)
    np.testing.assert_allclose(obs.points, d.flexvert_xpos, atol=1e-12)
    np.testing.assert_allclose(obs.gripper_pos, d.xpos[s._gripper_ids], atol=1e-12)
    assert len(obs.contacts) == d.ncon
    assert obs.health.grasp_error < 1e-9


@pytest.mark.slow  # 100 s of simulated arm motion (about 30 s); the short tracking tests stay default
def test_arms_track_the_integrated_reference_without_drift():
    s = _fresh("rope-wrapping-cylinder", arms=True)
    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 2 * np.pi, (2, 6))
    freq = rng.uniform(1.0, 2.0, (2, 6))
    pos0 = s.observe().gripper_pos.copy()
    ref_p, ref_r = pos0.copy(), s.observe().gripper_rot.copy()
    worst = 0.0
    for k in range(10_000):
        tw = np.cos(freq * k * s.dt + phase)
        tw[:, :3] *= 0.05 / np.sqrt(3)  # |v| <= 0.05 m/s
        tw[:, 3:] *= 0.3 / np.sqrt(3)  # |omega| <= 0.3 rad/s
        obs = s.step(tw)
        for g in range(2):
            ref_p[g] += tw[g, :3] * s.dt
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, ref_r[g].ravel())
            mujoco.mju_quatIntegrate(q, tw[g, 3:], s.dt)
            r = np.zeros(9)
            mujoco.mju_quat2Mat(r, q)
            ref_r[g] = r.reshape(3, 3)
        worst = max(worst, float(np.linalg.norm(obs.gripper_pos - ref_p, axis=1).max()))
        assert not obs.health.clipped
    assert worst <= 5e-4, f"hand drifted {worst * 1000:.3f} mm from the integrated reference"


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_arms_stand_on_pedestals_and_stay_clear(name):
    s = _fresh(name, arms=True)
    m, d = s.model, s.data
    links = [
        [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in arm_names(f"arm{a}_")[3][1:6]]
        for a in range(s.num_grippers)
    ]
    obstacles = [
        mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{k}")
        for k in range(len(s.obstacles))
    ]
    for a in range(s.num_grippers):
        base = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"arm{a}_base")]
        ped = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"arm{a}_pedestal")
        assert ped >= 0, "no pedestal"
        assert np.linalg.norm(base[:2] - s.observe().gripper_pos[a, :2]) > 0.3  # beside
    fromto = np.zeros(6)
    closest = np.inf
    for k in range(60):
        s.step(_gentle_twist(k, s.num_grippers))
        pairs = [(g, o) for arm in links for g in arm for o in obstacles]
        if len(links) == 2:
            pairs += [(g, h) for g in links[0] for h in links[1]]
        for g, o in pairs:
            closest = min(closest, mujoco.mj_geomDistance(m, d, g, o, 0.5, fromto))
    assert closest > 0.0, f"an arm link touches an obstacle or the other arm ({closest:.4f} m)"


def test_health_flags_tears_and_impossible_commands():
    s = _fresh("rope-wrapping-cylinder")
    apart = np.zeros((2, 6))
    apart[0, 0], apart[1, 0] = -0.5, 0.5  # pull the ends apart at 1 m/s
    flags = set()
    for _ in range(40):
        obs = s.step(apart)
        flags |= set(obs.health.flags())
    assert "tear" in flags and obs.health.stretch_ratio > s.tear_ratio
    s.reset()
    down = np.zeros((2, 6))
    down[:, 2] = -1.0  # drive both grippers down into the table at 1 m/s
    impossible, depth = False, -np.inf
    for _ in range(32):
        obs = s.step(down)
        impossible |= obs.health.impossible
        depth = max(depth, float(obs.health.gripper_penetration.max()))
    assert impossible and depth > 0.01


def test_settled_starts_are_cached_on_disk(tmp_path, monkeypatch):
    monkeypatch.setenv("DIRIGID_CACHE", str(tmp_path))
    a = make_scene("rope-accuracy")
    assert hasattr(a, "settle_time")  # settled by simulating
    assert len(list((tmp_path / "settled").glob("*.npz"))) == 1
    b = make_scene("rope-accuracy")
    assert not hasattr(b, "settle_time")  # loaded
    np.testing.assert_array_equal(a.reset().points, b.reset().points)


def test_bad_input_is_named():
    s = _fresh("rope-wrapping-cylinder")
    with pytest.raises(ValueError, match=r"twist: expected shape"):
        s.step(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="finite"):
        s.step(np.full((2, 6), np.nan))
    with pytest.raises(ValueError, match="exceeds"):
        s.step(np.array([[50.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="name"):
        make_scene("rope-on-the-moon")
    with pytest.raises(ValueError, match="arms: expected True or False"):
        make_scene("rope-accuracy", arms="no")
    with pytest.raises(ValueError, match="resolution"):
        make_scene("cloth-accuracy", resolution=0.0)
    other = _fresh("rope-accuracy").save_state()
    with pytest.raises(ValueError, match="state: saved from another scene"):
        s.load_state(other)


@pytest.mark.parametrize(
    "change, match",
    [
        ({"solver": "PGS"}, r"ClothSpec.solver: expected 'CG' or 'Newton'"),
        ({"impratio": 0.0}, r"ClothSpec.impratio: expected a finite number > 0"),
        ({"impratio": float("nan")}, r"ClothSpec.impratio"),
        ({"contact_solimp": (0.9, 0.95)}, r"ClothSpec.contact_solimp: expected \(dmin"),
        ({"contact_solimp": (0.0, 0.95, 0.001)}, r"contact_solimp\[0\] \(dmin\)"),
        ({"contact_solimp": (0.95, 0.9, 0.001)}, r"contact_solimp\[1\] \(dmax\).*>= 0.95"),
        ({"contact_solimp": (0.9, 1.0, 0.001)}, r"contact_solimp\[1\] \(dmax\).*< 1.0"),
        ({"contact_solimp": (0.9, 0.95, -1.0)}, r"contact_solimp\[2\] \(width\)"),
    ],
)
def test_bad_cloth_solver_settings_are_named(change, match):
    with pytest.raises(ValueError, match=match):
        ClothSpec(**change)


def test_save_and_load_state_reproduce_steps():
    s = _fresh("rope-matching-zig-path")
    for k in range(5):
        s.step(_gentle_twist(k, 2))
    saved = s.save_state()
    a = [s.step(_gentle_twist(k, 2)).points for k in range(5)]
    s.load_state(saved)
    b = [s.step(_gentle_twist(k, 2)).points for k in range(5)]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_obstacle_sdf_is_zero_on_mujoco_geom_surfaces():
    rng = np.random.default_rng(0)
    for name in SCENE_NAMES:
        s = scene(name)
        m, d = s.model, s.data
        for k, prim in enumerate(s.obstacles):
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{k}")
            center = d.geom_xpos[gid]
            hits = 0
            for _ in range(40):
                start = center + rng.uniform(-1.0, 1.0, 3)
                direction = center + rng.uniform(-0.02, 0.02, 3) - start
                gidout = np.array([-1], dtype=np.int32)
                dist = mujoco.mj_ray(m, d, start, direction, None, 1, -1, gidout)
                if dist < 0 or gidout[0] != gid:
                    continue
                hit = start + dist * direction
                assert abs(float(prim.sdf(hit))) < 1e-9, (name, k)
                hits += 1
            assert hits > 5, (name, k)


def test_render_frames_and_mp4(tmp_path):
    s = _fresh("rope-wrapping-cylinder")
    rec = rd.FrameRecorder(s, width=160, height=120)
    for k in range(3):
        s.step(_gentle_twist(k, 2))
        frame = rec.capture()
    rec.close()
    assert frame.shape[-1] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    rd.save_png(frame, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    out = rd.save_mp4(rec.frames, tmp_path / "run.mp4", fps=10)
    if out is not None:
        assert out.stat().st_size > 0


def test_matplotlib_fallback_reuses_its_figure_with_the_pixels_of_a_fresh_one():
    """Machines without OpenGL get matplotlib frames; one figure per recorder, updated per frame,
    must draw what a new figure per frame draws (moving points, a moving view cube)."""
    rng = np.random.default_rng(5)
    obs = [
        SimpleNamespace(
            points=rng.normal(size=(9, 3)) * 0.2 + k, gripper_pos=rng.normal(size=(2, 3))
        )
        for k in range(3)
    ]
    reused = rd._MatplotlibCanvas(160, 120)
    frames = [reused.draw(o) for o in obs]
    reused.close()
    for o, frame in zip(obs, frames, strict=True):
        fresh = rd._MatplotlibCanvas(160, 120)
        expected = fresh.draw(o)
        fresh.close()
        assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame, expected)
    assert not np.array_equal(frames[0], frames[1])


@pytest.mark.slow  # MJX compilation (about 25 s); the capsule rope is an optional extra
def test_mjx_capsule_rope_matches_c_mujoco():
    mjx = pytest.importorskip("mujoco.mjx")
    from dirigid_jax.sim import mjx_rope

    m = mjx_rope.capsule_rope_model(5)
    d = mujoco.MjData(m)
    d.qvel[:] = np.random.default_rng(0).normal(0, 0.5, m.nv)
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)
    step = jax.jit(mjx.step)
    with jax.numpy_rank_promotion("allow"):  # MJX's own code relies on implicit promotion
        for _ in range(10):
            mujoco.mj_step(m, d)
            dx = step(mx, dx)
    # Same dynamics, float64 both; differences come from MJX's own solver iterations.
    np.testing.assert_allclose(np.asarray(dx.qpos), d.qpos, atol=1e-4)
    nodes = mjx_rope.node_positions(m, d)
    assert nodes.shape == (6, 3)


def test_fitted_rollout_keeps_whole_knots_or_one_short_knot():
    from dirigid_jax.sim.predictive import fitted_rollout

    assert fitted_rollout(4, 5, 40) == (4, 5)  # room for more: the configured rollout
    assert fitted_rollout(4, 5, 20) == (4, 5)
    assert fitted_rollout(4, 5, 14) == (2, 5)
    assert fitted_rollout(4, 5, 3) == (1, 3)
    assert fitted_rollout(4, 5, 0) == (1, 1)  # at least one control step
    assert fitted_rollout(4, 5, -7) == (1, 1)


@pytest.mark.parametrize("fit", [False, True], ids=["default", "fit_budget"])
def test_sim_sampling_restores_the_scene_and_fits_its_rollouts_to_the_budget(fit):
    """A call leaves the scene bit-exactly where it was; with ``fit_budget`` the rollouts are
    the longest of whole knots (or one short knot) of which two, each with its cost, fit in the
    budget by the timed control step; without it they stay as configured."""
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.sim.predictive import (
        SimSamplingController,
        SimSamplingSettings,
        fitted_rollout,
    )

    s = _fresh("rope-matching-zig-path")
    task = paper_task(s)
    budget = 12.0
    c = SimSamplingController(s, task, SimSamplingSettings(budget_ms=budget, fit_budget=fit))
    before = s.save_state()
    obs0 = s.observe()
    for call in range(3):
        cmd, info = c(None, obs=obs0)
        if call == 0:
            info0 = info
            # The first candidate (the zero nominal plan) was rolled out from the call's state:
            # the same cost as rolling it out here (also after the fit's timed steps).
            obs = None
            for _ in range(c.rollout_steps):
                obs = s.step(np.zeros((2, 6)))
            assert info["objective_start"] == c._cost(obs)
            s.load_state(before)
        after = s.save_state()
        assert set(after) == set(before)
        for k in before:
            a, b = after[k], before[k]
            for x, y in zip(*((v if isinstance(v, tuple) else (v,)) for v in (a, b)), strict=True):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=k)
        assert cmd.shape == (2, 6) and np.all(np.linalg.norm(cmd, axis=1) <= c.radius + 1e-12)
        assert (
            info["iterations"] >= 2 and info["model_evals"] == info["iterations"] * c.rollout_steps
        )
    if fit:
        assert c.step_ms > 0 and c.cost_ms >= 0
        steps = int((budget / 2 - c.cost_ms) / c.step_ms)
        assert (c.knots, c.substeps) == fitted_rollout(4, 5, steps)
        assert c.rollout_steps <= max(steps, 1)
    else:
        assert (c.knots, c.substeps, c.step_ms) == (4, 5, None)
    # reset: the nominal plan and the noise stream start again (the first candidate's cost, a
    # rollout of the zero plan from the same state, is the first call's again).
    first = info0["objective_start"]
    c.reset()
    assert c(None, obs=obs0)[1]["objective_start"] == first
    with pytest.raises(ValueError, match="fit_budget"):
        SimSamplingSettings(fit_budget="yes")


def test_sim_sampling_restores_the_scene_when_a_rollout_fails(monkeypatch):
    from dirigid_jax.experiments.paper_tasks import paper_task
    from dirigid_jax.sim.predictive import SimSamplingController, SimSamplingSettings

    s = _fresh("rope-matching-zig-path")
    c = SimSamplingController(s, paper_task(s), SimSamplingSettings(budget_ms=1.0))
    before = s.save_state()
    real_step, calls = s.step, []

    def failing_step(twist):  # fails inside the second candidate's rollout
        calls.append(1)
        if len(calls) == 25:
            raise RuntimeError("simulator failed")
        return real_step(twist)

    monkeypatch.setattr(s, "step", failing_step)
    with pytest.raises(RuntimeError, match="simulator failed"):
        c(None, obs=s.observe())
    monkeypatch.undo()
    np.testing.assert_array_equal(s.save_state()["physics"], before["physics"])
