"""The paper's experiments in --quick form: structure and sanity, logs reload, the CLI, the report.

Full runs (the paper's durations and resolutions) are not timed tests; `dirigid experiment all
--out DIR` produces them and `dirigid report DIR` writes RESULTS.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from dirigid_jax.experiments import EXPERIMENTS, run_experiment
from dirigid_jax.experiments.report import write_report
from dirigid_jax.logs import load_log


@pytest.fixture(scope="module")
def quick_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    for name in EXPERIMENTS:
        run_experiment(name, str(out), quick=True, progress=False)
    return out


def _json(d, name):
    return json.loads((d / f"{name}.json").read_text())


def test_accuracy_structure(quick_dir):
    for kind in ("rope", "cloth"):
        r = _json(quick_dir, f"accuracy-{kind}")
        assert set(r["phases"]) == {"pull", "turn", "pull_back"}
        for phase in r["phases"].values():
            for m in ("new", "benchmark", "truth"):
                assert np.isfinite(phase[m]) and phase[m] >= 0
        log = load_log(quick_dir / f"accuracy-{kind}.npz")
        assert log.num_steps == len(r["series"]["new"]["v"])
        assert (quick_dir / f"accuracy-{kind}.png").stat().st_size > 0


def test_stretching_records_gamma_every_step(quick_dir):
    keys = {
        "stretch-rope": ("new", "benchmark"),
        "stretch-cloth": ("new", "new_s0.6", "new_s0.8", "benchmark"),
    }
    for name, controllers in keys.items():
        r = _json(quick_dir, name)
        for key in controllers:
            x = r[key]
            log = load_log(quick_dir / f"{name}-{key}.npz")
            assert len(x["series"]["v"]) == log.num_steps + 1 == len(log.gamma)
            assert np.all(np.isfinite(log.gamma)) and x["gamma_max"] >= 1.0
            assert set(x) >= {
                "gamma_s",
                "gamma_max",
                "gamma_final",
                "steps_above_gamma_s",
                "tear_step",
            }
            assert np.all(log.status >= 0)  # a status for every call


def test_zig_path_error_decreases_under_the_new_controller(quick_dir):
    r = _json(quick_dir, "task-rope-zig")
    assert r["new"]["final_error"] < r["new"]["initial_error"]
    for name in ("task-rope-zig", "task-cloth-two-cylinders"):
        r = _json(quick_dir, name)
        for kind in ("new", "benchmark"):
            assert isinstance(r[kind]["done"], bool) and np.isfinite(r[kind]["final_error"])
            assert set(r[kind]["files"]) >= {"start", "end"}
            load_log(quick_dir / f"{name}-{kind}.npz")


def test_timing_and_report(quick_dir):
    r = _json(quick_dir, "timing")
    assert len(r["scenes"]) == 4
    for row in r["scenes"].values():
        assert row["model_ms_per_eval"] > 0 and row["sim_ms_per_prediction"] > 0
        assert row["new"]["model_evals_per_call"] >= 1
    path = write_report(quick_dir)
    text = path.read_text()
    assert "## Claims" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "| **" in line]
    assert len(rows) == 7
    verdicts = ("**holds**", "**partly holds**", "**does not hold here**")
    assert all(any(v in row for v in verdicts) for row in rows)  # one verdict per claim
    assert all(v in text for v in ("accuracy-rope.png", "stretch-cloth.png"))


def test_cli_help_and_bad_input(tmp_path):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    run = lambda *a: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "dirigid_jax.cli", *a],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    out = run("--help")
    assert out.returncode == 0 and "experiment" in out.stdout and "report" in out.stdout
    out = run("experiment", "--help")
    assert out.returncode == 0 and "--quick" in out.stdout and "accuracy-rope" in out.stdout
    out = run("experiment", "flying-carpet", "--out", str(tmp_path))
    assert out.returncode == 2 and "NAME: expected one of" in out.stderr
    blocked = tmp_path / "file"
    blocked.write_text("")
    out = run("experiment", "accuracy-rope", "--quick", "--out", str(blocked / "sub"))
    assert out.returncode == 2 and "--out: cannot write" in out.stderr
    out = run("report", str(tmp_path / "empty"))
    assert out.returncode == 2 and "dir:" in out.stderr
    out = run("list")
    assert out.returncode == 0 and "timing" in out.stdout
