"""The README example and the notebooks run; the tooling (ruff, mypy) passes."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


README_BLOCKS = _python_blocks(ROOT / "README.md")


@pytest.mark.parametrize("k", range(len(README_BLOCKS)), ids=lambda k: f"readme-block-{k}")
def test_every_readme_snippet_runs_on_its_own(k, tmp_path):
    code = README_BLOCKS[k]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=env,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    if k == 0:  # the usage example: it solves, with a nonzero command
        assert "SOLVED" in out.stdout and "(29, 3)" in out.stdout
        assert float(out.stdout.split()[-1]) > 0


def test_docs_build_in_strict_mode(tmp_path):
    pytest.importorskip("mkdocs")
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / "site" / "api" / "index.html").exists()


def test_no_reference_to_files_outside_the_repository():
    pattern = re.compile(r"DESIGN\.md|TASKS\.md|\.\./shared|DESIGN §")
    for path in [
        *ROOT.glob("dirigid_jax/**/*.py"),
        *ROOT.glob("docs/*.md"),
        ROOT / "README.md",
        *ROOT.glob("notebooks/*.ipynb"),
        *ROOT.glob("benchmarks/*.py"),
    ]:
        assert not pattern.search(path.read_text()), path


@pytest.mark.parametrize("path", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebook_executes(path):
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    ).execute()


@pytest.mark.skipif(
    shutil.which("ruff") is None and not (Path(sys.executable).parent / "ruff").exists(),
    reason="ruff not installed",
)
def test_ruff_lint_and_format():
    ruff = (
        str(Path(sys.executable).parent / "ruff")
        if (Path(sys.executable).parent / "ruff").exists()
        else "ruff"
    )
    assert subprocess.run([ruff, "check", "."], cwd=ROOT).returncode == 0
    assert subprocess.run([ruff, "format", "--check", "."], cwd=ROOT).returncode == 0


def test_mypy():
    pytest.importorskip("mypy")
    out = subprocess.run(
        [sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True, timeout=600
    )
    assert out.returncode == 0, out.stdout
