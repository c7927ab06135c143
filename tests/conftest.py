"""Shared fixtures. Tests that need the shared real data skip with a stated reason when it is absent.

The library takes the data folder from --data or $FMRT_SHARED_DATA only (fmrt_sfm.io.paths); the
tests default it to ../shared/data next to the clone where that folder exists, so that they and
the commands they start (which inherit the environment) find it.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
TEST_DATA = REPO / "tests" / "data"
BESIDE_THE_CLONE = REPO.parent / "shared" / "data"
if BESIDE_THE_CLONE.is_dir():
    os.environ.setdefault("FMRT_SHARED_DATA", str(BESIDE_THE_CLONE))
SHARED_DATA = Path(os.environ.get("FMRT_SHARED_DATA", BESIDE_THE_CLONE))

torch.set_num_threads(1)  # oversubscribed OpenMP threads on a shared 2-core box are ~30x slower


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Every test module starts with one torch thread, whatever the previous module set."""
    torch.set_num_threads(1)
    yield


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real evaluation/training photos (../shared/data next to the repo)."""
    if not (SHARED_DATA / "README.md").is_file():
        pytest.skip(f"needs the shared real-data folder at {SHARED_DATA} (set FMRT_SHARED_DATA to point elsewhere)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def test_data() -> Path:
    return TEST_DATA


@pytest.fixture()
def tiny_model():
    """A randomly initialised tiny FMRT (fixed seed) for shape/invariant tests."""
    from fmrt_sfm import FMRT, get_config

    torch.manual_seed(0)
    return FMRT(get_config("tiny")).eval()
