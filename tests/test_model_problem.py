"""The paper's model problem (section 4, Fig. 6) end to end: slow, run by CI's second step.

The account the run must reproduce, with the bounds asserted here:
bulge at t = 1 s whose tip follows the obstacle; back to the initial surface at t = 2 s;
invagination until the central tether breaks at t = 2.5-2.6 s; the pins never break;
a shape like the initial one after the rupture; the same events in float32.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def experiment(load_script):
    return load_script("experiments/tethered_obstacles.py")


@pytest.fixture(scope="module")
def float64_run(tmp_path_factory, experiment):
    out = tmp_path_factory.mktemp("fig6")
    summary = experiment.main(["--out", str(out), "--no-progress"])
    return out, summary


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "records.jsonl").read_text().splitlines() if line.strip()]


def test_fig6_account(float64_run):
    out, summary = float64_run
    assert summary["unconverged_steps"] == []
    # t = 1 s: the bulge's tip has followed the obstacle's 100 nm
    assert 85.0 < summary["tip_displacement_1s"] < 105.0
    # t = 2 s: back at the initial surface, to below the 3.1 nm spacing of the distance samples
    # (cell / 8); the largest distance sits at the free rear edges, the median is below 1 nm
    assert summary["hausdorff_t0_t2"] < 3.0 and summary["median_distance_t0_t2"] < 1.0
    assert summary["control_point_change_t2"] > 3 * summary["hausdorff_t0_t2"]  # the control points changed
    # the central tether breaks at about 2.5-2.6 s, and only it
    assert 2.45 <= summary["rupture_time"] <= 2.7
    assert [r["obstacle"] for r in summary["ruptures"]] == [0]
    # after the rupture the shape is similar to the initial one: the tip, no longer pushed out by
    # the central obstacle's 2 pN, sits about 19 nm back; elsewhere it is within a few nm
    assert summary["hausdorff_t0_final"] < 25.0 and summary["median_distance_t0_final"] < 5.0
    # elements stay regular
    assert summary["min_area_ratio"] > 0.4 and summary["max_area_ratio"] < 10.0


def test_hysteresis(float64_run):
    """Pushing out, the obstacle pushes (> 0); pulling back it is held by its tether (< 0) until it breaks."""
    out, summary = float64_run
    records = _records(out)
    t = np.array([r["time"] for r in records])
    force = np.array([r["obstacle_forces"][0] for r in records])
    out_phase = force[(t > 0.05) & (t <= 1.0)]
    assert (np.diff(out_phase) > 0).all() and out_phase[-1] > 5.0  # grows with the bulge
    before = (t > 2.3) & (t < summary["rupture_time"] - 1e-9)
    assert (force[before] < 0).all()  # the tether pulls
    assert force[t >= summary["rupture_time"]] == pytest.approx(0.0, abs=1e-9)  # free after the rupture
    assert (out / "figures" / "hysteresis.png").stat().st_size > 10_000


def test_float32_reaches_the_same_events(float64_run, tmp_path, experiment):
    """float32 to rupture: the same events, the same bulge, the rupture within a stated 0.2 s.

    float32 rounds positions of ~600 nm to ~4e-5 nm, which the push penalty (2 mu_push =
    2e3 pN/nm) turns into ~0.1 pN of gradient noise, so the solves run to 1e-1 of the force
    scale (0.21 pN) instead of 1e-3.  The central tether's force grows by ~0.3 pN per 0.1 s
    before it breaks at 2.1 pN, so a 0.21 pN error moves the rupture by up to ~0.07 s (measured with
    Newton: 2.58 s against 2.58 s; with L-BFGS before issue 16, 2.525 s against 2.565 s).
    """
    out64, summary64 = float64_run
    summary32 = experiment.main(["--out", str(tmp_path / "f32"), "--dtype", "float32", "--t-end", "2.8",
                                "--grad-tol", "1e-1", "--no-progress"])
    assert [r["obstacle"] for r in summary32["ruptures"]] == [0]  # the central tether only, the pins hold
    assert abs(summary32["rupture_time"] - summary64["rupture_time"]) <= 0.2
    assert abs(summary32["tip_displacement_1s"] - summary64["tip_displacement_1s"]) < 1.0
    records = _records(tmp_path / "f32")
    assert all(r["converged"] for r in records if r["time"] <= summary32["rupture_time"] + 1e-9)
    assert summary32["hausdorff_t0_t2"] < 5.0
