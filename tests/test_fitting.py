"""Fitting: known parameters recovered from the model's own trajectories, gradients against
finite differences, log transitions, online refits, the CLI on real MuJoCo logs."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

import dirigid_jax as dj
from dirigid_jax import fitting as fit_
from dirigid_jax import obstacles as ob

P = 16
REST_POS = dj.rope_rest_positions(P, 0.02)
REST = dj.euclidean_rest_distances(REST_POS)
GRASP = dj.grasp_from_indices(P, [[0], [P - 1]])
OBJ = dj.DeformableObject.create(REST, GRASP)


def _model_data(params, n=48, seed=0, obstacles=True):
    """Transitions whose velocities are the model's own predictions (slack, bent, rotating)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, P)
    pts, pos, rot, tw = [], [], [], []
    for k in range(n):
        slack = rng.uniform(0.0, 0.3)
        p = REST_POS.copy()
        p[:, 0] *= 1 - slack
        p[:, 1] += slack * 0.3 * np.sin(np.pi * s) * rng.choice([-1, 1])
        p += 0.003 * rng.standard_normal(p.shape)
        pts.append(p)
        pos.append(p[[0, -1]])
        rot.append(Rotation.random(2, random_state=seed * 1000 + k).as_matrix())
        tw.append(
            np.concatenate(
                [0.1 * rng.standard_normal((2, 3)), 0.5 * rng.standard_normal((2, 3))], 1
            )
        )
    pts, pos, rot, tw = map(np.asarray, (pts, pos, rot, tw))
    obs = (ob.Plane([0, 0, pts[..., 2].min() - 0.002], [0, 0, 1]),) if obstacles else ()

    def one(p, x, r, t):
        state = dj.ObjectState(points=p, gripper_pos=x, gripper_rot=r)
        return dj.predict_velocities(params, OBJ, state, t, obs, 0.01)

    vel = jax.jit(jax.vmap(one))(pts, pos, rot, tw)
    free = ~np.asarray(GRASP).any(axis=0)
    return fit_.Transitions(
        obj=OBJ,
        points=jnp.asarray(pts),
        gripper_pos=jnp.asarray(pos),
        gripper_rot=jnp.asarray(rot),
        twist=jnp.asarray(tw),
        velocity=vel,
        weights=jnp.asarray(np.broadcast_to(free, (n, P)).astype(float)),
        obstacles=obs,
        dt=0.01,
    )


@pytest.mark.parametrize("optimizer", ["lbfgs", "adam"])
def test_new_model_parameters_recovered_to_one_percent(optimizer):
    true = dj.DirectionalRigidity(6.0, 5.0, 12.0)
    data = _model_data(true)
    steps = 60 if optimizer == "lbfgs" else 600
    res = fit_.fit(
        dj.DirectionalRigidity(), data, fit_.FitSettings(steps=steps, optimizer=optimizer)
    )
    got = fit_.params_dict(res.params)
    for k, v in fit_.params_dict(true).items():
        assert abs(got[k] - v) <= 0.01 * v, (k, got[k], v)
    assert res.train_rms_after < 1e-3 * res.train_rms_before
    assert res.loss_curve.shape == (steps + 1,)  # the start, then after every step
    assert np.all(np.isfinite(res.loss_curve))


def test_benchmark_parameters_recovered_to_one_percent():
    true = dj.DiminishingRigidity(7.0, 16.0)
    data = _model_data(true, seed=1)
    res = fit_.fit(dj.DiminishingRigidity(10.0, 10.0), data, fit_.FitSettings(steps=60))
    got = fit_.params_dict(res.params)
    for k, v in fit_.params_dict(true).items():
        assert abs(got[k] - v) <= 0.01 * v, (k, got[k], v)


def test_loss_gradient_equals_finite_differences():
    data = _model_data(dj.DirectionalRigidity(6.0, 5.0, 12.0), n=8, seed=2)
    for kind, init in (("new", dj.DirectionalRigidity()), ("benchmark", dj.DiminishingRigidity())):
        z = fit_.to_log_params(init)
        check_grads(
            jax.jit(lambda zz, k=kind: fit_.velocity_loss(fit_.from_log_params(k, zz), data)),
            (z,),
            order=1,
            modes=["rev"],
            atol=1e-6,
            rtol=1e-5,
        )


def test_loss_equals_a_plain_numpy_evaluation():
    params = dj.DirectionalRigidity(3.0, 8.0, 15.0)
    data = _model_data(dj.DirectionalRigidity(6.0, 5.0, 12.0), n=6, seed=3)
    err = 0.0
    for k in range(6):
        state = dj.ObjectState.create(data.points[k], data.gripper_pos[k], data.gripper_rot[k])
        pred = np.asarray(dj.predict(params, OBJ, state, data.twist[k], data.obstacles, 0.01))
        err += np.sum(
            np.asarray(data.weights[k]) * np.sum((pred - np.asarray(data.velocity[k])) ** 2, -1)
        )
    expected = err / float(np.sum(data.weights))
    loss = jax.jit(fit_.velocity_loss)  # one program (eagerly, ~100 operations compile one by one)
    np.testing.assert_allclose(loss(params, data), expected, rtol=1e-12)


def test_online_fitter_moves_toward_the_truth():
    true = dj.DirectionalRigidity(6.0, 5.0, 12.0)
    data = _model_data(true, n=30, seed=4, obstacles=False)
    fitter = fit_.OnlineFitter(
        dj.DirectionalRigidity(), OBJ, (), 0.01, window=20, every=10, steps=20, learning_rate=0.1
    )
    loss = jax.jit(fit_.velocity_loss)
    before = float(loss(dj.DirectionalRigidity(), data))
    updates = []
    for k in range(30):
        state = dj.ObjectState(
            points=data.points[k], gripper_pos=data.gripper_pos[k], gripper_rot=data.gripper_rot[k]
        )
        new = fitter.add(state, data.twist[k], data.velocity[k])
        if new is not None:
            updates.append(fit_.params_dict(new))
    assert len(updates) == 3 and fitter.updates == 3
    after = float(loss(fitter.params, data))
    assert after < 0.5 * before


def test_transitions_from_a_log_and_bad_input(tmp_path):
    from dirigid_jax.logs import Log, load_log, save_log

    rng = np.random.default_rng(5)
    t = 7
    pts = REST_POS[None] + 0.01 * rng.standard_normal((t + 1, P, 3))
    arrays = {
        "points": pts,
        "gripper_pos": pts[:, [0, -1]],
        "gripper_rot": np.tile(np.eye(3), (t + 1, 2, 1, 1)),
        "twist": 0.01 * rng.standard_normal((t, 2, 6)),
        "twist_cmd": np.zeros((t, 2, 6)),
        "gamma": np.ones(t + 1),
        "task_error": np.full(t + 1, np.nan),
        "rest_distances": np.asarray(REST),
        "grasp": np.asarray(GRASP),
        "dt": np.asarray(0.01),
        "gamma_s": np.asarray(1.1),
        "s_s": np.asarray(0.4),
        "dq_max": np.asarray(0.002),
    }
    path = save_log(
        tmp_path / "a.npz", Log(arrays, ob.to_description((ob.Plane([0, 0, -1], [0, 0, 1]),)))
    )
    log = load_log(path)
    tr = fit_.transitions(log)
    np.testing.assert_allclose(tr.velocity, log.velocities())
    assert np.all(np.asarray(tr.weights)[:, [0, -1]] == 0) and np.all(
        np.asarray(tr.weights)[:, 1:-1] == 1
    )
    assert len(tr.obstacles) == 1
    assert fit_.merge([tr, fit_.transitions(log, steps=slice(0, 3))])[0].num == t + 3
    with pytest.raises(ValueError, match="weights"):
        fit_.transitions(log, weights=np.ones(3))
    with pytest.raises(ValueError, match="steps"):
        fit_.transitions(log, steps=slice(5, 5))
    with pytest.raises(ValueError, match="optimizer"):
        fit_.FitSettings(optimizer="sgd")
    with pytest.raises(ValueError, match="steps"):
        fit_.FitSettings(steps=0)
    with pytest.raises(ValueError, match="params"):
        fit_.fit(object(), tr)
    with pytest.raises(ValueError, match="data"):
        fit_.fit(dj.DirectionalRigidity(), [])


def test_fit_command_on_mujoco_logs(tmp_path, capsys):
    """Two short scripted MuJoCo rope runs: fit on one, judge on the other, load the result."""
    from dirigid_jax.cli import main
    from dirigid_jax.experiments.common import load_params
    from dirigid_jax.experiments.fitting import profile
    from dirigid_jax.logs import save_log
    from dirigid_jax.loop import run_scripted
    from dirigid_jax.sim import make_scene

    scene = make_scene("rope-accuracy")
    paths = []
    for name in ("sweep", "wave-a"):
        tw = profile(name, "rope", 1, scene.dt, quick=True)[:60]
        paths.append(
            str(save_log(tmp_path / f"{name}.npz", run_scripted(scene, tw, progress=False)))
        )
    out = tmp_path / "fit" / "params.json"
    rc = main(
        [
            "fit",
            paths[0],
            "--holdout",
            paths[1],
            "--model",
            "new",
            "--out",
            str(out),
            "--steps",
            "15",
            "--no-progress",
        ]
    )
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["train_rms_after"] <= r["train_rms_before"]
    assert set(r["heldout"]) == {"wave-a.npz"}
    assert out.with_suffix(".png").exists()
    p = load_params(str(out), "new")
    assert isinstance(p, dj.DirectionalRigidity)
    assert float(p.k_g) == pytest.approx(r["params"]["k_g"])
    capsys.readouterr()
    # A wrong --out is refused before the fit (default 100 steps), not after it.
    assert main(["fit", paths[0], "--model", "new", "--out", str(tmp_path / "x.txt")]) == 2
    err = capsys.readouterr().err
    assert "--out: expected a .json file name" in err and "fit new" not in err  # no progress bar
    assert not (tmp_path / "x.txt").exists() and not (tmp_path / "x.png").exists()
    assert main(["fit", paths[0], "--holdout", paths[0], "--model", "new", "--out", str(out)]) == 2
    missing = str(tmp_path / "missing.npz")
    assert main(["fit", missing, "--model", "new", "--out", str(out)]) == 2
    assert "LOGS: no log file" in capsys.readouterr().err
