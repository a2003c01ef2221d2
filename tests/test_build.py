"""The scene builder refuses a degenerate initial shape with an error naming where."""
import pytest
import torch

import torchmembrane as tm
from torchmembrane.simulation import build as build_module
from torchmembrane.simulation.scene import load_scene
from pathlib import Path

SCENES = Path(__file__).resolve().parents[1] / "experiments" / "scenes"


def test_degenerate_initial_shape_is_refused(monkeypatch):
    original = tm.Membrane.fit

    def collapsed(*args, **kwargs):
        mem = original(*args, **kwargs)
        with torch.no_grad():
            mem.control_points[:, 5:, 1] = mem.control_points[:, 5:6, 1]  # rows squeezed onto one line
        return mem

    monkeypatch.setattr(build_module.Membrane, "fit", staticmethod(collapsed))
    with pytest.raises(ValueError, match=r"membrane.initial: the initial shape is degenerate near s = \("):
        build_module.build(load_scene(SCENES / "minimal.toml"))
