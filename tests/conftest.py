"""Shared fixtures. Tests that need the shared real data skip with a stated reason when it is absent.

The library takes the data folder from --data or $FMRT_SHARED_DATA only (fmrt_sfm.io.paths); the
tests default it to ../shared/data next to the clone where that folder exists, so that they and
the commands they start (which inherit the environment) find it.
"""
from __future__ import annotations

import os
import sys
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


# hloc is not on PyPI: the two pieces of hloc its dense matchers meet, ``hloc/utils/base_model.py``
# (``BaseModel`` and ``dynamic_load``, copied verbatim from cvg/Hierarchical-Localization,
# Apache-2.0) and an empty ``hloc.matchers`` package, for the hloc adapter's tests
HLOC_BASE_MODEL = '''
import inspect
import sys
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        """Perform some logic and call the _init method of the child model."""
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)
        sys.stdout.flush()

    def forward(self, data):
        """Check the data and call the _forward method of the child model."""
        for key in self.required_inputs:
            assert key in data, "Missing key {} in data".format(key)
        return self._forward(data)

    @abstractmethod
    def _init(self, conf):
        """To be implemented by the child class."""
        raise NotImplementedError

    @abstractmethod
    def _forward(self, data):
        """To be implemented by the child class."""
        raise NotImplementedError


def dynamic_load(root, model):
    module_path = f"{root.__name__}.{model}"
    module = __import__(module_path, fromlist=[""])
    classes = inspect.getmembers(module, inspect.isclass)
    # Filter classes defined in the module
    classes = [c for c in classes if c[1].__module__ == module_path]
    # Filter classes inherited from BaseModel
    classes = [c for c in classes if issubclass(c[1], BaseModel)]
    assert len(classes) == 1, classes
    return classes[0][1]
'''


@pytest.fixture()
def hloc_pkg(tmp_path, monkeypatch):
    """The name of an importable package with hloc's ``utils.base_model`` and ``matchers``."""
    root = tmp_path / "hloc_contract"
    (root / "matchers").mkdir(parents=True)
    (root / "utils").mkdir()
    (root / "__init__.py").write_text("")
    (root / "matchers" / "__init__.py").write_text("")
    (root / "utils" / "__init__.py").write_text("")
    (root / "utils" / "base_model.py").write_text(HLOC_BASE_MODEL)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "hloc_contract"
    for m in [m for m in sys.modules if m.startswith("hloc_contract")]:
        del sys.modules[m]
