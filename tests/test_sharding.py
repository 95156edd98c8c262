"""Sharded scoring and fitting equal the unsharded results on four host CPU devices.

JAX fixes its device count at start-up, so the check runs in a fresh interpreter with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 4, jax.devices()
    import dirigid_jax as dj
    from dirigid_jax import fitting as fit_
    from dirigid_jax.scoring import make_problem, score, score_sharded
    from tests.test_scoring import _rope_problem, _candidates
    from tests.test_fitting import _model_data

    rng = np.random.default_rng(11)
    ctrl, state, desired, weights = _rope_problem(rng)
    problem = make_problem(ctrl.spec, state, desired, weights)
    cands = _candidates(rng, 2, 103, 0.05)  # not a multiple of 4: padded
    a, b = score(problem, cands), score_sharded(problem, cands, chunk=16)
    np.testing.assert_allclose(a.objective, b.objective, rtol=1e-13)
    np.testing.assert_array_equal(a.max_violation, b.max_violation)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    assert int(a.best) == int(b.best)
    b2 = score_sharded(problem, cands, chunk=16)  # the compiled program is reused
    np.testing.assert_array_equal(b.objective, b2.objective)

    data = _model_data(dj.DirectionalRigidity(6.0, 5.0, 12.0), n=30)  # 30: padded to 32
    sharded = fit_.shard(data)
    assert len(sharded.points.sharding.device_set) == 4
    p = dj.DirectionalRigidity(3.0, 8.0, 15.0)
    loss = jax.jit(fit_.velocity_loss)  # eagerly, every operation would compile for 4 devices
    np.testing.assert_allclose(loss(p, sharded), loss(p, data), rtol=1e-12)
    s = fit_.FitSettings(steps=20)
    r1, r2 = fit_.fit(dj.DirectionalRigidity(), data, s), fit_.fit(dj.DirectionalRigidity(), sharded, s)
    for k, v in fit_.params_dict(r1.params).items():
        np.testing.assert_allclose(fit_.params_dict(r2.params)[k], v, rtol=1e-8)
    print("ok")
    """
)


def test_sharded_scoring_and_fitting_equal_unsharded_on_four_host_devices():
    # Four host devices, on top of the suite's own XLA flags (conftest: the optimisation level).
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        cwd=root,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    assert out.stdout.strip().endswith("ok")
