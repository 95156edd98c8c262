"""MuJoCo ground truth: the real simulator, the six scenes, grippers, arms, obstacles, rendering."""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

import dirigid_jax as dj
from dirigid_jax.sim import SCENE_NAMES, make_scene
from dirigid_jax.sim import render as rd

# A held vertex is a hard pin on its gripper body: only rounding separates them.
HELD_TOL = 1e-3  # m (the acceptance bound; measured: ~1e-16)
# Flex vertices collide as spheres of their radius; MuJoCo's soft contacts let them sink a few
# millimetres into a geom under load (solref 5 ms). Penetration of a vertex *centre* beyond the
# surface is bounded by this.
PENETRATION_TOL = 0.003  # m
# Points of a scene driven at 0.1 m/s should never move faster than this (no explosion).
MAX_POINT_SPEED = 3.0  # m/s


def _gentle_twist(k: int, num_grippers: int) -> np.ndarray:
    t = np.zeros((num_grippers, 6))
    t[:, 1] = 0.1 * np.cos(0.02 * k)
    t[:, 2] = 0.05 * np.sin(0.03 * k)
    t[:, 5] = 0.3 * np.sin(0.01 * k)
    return t


def _run(scene, steps: int):
    prev = scene.observe().points
    worst_speed = worst_held = 0.0
    for k in range(steps):
        obs = scene.step(_gentle_twist(k, scene.num_grippers))
        assert np.all(np.isfinite(obs.points)), f"NaN at step {k}"
        worst_speed = max(worst_speed, float(np.abs(obs.points - prev).max() / scene.dt))
        worst_held = max(worst_held, scene.held_point_error(obs))
        prev = obs.points
    warnings = [int(w.number) for w in scene.data.warning]
    return worst_speed, worst_held, warnings


@pytest.mark.parametrize("arms", [False, True])
@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_runs_200_steps(name, arms):
    scene = make_scene(name, arms=arms)
    assert scene.grasp.shape == (scene.num_grippers, scene.num_points)
    assert scene.rest_distances.shape == (scene.num_points, scene.num_points)
    assert scene.dt == pytest.approx(0.01)
    speed, held, warnings = _run(scene, 200)
    assert sum(warnings) == 0, f"MuJoCo warnings: {warnings}"
    assert speed < MAX_POINT_SPEED
    assert held < HELD_TOL
    obs = scene.observe()
    assert obs.points.shape == (scene.num_points, 3)
    assert obs.gripper_pos.shape == (scene.num_grippers, 3)
    assert obs.gripper_rot.shape == (scene.num_grippers, 3, 3)
    state = scene.object_state(obs)
    assert isinstance(state, dj.ObjectState)


def test_rope_dragged_along_table_follows():
    scene = make_scene("rope-accuracy")
    start = scene.observe().points
    twist = np.array([[-0.05, 0.0, 0.0, 0.0, 0.0, 0.0]])  # away from the rope, along it
    for _ in range(100):
        obs = scene.step(twist)
    moved = obs.points - start
    # Every node moved with the gripper (0.05 m), the far end within 1 cm of it.
    assert np.all(moved[:, 0] < -0.04)
    assert np.all(np.abs(moved[:, 0] + 0.05) < 0.01)
    assert np.all(obs.points[:, 2] > 0.0)  # still on (not through) the table


def test_cloth_draped_over_pole_does_not_pass_through():
    scene = make_scene("cloth-passing-single-pole")
    pole = scene.obstacles[0]
    sdf = jax.jit(jax.vmap(pole.sdf))
    twist = np.zeros((2, 6))
    twist[:, 1] = 0.2
    deepest = np.inf
    touched = False
    for _ in range(300):
        obs = scene.step(twist)
        sd = np.asarray(sdf(obs.points))
        deepest = min(deepest, float(sd.min()))
        touched |= bool(np.any(sd < 0.01))
    assert touched, "the cloth never reached the pole"
    assert deepest > -PENETRATION_TOL


def test_stretching_the_rope_raises_stretch_ratio():
    scene = make_scene("rope-wrapping-cylinder")
    g0 = float(dj.stretch_ratio(scene.observe().points, scene.rest_distances))
    twist = np.zeros((2, 6))
    twist[0, 0], twist[1, 0] = -0.2, 0.2
    for _ in range(30):
        obs = scene.step(twist)
    g1 = float(dj.stretch_ratio(obs.points, scene.rest_distances))
    assert g1 > 1.0 and g1 > g0 + 0.01


def test_arms_track_commanded_twist():
    scene = make_scene("cloth-covering-two-cylinders", arms=True)
    obs = scene.observe()
    x, rot = obs.gripper_pos.copy(), obs.gripper_rot.copy()
    pos_err, rot_err = [], []
    for k in range(150):
        t = np.zeros((2, 6))
        t[:, 0] = 0.2 * np.sin(0.04 * k)
        t[:, 1] = 0.2 * np.cos(0.04 * k)
        t[:, 3] = 0.5 * np.cos(0.03 * k)
        for g in range(2):
            x[g] += t[g, :3] * scene.dt
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, rot[g].ravel())
            mujoco.mju_quatIntegrate(q, t[g, 3:], scene.dt)
            r = np.zeros(9)
            mujoco.mju_quat2Mat(r, q)
            rot[g] = r.reshape(3, 3)
        obs = scene.step(t)
        pos_err.append(np.linalg.norm(obs.gripper_pos - x, axis=1))
        for g in range(2):
            c = (np.trace(rot[g].T @ obs.gripper_rot[g]) - 1) / 2
            rot_err.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    assert np.sqrt(np.mean(np.square(pos_err))) <= 3e-3
    assert np.sqrt(np.mean(np.square(rot_err))) <= 1.0


def test_arm_twist_beyond_joint_limits_is_clipped():
    scene = make_scene("rope-accuracy", arms=True)
    m, d = scene.model, scene.data
    twist = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 8.0]])  # spin the wrist far past +-175 deg
    clipped = False
    for _ in range(150):
        scene.step(twist)
        clipped |= bool(scene.clipped[0])
    assert clipped
    for j in scene._arm_joints[0]:
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        q = d.qpos[m.jnt_qposadr[jid]]
        lo, hi = m.jnt_range[jid]
        assert lo - 0.01 <= q <= hi + 0.01  # within a servo's overshoot of the limit


def test_obstacle_sdf_is_zero_on_mujoco_geom_surfaces():
    rng = np.random.default_rng(0)
    for name in SCENE_NAMES:
        scene = make_scene(name)
        m, d = scene.model, scene.data
        for k, prim in enumerate(scene.obstacles):
            gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle{k}")
            center = d.geom_xpos[gid]
            hits = 0
            for _ in range(40):
                start = center + rng.uniform(-1.0, 1.0, 3)
                if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_PLANE:
                    start = center + np.array([*rng.uniform(-0.5, 0.5, 2), 0.5])
                direction = center + rng.uniform(-0.02, 0.02, 3) - start
                gidout = np.array([-1], dtype=np.int32)
                dist = mujoco.mj_ray(m, d, start, direction, None, 1, -1, gidout)
                if dist < 0 or gidout[0] != gid:
                    continue
                hit = start + dist * direction
                assert abs(float(prim.sdf(hit))) < 1e-9, (name, k)
                hits += 1
            assert hits > 5, (name, k)


def test_save_and_load_state_reproduce_a_step():
    scene = make_scene("rope-matching-zig-path")
    for k in range(5):
        scene.step(_gentle_twist(k, 2))
    saved = scene.save_state()
    a = [scene.step(_gentle_twist(k, 2)).points for k in range(5)]
    scene.load_state(saved)
    b = [scene.step(_gentle_twist(k, 2)).points for k in range(5)]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_bad_twists_raise():
    scene = make_scene("rope-wrapping-cylinder")
    with pytest.raises(ValueError, match="twist: expected shape"):
        scene.step(np.zeros((3, 6)))
    with pytest.raises(ValueError, match="finite"):
        scene.step(np.full((2, 6), np.nan))
    with pytest.raises(ValueError, match="exceeds"):
        scene.step(np.array([[50.0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="name"):
        make_scene("rope-on-the-moon")


def test_render_frames_and_mp4(tmp_path):
    scene = make_scene("rope-wrapping-cylinder")
    rec = rd.FrameRecorder(scene, width=160, height=120)
    for k in range(3):
        scene.step(_gentle_twist(k, 2))
        frame = rec.capture()
    rec.close()
    assert frame.shape[-1] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    rd.save_png(frame, tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
    out = rd.save_mp4(rec.frames, tmp_path / "run.mp4", fps=10)
    if out is not None:
        assert out.stat().st_size > 0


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
