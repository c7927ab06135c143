"""README.md's code blocks run (issue #18): every ```python / ```bash block is executed in a
temporary folder holding a.jpg, b.jpg, images/ and my_photos/ (real frames from tests/data) and
my_queries/ (two of those frames as query photos), unless an HTML comment right above it says
``readme-test: skip (why)``. A README that no longer works fails CI."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LUND = REPO / "tests" / "data" / "lund_320"
BLOCK = re.compile(r"(?:<!--\s*readme-test:\s*(?P<mark>[^>]*?)\s*-->\s*\n)?```(?P<lang>python|bash)\n(?P<code>.*?)```",
                   re.S)


def blocks():
    text = (REPO / "README.md").read_text()
    out = []
    for m in BLOCK.finditer(text):
        line = text[:m.start()].count("\n") + 1
        out.append(pytest.param(m.group("lang"), m.group("code"), (m.group("mark") or "").strip(), id=f"README:{line}"))
    return out


def test_every_block_is_marked_or_runs():
    """A block either runs or says why not: an unmarked block is run, so none can be forgotten."""
    marks = [p.values[2] for p in blocks()]
    assert marks and all(m == "" or m.startswith(("skip (", "run")) for m in marks), marks


def test_readme_is_a_short_reference():
    """The README stays a reference a newcomer reads (≤ 250 lines), and how to run one's own photos
    is on its first screen (the first 40 lines)."""
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move detail to docs/"
    assert any("fmrt-sfm reconstruct --images" in ln for ln in lines[:40])


@pytest.mark.slow
@pytest.mark.parametrize("lang,code,mark", blocks())
def test_readme_block(lang, code, mark, tmp_path):
    if mark.startswith("skip"):
        pytest.skip(f"README marks it: {mark}")
    shutil.copy(LUND / "01.jpg", tmp_path / "a.jpg")
    shutil.copy(LUND / "02.jpg", tmp_path / "b.jpg")
    shutil.copytree(LUND, tmp_path / "images")
    shutil.copytree(LUND, tmp_path / "my_photos")  # the README's "your own photos"
    (tmp_path / "my_queries").mkdir()
    for name in ("02.jpg", "05.jpg"):
        shutil.copy(LUND / name, tmp_path / "my_queries" / f"q{name}")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}"}
    cmd = [sys.executable, "-c", code] if lang == "python" else ["bash", "-euo", "pipefail", "-c", code]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, f"README block failed:\n{code}\n--- stderr ---\n{r.stderr[-3000:]}"
