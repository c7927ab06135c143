"""pipelines/scale_views.py scores selection rules offline; its copy of the shipped rule must stay
the matcher's (fmrt_sfm.inference.search.candidate_views), or its table would describe another rule."""
import numpy as np
import pytest
import torch

from fmrt_sfm.inference.search import candidate_views, view_scores
from pipelines.scale_views import VIEWS, rules, shipped_candidates, table


def _feats(g, c=16, sizes=(40, 20, 10)):
    """Random unit trunk descriptors for the levels (as given, shrunk by 1/√2, by 1/2)."""
    f = {}
    for i, n in enumerate(sizes):
        d = torch.nn.functional.normalize(torch.randn(1, c, n, generator=g), dim=1)
        m = torch.ones(1, n, dtype=torch.bool)
        f.update({"rot_desc": d, "rot_mask": m} if i == 0 else {f"scale_desc_{i}": d, f"scale_mask_{i}": m})
    return f


def _plant(f, key, shared):
    f[key][0, :, :shared.shape[1]] = torch.nn.functional.normalize(shared, dim=0)


# which level of which image holds the descriptors the other image's full level holds too
CASES = {"none": None, "as given": ("rot_desc", "rot_desc"), "image 0 shrunk by 1/2": ("scale_desc_2", "rot_desc"),
         "image 1 shrunk by 1/sqrt2": ("rot_desc", "scale_desc_1")}


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("seed", range(3))
def test_study_runs_the_same_candidates_as_the_matchers_scale_search(case, seed):
    g = torch.Generator().manual_seed(seed)
    f0, f1 = _feats(g), _feats(g)
    if CASES[case] is not None:
        shared = torch.randn(16, 10, generator=g)
        _plant(f0, CASES[case][0], shared)
        _plant(f1, CASES[case][1], shared)
    scores = view_scores(f0, f1)
    recs = [{"view": list(v), "trunk": scores[v]} for v in VIEWS]
    expected = candidate_views(f0, f1)
    assert [VIEWS[i] for i in shipped_candidates(recs)] == expected
    planted = {"image 0 shrunk by 1/2": [(0, 0, 0), (0, 2, 0)], "image 1 shrunk by 1/sqrt2": [(0, 0, 0), (0, 0, 1)]}
    if case in planted:  # the planted level is the one proposed
        assert expected == planted[case]


def _rec(view, share, f1, errs, cells=100):
    return {"view": list(view), "share": share, "trunk": 1.0, "cells": cells,
            "F@1": f1, "F@2": f1, "errs": errs}


def test_rules_keep_the_judges_view_and_the_oracle_the_lowest_median_error():
    recs = [_rec(VIEWS[0], 0.5, 30, [40.0] * 4), _rec(VIEWS[1], 0.2, 90, [2.0] * 4),
            _rec(VIEWS[2], 0.7, 10, [90.0] * 4), _rec(VIEWS[3], 0.1, 5, [1.0, 1.0, 80.0, 80.0]),
            _rec(VIEWS[4], 0.1, 5, [1.5] * 4)]
    recs[3]["trunk"] = 2.0  # the trunk proposes view 3 (beats the view as given by more than 1.3×)
    assert shipped_candidates(recs) == [0, 3]
    k = rules(recs)
    assert k["as given"] == 0
    assert k["shipped"] == 0  # share 0.5 against view 3's 0.1
    assert k["share, shipped + ½ toward trunk"] == 2  # ties of the two ½ views' trunk scores go to shrinking image 0
    assert k["F inliers @1 px, shipped + ½ toward trunk"] == 0
    assert k["share, all 5"] == 2  # the largest share, whatever its error
    assert k["F inliers @1 px, all 5"] == 1
    assert k["oracle: lowest median error"] == 4  # median 1.5 beats view 3's median 40.5
    tab = table([recs, recs])
    assert tab["oracle: lowest median error"]["auc@10"] > tab["F inliers @1 px, all 5"]["auc@10"] > tab["as given"]["auc@10"]
    assert tab["as given"]["views_per_pair"] == 1 and tab["oracle: lowest median error"]["views_per_pair"] == len(VIEWS)
    assert tab["shipped"]["views_per_pair"] == 2 and tab["share, shipped + ½ toward trunk"]["views_per_pair"] == 3
    assert np.isclose(tab["share, all 5"]["auc@20"], 0.0)  # 90° errors everywhere: nothing under 20°
