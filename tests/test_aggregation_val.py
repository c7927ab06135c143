"""pipelines/aggregation_val.py re-aggregates kept raw pairs per variant: its ``none`` and ``ka``
rows must be what the match stage itself writes with the shipped conf (adjustment off / on), or
its table would describe another method; and it refuses scenes outside the validation split."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from fmrt_sfm.io import h5 as h5io
from fmrt_sfm.match import run_match_stage
from fmrt_sfm.matchers.registry import conf_for
from pipelines.aggregation_val import aggregate, main, match_scene

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lund4(tmp_path_factory):
    root = tmp_path_factory.mktemp("lund4")
    for i in (1, 2, 3, 4):
        shutil.copy(REPO / "tests" / "data" / "lund_320" / f"{i:02d}.jpg", root / f"{i:02d}.jpg")
    return root


def test_variants_equal_the_match_stage(lund4, tmp_path):
    kept = match_scene(lund4, tmp_path / "kept")
    for variant, adjustment in (("none", "none"), ("ka", None)):
        feats, pairs, pm, stats = aggregate(kept, lund4, variant)
        stage = run_match_stage(lund4, "exhaustive", conf_for("fmrt", keypoint_adjustment=adjustment),
                                tmp_path / variant, progress=False)
        assert sorted(feats) == sorted(h5io.list_images(stage.features_path))
        for n in feats:
            np.testing.assert_allclose(feats[n]["keypoints"], h5io.read_keypoints(stage.features_path, n), atol=1e-5)
        for (a, b), (m0, _) in zip(pairs, pm):
            q = np.nonzero(m0 >= 0)[0]
            np.testing.assert_array_equal(np.stack([q, m0[q]], 1), h5io.read_matches(stage.matches_path, a, b)[0])
        assert stats["matches"] > 100
    assert stats["moved"] > 0


@pytest.mark.parametrize("argv, says", [(["--variants", "ka,bogus"], "--variants bogus"),
                                        (["--scenes", "bundler_et"], "not a validation scene")])
def test_bad_arguments_are_one_error_line(argv, says, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and len(err.splitlines()) == 1
