"""One home per helper (issue 39): one image listing, one file signature, one pose-file writer,
one place that turns rotations into quaternions, and no development-machine path in the library:
the shared data folder comes from --data or $FMRT_SHARED_DATA only."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from fmrt_sfm.cli import main

PKG = Path(__file__).resolve().parents[1] / "fmrt_sfm"


def _modules():
    for p in sorted(PKG.rglob("*.py")):
        yield p.relative_to(PKG.parent).as_posix(), ast.parse(p.read_text(), str(p))


def _defs(name: str):
    return [f"{m}:{n.lineno}" for m, tree in _modules() for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.name == name]


@pytest.mark.parametrize("name,home", [("list_images", "fmrt_sfm/pairs.py"),
                                       ("file_signature", "fmrt_sfm/io/stage.py"),
                                       ("write_poses", "fmrt_sfm/poses.py"),
                                       ("read_poses", "fmrt_sfm/poses.py")])
def test_each_helper_is_defined_once(name, home):
    found = _defs(name)
    assert len(found) == 1 and found[0].startswith(home + ":"), found


def test_rotations_become_quaternions_only_in_the_pose_file_module():
    """A pose-file writer needs quaternions: rotmat_to_qvec is called in fmrt_sfm/poses.py only
    (the other modules go through its Pose), so no second writer can hide under another name."""
    calls = sorted({m for m, tree in _modules() for n in ast.walk(tree) if isinstance(n, ast.Call)
                    and getattr(n.func, "id", getattr(n.func, "attr", None)) == "rotmat_to_qvec"})
    assert calls == ["fmrt_sfm/poses.py"], calls


def test_the_library_names_no_development_machine_data_folder():
    """No string in the package (messages, help, docstrings) points at ../shared/data, and no
    path is built from "shared" / "data": the data folder is an option or FMRT_SHARED_DATA."""
    hits = []
    for m, tree in _modules():
        for n in ast.walk(tree):
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and "shared/data" in n.value:
                hits.append(f"{m}:{n.lineno}")
            if (isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div) and isinstance(n.right, ast.Constant)
                    and n.right.value == "data" and isinstance(n.left, ast.BinOp)
                    and isinstance(n.left.right, ast.Constant) and n.left.right.value == "shared"):
                hits.append(f"{m}:{n.lineno}")
    assert hits == []


def test_a_command_that_needs_the_data_says_how_to_give_it(tmp_path, monkeypatch, capsys):
    """Without --data (or --images / a source root) and with FMRT_SHARED_DATA unset, `train
    score`, `train-pack` and `train` with the default homographic source stop with one line
    saying how to give the data folder, before any work."""
    monkeypatch.delenv("FMRT_SHARED_DATA", raising=False)
    monkeypatch.chdir(tmp_path)
    w = tmp_path / "w.pt"
    w.write_bytes(b"x")
    for argv in (["train", "score", str(w)], ["train-pack", "--out", "pack"], ["train", "--out", "run"]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "pass --data DIR or set FMRT_SHARED_DATA" in err, err
    for argv in (["train", "score", str(w)], ["train", "--out", "run"]):  # --data reaches the command
        assert main([*argv, "--data", str(tmp_path / "nowhere")]) == 2
        err = capsys.readouterr().err.strip()
        assert "nowhere: shared data folder not found" in err and len(err.splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == [w]  # nothing written


def test_the_data_folder_comes_from_the_option_else_the_environment(tmp_path, monkeypatch):
    from fmrt_sfm.io.paths import data_dir
    from fmrt_sfm.synthetic.generate import texture_factory

    monkeypatch.delenv("FMRT_SHARED_DATA", raising=False)
    assert data_dir() is None and data_dir(tmp_path) == tmp_path
    assert texture_factory(None).photos is None  # a fresh clone: procedural textures, with a warning
    photos = tmp_path / "photos"
    photos.mkdir()
    for n in ("a.jpg", "b.png"):
        (photos / n).write_bytes((Path(__file__).parent / "data" / "photos" / "berlin__01.jpg").read_bytes())
    monkeypatch.setenv("FMRT_SHARED_DATA", str(tmp_path))
    assert data_dir() == tmp_path and data_dir(tmp_path / "x") == tmp_path / "x"
    tf = texture_factory(None)
    assert [p.name for p in tf.photos.paths] == ["a.jpg", "b.png"]
