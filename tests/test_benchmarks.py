"""The benchmark scripts keep working: each prints its help, and (slow) runs its ``--quick`` form to
a JSON file. Nothing else exercises them, and one of them once broke for several commits
unnoticed when a helper it used changed."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = sorted(p.name for p in (ROOT / "benchmarks").glob("*.py") if not p.name.startswith("_"))


def _run(script: str, *args: str, timeout: float) -> subprocess.CompletedProcess:
    # The child inherits this session's environment (the settled-state cache, XLA_FLAGS).
    return subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / script), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_help(script):
    done = _run(script, "--help", timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith("usage: ") and "--out" in done.stdout


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_benchmark_runs_quick_and_writes_its_json(script, tmp_path):
    out = tmp_path / "result.json"
    done = _run(script, "--quick", "--out", str(out), timeout=3600)
    assert done.returncode == 0, done.stderr[-4000:]
    data = json.loads(out.read_text())
    assert isinstance(data, dict) and "machine" in data, sorted(data)
