import importlib.util
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


def _load_script(relative: str):
    """Import a script of the repository (``experiments/x.py``, ``benchmarks/y.py``) as a module."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(f"script_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_script():
    """``load_script("experiments/tube_probe.py")`` imports that script (see _load_script)."""
    return _load_script


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """The compiled kernels (optim.native) with a cache folder of their own and no library loaded yet;
    the process's state is restored afterwards."""
    from torchmembrane.optim import native

    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    monkeypatch.delenv(native.ENV, raising=False)
    native._reset()
    yield tmp_path
    native._reset()
