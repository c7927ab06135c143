"""The validation studies behind design choices (pipelines/guided_gates.py, pipelines/localize_val.py):
the gate table must score each rule on exactly the pairs it guides, and the localization study
must refuse scenes outside the validation split (it would otherwise report a choice made on
training or test scenes)."""
from __future__ import annotations

import pytest

from pipelines.guided_gates import gate_table
from pipelines.localize_val import main as localize_val


def _rec(share, errs1, errs2, **extra):
    return {"pair": f"p{share}", "n": 1000, "inl": int(1000 * share), "errs1": [errs1] * 16, "errs2": [errs2] * 16,
            **extra}


def test_gate_table_scores_each_rule_on_the_pairs_it_guides():
    # a weak first pass (F share 0.1) that the second pass mends, and a strong one it spoils
    recs = [_rec(0.1, 90.0, 0.0, n2=2000, inl2=600), _rec(0.9, 0.0, 90.0, n2=1100, inl2=950)]
    rows = {name: (n, auc) for name, n, auc in gate_table(recs)}
    assert rows["one pass everywhere"] == (0, [50.0, 50.0, 50.0])  # one pair exact, one failed
    assert rows["second pass everywhere"] == (2, [50.0, 50.0, 50.0])
    assert rows["second pass where F inlier share < 0.5"] == (1, [100.0, 100.0, 100.0])  # both pairs exact
    assert rows["second pass where F inlier share < 0.3"] == (1, [100.0, 100.0, 100.0])
    assert rows["second pass where F inliers < 100"] == (0, [50.0, 50.0, 50.0])  # 100 F inliers: not guided
    # the second pass's own F: 600 / 2000 ≥ 0.1 is kept, 950 / 1100 < 0.9 is not
    assert rows["keep the second pass where its F inlier share ≥ the first's"] == (1, [100.0, 100.0, 100.0])
    assert not any("H/F" in name for name in rows)  # logs without homography counts get no H rules
    rows = {name: n for name, n, _ in gate_table([dict(r, inlH=h) for r, h in zip(recs, (90, 10))])}
    assert rows["second pass where H/F inliers < 0.5"] == 1  # 90 / 100 F inliers: degenerate, not guided


def test_localize_val_refuses_a_scene_outside_the_validation_split(capsys, tmp_path):
    assert localize_val(["--scenes", "strecha_castle_p19", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "strecha_castle_p19: not a validation scene" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
