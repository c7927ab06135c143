"""The package imports only downward (the layers contract in pyproject.toml, checked by
import-linter; docs/design.md "Layers")."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _lint(cwd: Path, config: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
                           "sys.exit(lint_imports_command())", "--config", str(config), "--no-cache"],
                          cwd=cwd, capture_output=True, text=True, timeout=300)


def test_the_layers_contract_holds():
    pytest.importorskip("importlinter")
    r = _lint(REPO, REPO / "pyproject.toml")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 kept, 0 broken" in r.stdout


def test_the_contract_would_catch_an_upward_import(tmp_path):
    """The same contract on a copy of the package with one upward import (io → sfm) fails."""
    pytest.importorskip("importlinter")
    import shutil

    pkg = tmp_path / "fmrt_sfm"
    shutil.copytree(REPO / "fmrt_sfm", pkg, ignore=shutil.ignore_patterns("weights", "demo", "__pycache__"))
    (pkg / "io" / "bad.py").write_text("from ..sfm import reconstruct  # an upward import\n")
    cfg = tmp_path / "pyproject.toml"
    text = (REPO / "pyproject.toml").read_text()
    cfg.write_text(text[text.index("[tool.importlinter]"):])
    r = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, '.'); "
                        "from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())",
                        "--config", str(cfg), "--no-cache"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "fmrt_sfm.io.bad -> fmrt_sfm.sfm" in r.stdout, r.stdout + r.stderr
