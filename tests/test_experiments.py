"""The paper's experiments in --quick form: structure and sanity, logs reload, the CLI, the report.

Full runs (the paper's durations and resolutions) are not timed tests; `dirigid experiment all
--out DIR` produces them and `dirigid report DIR` writes RESULTS.md.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dirigid_jax import cli
from dirigid_jax.experiments import EXPERIMENTS, run_experiment
from dirigid_jax.experiments.report import write_report
from dirigid_jax.logs import load_log

# The default run: a smoke subset (about 80 s on 2 cores): model accuracy, stretching and a task
# with all four controllers (fitting on MuJoCo logs is in test_fitting). The slow selection
# (-m slow) runs every experiment in --quick form and checks the whole report.
SMOKE = ("accuracy-rope", "stretch-rope", "task-rope-zig")


def _run(out, names):
    for name in names:
        run_experiment(name, str(out), quick=True, progress=False)
    return out


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("smoke"), SMOKE)


@pytest.fixture(scope="module")
def quick_dir(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("quick"), EXPERIMENTS)


def _json(d, name):
    return json.loads((d / f"{name}.json").read_text())


def check_accuracy(d, kinds):
    for kind in kinds:
        r = _json(d, f"accuracy-{kind}")
        assert set(r["phases"]) == {"pull", "turn", "pull_back"}
        for phase in r["phases"].values():
            for m in ("new", "benchmark", "truth"):
                assert np.isfinite(phase[m]) and phase[m] >= 0
        log = load_log(d / f"accuracy-{kind}.npz")
        assert log.num_steps == len(r["series"]["new"]["v"])
        assert (d / f"accuracy-{kind}.png").stat().st_size > 0


STRETCH_KEYS = {
    "stretch-rope": ("new", "benchmark"),
    "stretch-cloth": ("new", "new_s0.6", "new_s0.8", "benchmark"),
}


def check_stretching(d, names):
    for name in names:
        r = _json(d, name)
        for key in STRETCH_KEYS[name]:
            x = r[key]
            log = load_log(d / f"{name}-{key}.npz")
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


def check_tasks(d, names):
    for name in names:
        r = _json(d, name)
        for kind in ("new", "benchmark", "horizon", "sampling-sim", "sampling-sim-long"):
            assert isinstance(r[kind]["done"], bool) and np.isfinite(r[kind]["final_error"])
            assert set(r[kind]["files"]) >= {"start", "end"}
            # File names beside the JSON (not absolute paths: the record survives a move).
            for f in r[kind]["files"].values():
                assert f == Path(f).name and (d / f).is_file(), f
            log = load_log(d / f"{name}-{kind}.npz")
            # The speed bound dq_max / dt = 0.2 on every command: on the per-gripper 6-vector,
            # except for the benchmark, whose clamp is the authors' weighted SE(3) norm (rotation
            # weighted 1/20 in their x20 world): its translation obeys the bound.
            v = log.twist_cmd[..., :3] if kind == "benchmark" else log.twist_cmd
            assert np.linalg.norm(v, axis=-1).max() <= 0.2 + 1e-9
            assert np.all(log.status >= 0)
            # The final error is at least its bound (tests/test_tasks.py tests the bound).
            x = r[kind]
            assert 0 <= x["final_error_bound"] <= x["final_error"] + 1e-6 and x["final_extent"] > 0
        f = r["error_floor"]
        assert f["max_extent"] >= f["start_extent"] > 0
        assert 0 <= f["at_max_extent"] <= f["at_start_extent"] <= r["new"]["initial_error"]
        for kind in ("sampling-sim", "sampling-sim-long"):
            assert r[kind]["rollouts_per_call"] >= 2
            assert r[kind]["budget_ms"] == pytest.approx(
                r["horizon"]["controller"]["ms_per_call_median"]
            )
        # Equal compute: rollouts shortened to fit two in the budget by the timed step (at least
        # one step); the long variant keeps its 20-step rollouts.
        fit = r["sampling-sim"]
        assert fit["step_ms"] > 0 and 1 <= fit["rollout_steps"] <= 20
        assert fit["rollout_steps"] <= max(
            int((fit["budget_ms"] / 2 - fit["cost_ms"]) / fit["step_ms"]), 1
        )
        assert r["sampling-sim-long"]["rollout_steps"] == 20
        assert r["sampling-sim-long"]["step_ms"] is None
        assert r["horizon"]["settings"]["horizon"] >= 1
        assert 0.0 <= r["horizon"]["unimproved_fraction"] <= 1.0


def check_fitting(d, names):
    for name in names:
        r = _json(d, name)
        for kind in ("new", "benchmark"):
            x = r[kind]
            assert x["train_rms_after"] <= x["train_rms_before"] + 1e-12
            assert set(x["heldout"]) == {"wave-b", "pull-turn-back"}
            assert all(v > 0 for v in x["params"].values())
            p = json.loads((d / f"{name}-params-{kind}.json").read_text())
            assert p["params"] == x["params"]


def claim_rows(d, complete=True):
    text = write_report(d).read_text()
    assert "## Claims" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "| **" in line]
    if complete:
        assert len(rows) == 11  # the paper's 7 and the horizon's 4 (beyond the paper)
    else:  # experiments not run: one "not run" row per claim group
        assert len(rows) >= 7
    return text, rows


VERDICTS = ("**holds**", "**partly holds**", "**does not hold here**")


def test_smoke_experiments_write_logs_plots_and_a_report(smoke_dir):
    check_accuracy(smoke_dir, ("rope",))
    check_stretching(smoke_dir, ("stretch-rope",))
    check_tasks(smoke_dir, ("task-rope-zig",))
    r = _json(smoke_dir, "task-rope-zig")
    # In 0.6 s the benchmark and the horizon controller cut the zig error; the new controller
    # does not (it rises; RESULTS.md reports the same on the full run), so it is not asserted.
    for kind in ("benchmark", "horizon"):
        assert r[kind]["final_error"] < 0.8 * r[kind]["initial_error"]
    text, rows = claim_rows(smoke_dir, complete=False)
    # Claims whose experiment was not run say so; the others get a verdict.
    assert all(any(v in row for v in (*VERDICTS, "**not run**")) for row in rows)
    assert sum(any(v in row for v in VERDICTS) for row in rows) >= 4
    assert "accuracy-rope.png" in text and "task-rope-zig.png" in text


@pytest.mark.slow
def test_every_experiment_quick_and_the_full_report(quick_dir):
    check_accuracy(quick_dir, ("rope", "cloth"))
    check_stretching(quick_dir, tuple(STRETCH_KEYS))
    check_tasks(quick_dir, ("task-rope-zig", "task-cloth-two-cylinders"))
    check_fitting(quick_dir, ("fit-rope", "fit-cloth"))
    r = _json(quick_dir, "online-fitting")
    assert len(r["scenes"]) == 4
    for row in r["scenes"].values():
        assert row["fixed"]["refits"] == 0 and row["online"]["refits"] >= 1
        assert row["fixed"]["params_end"] == {"k_g": 4.0, "k_D": 10.0, "k_r": 20.0}
        assert np.isfinite(row["online"]["final_error"])
    r = _json(quick_dir, "timing")
    assert len(r["scenes"]) == 4
    for row in r["scenes"].values():
        assert row["model_ms_per_eval"] > 0 and row["sim_ms_per_prediction"] > 0
        assert row["new"]["model_evals_per_call"] >= 1
        assert row["horizon"]["ms_per_call_median"] > 0
    text, rows = claim_rows(quick_dir)
    assert all(any(v in row for v in VERDICTS) for row in rows)  # one verdict per claim
    assert all(v in text for v in ("accuracy-rope.png", "stretch-cloth.png", "fit-rope.png"))
    assert "online fitting" in text


def test_cli_help_and_bad_input(tmp_path, capsys, monkeypatch):
    # Two runs of the installed entry point as a user types it; the other cases call the same
    # main() in this process (each fresh interpreter spends seconds importing JAX). main() sets
    # MUJOCO_GL if unset: monkeypatch puts this process's environment back afterwards.
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    env = dict(os.environ)
    out = subprocess.run(
        [sys.executable, "-m", "dirigid_jax.cli", "--help"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 0 and "experiment" in out.stdout and "report" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "dirigid_jax.cli", "experiment", "flying-carpet", "--out", "x"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert out.returncode == 2 and "NAME: expected one of" in out.stderr

    def run(*argv):
        try:
            code = cli.main(list(argv))
        except SystemExit as stop:  # argparse's --help and usage errors
            code = stop.code
        captured = capsys.readouterr()
        return subprocess.CompletedProcess(argv, code, captured.out, captured.err)

    out = run("experiment", "--help")
    assert out.returncode == 0 and "--quick" in out.stdout and "accuracy-rope" in out.stdout
    blocked = tmp_path / "file"
    blocked.write_text("")
    out = run("experiment", "accuracy-rope", "--quick", "--out", str(blocked / "sub"))
    assert out.returncode == 2 and "--out: cannot write" in out.stderr
    out = run("report", str(tmp_path / "empty"))
    assert out.returncode == 2 and "dir:" in out.stderr
    out = run("list")
    assert out.returncode == 0 and "timing" in out.stdout


def test_report_knows_every_task_controller():
    from dirigid_jax.experiments.closed_loop import TASK_CONTROLLERS
    from dirigid_jax.experiments.report import TASK_KEYS

    assert TASK_KEYS == TASK_CONTROLLERS


def test_report_written_elsewhere_links_its_images(tmp_path):
    """A report written outside the results folder (into a folder it creates) links the images
    there by relative paths with ``..``."""
    import re

    results = Path(__file__).resolve().parent.parent / "benchmarks" / "results" / "paper"
    target = write_report(results, tmp_path / "sub" / "R.md")
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", target.read_text())
    assert len(links) > 10 and all(link.startswith("..") for link in links)
    assert all((target.parent / link).is_file() for link in links)
