"""A non-finite energy stops a run with the term that produced it, and the last good state is kept."""
from __future__ import annotations

import math

import pytest
import torch

from torchmembrane.energies import bending as bending_module
from torchmembrane.io.checkpoint import load_latest_checkpoint
from torchmembrane.io.render import read_records
from torchmembrane.io.trajectory import read_trajectory
from torchmembrane.simulation.runner import run_scene
from torchmembrane.simulation.scene import load_scene

from test_resume import small_scene_toml


def test_nan_energy_stops_the_run_and_keeps_the_last_good_state(tmp_path, monkeypatch):
    scene = load_scene(small_scene_toml(tmp_path, checkpoint_every=100))
    original = bending_module.Bending.forward
    calls = {"n": 0}

    def poisoned(self, inputs):
        calls["n"] += 1
        value = original(self, inputs)
        # from the 45th evaluation on (inside the third step: steps 0, 1 end near 25 and 39) the term turns NaN
        return value * math.nan if calls["n"] >= 45 else value

    monkeypatch.setattr(bending_module.Bending, "forward", poisoned)
    out = tmp_path / "run"
    with pytest.raises(FloatingPointError, match="bending") as err:
        run_scene(scene, out, progress=False)
    assert "last good state" in str(err.value)
    records = read_records(out)
    assert records, "the steps before the fault are recorded"
    found = load_latest_checkpoint(out / "checkpoints")
    assert found is not None
    _, state = found
    assert state["state"]["step"] == records[-1]["step"]
    x = state["state"]["control_points"]
    assert torch.isfinite(x).all()
    assert torch.equal(x, read_trajectory(out)["control_points"][-1].to(x))  # the last recorded shape
