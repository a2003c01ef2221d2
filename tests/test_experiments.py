"""The train-style experiment script runs and the obstacle carries the pressure load."""
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

ROOT = Path(__file__).resolve().parents[1]


def test_minimal_push_script(tmp_path):
    text = (ROOT / "experiments" / "scenes" / "minimal.toml").read_text()
    text = text.replace("n1 = 17", "n1 = 9").replace("n2 = 17", "n2 = 9").replace("q = 4 ", "q = 2 ")
    text = text.replace("t_end = 1.0", "t_end = 0.2")
    scene = tmp_path / "small.toml"
    scene.write_text(text)
    out = subprocess.run([sys.executable, str(ROOT / "experiments" / "minimal_push.py"), "--out", str(tmp_path / "run"),
                          "--scene", str(scene)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    match = re.search(r"obstacle force ([\d.]+) pN; pressure ([\d.]+) pN; edges ([-+\d.]+) pN; "
                      r"friction ([-+\d.]+) pN; sum of all z forces ([-+\d.e]+) pN", out.stdout)
    force, pressure, edges, friction, total = map(float, match.groups())
    # equilibrium: the z forces of all terms cancel to the solver's tolerance (1e-4 of 1.6 pN per coordinate)
    assert abs(total) < 1e-2 * pressure
    # the obstacle carries the pressure less what the held edges and the friction take
    assert abs(force - (pressure - edges - friction)) < 1e-2 * pressure
    assert abs(friction) < 0.1 * pressure and abs(edges) > 0.1 * pressure  # the frame carries a share
    mesh = trimesh.load(tmp_path / "run" / "final.ply", process=False)
    assert len(mesh.faces) > 0
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    assert list((tmp_path / "run" / "checkpoints").glob("checkpoint_*.pt"))


def _events(folder: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return acc


def test_tethered_obstacles_script_writes_the_run_folder(tmp_path):
    """The model-problem script on a coarse grid for 0.2 s: summary keys, events, meshes with obstacles, figures."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "tethered_obstacles.py"), "--out", str(out),
                           "--n1", "9", "--n2", "13", "--t-end", "0.2", "--no-progress"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    import json

    summary = json.loads((out / "summary.json").read_text())
    for key in ("tip_displacement_1s", "hausdorff_t0_t2", "rupture_time", "hausdorff_t0_final", "wall_time"):
        assert key in summary
    assert summary["hausdorff_t0_t2"] is None and summary["rupture_time"] is None  # the run ends at 0.2 s
    assert summary["wall_time"] > 0 and summary["converged_steps"] == summary["steps"] == 3
    assert 0 < summary["hausdorff_t0_final"] < 30.0  # nm: the obstacle moved 20 nm
    acc = _events(out / "tensorboard")
    scalars = set(acc.Tags()["scalars"])
    assert {"energy/bending", "energy/tether", "solver/iterations", "solver/line_search_steps",
            "tethers/count"} <= scalars
    assert [e.value for e in acc.Scalars("tethers/count")] == [5, 5, 5]
    membrane = trimesh.load(out / "meshes" / "step_000000.ply", process=False)
    with_obstacles = trimesh.load(out / "meshes" / "fig6_A.ply", process=False)
    assert len(with_obstacles.vertices) > len(membrane.vertices)  # five spheres added
    for name in ("fig6.png", "hysteresis.png", "forces.png"):
        assert (out / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_drift_probe_with_a_still_obstacle_balances_the_pressure(load_script):
    """experiments/drift_probe.py --periods 1 --amplitude 0: every solve converges and the obstacle,
    which alone holds the sheet, carries the pressure on the sheet's projected area, mu_vol L (y1 - y0)."""
    probe = load_script("experiments/drift_probe.py")
    lines = probe.main(["--periods", "1", "--amplitude", "0"])
    assert [line["step"] for line in lines] == [0, 10]
    for line in lines:
        assert line["converged"]
        projected = probe.L * (line["edge_y"][1] - line["edge_y"][0])
        assert abs(line["force"] - 1e-5 * projected) < 5e-3 * line["force"]


@pytest.mark.parametrize("frame", [False, True], ids=["anchors", "frame"])
def test_tube_probe_pushes_a_tent_into_the_sheet(frame, load_script):
    """experiments/tube_probe.py on a 13 x 13 grid for 3 steps (to z = 28 nm): every solve converges and the
    force grows with the height, staying below f0 (the tube has not formed yet)."""
    probe = load_script("experiments/tube_probe.py")
    lines = probe.main(["--n", "13", "--z-end", "30"] + (["--frame"] if frame else []))
    assert [line["step"] for line in lines] == [0, 1, 2, 3]
    assert all(line["converged"] for line in lines)
    forces = [line["force"] for line in lines]
    assert forces[0] == 0.0 and 0.0 < forces[1] < forces[2] < forces[3] < probe.F0


def test_tube_probe_writes_a_figure_a_mesh_and_its_lines(tmp_path, load_script):
    """--out: tube.png is a real image, tube.ply loads back with trimesh, tube.json holds every step line."""
    import json

    import matplotlib.image

    probe = load_script("experiments/tube_probe.py")
    lines = probe.main(["--n", "13", "--z-end", "20", "--out", str(tmp_path)])
    image = matplotlib.image.imread(tmp_path / "tube.png")
    assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 1000 and image.std() > 0.01
    mesh = trimesh.load(tmp_path / "tube.ply")
    assert len(mesh.faces) > 1000 and mesh.vertices[:, 2].max() > 10.0  # the tent's tip is in the mesh
    saved = json.loads((tmp_path / "tube.json").read_text())
    assert saved["lines"] == lines and saved["f0"] == probe.F0
    assert saved["profile"] and all(depth > 0 for depth, _ in saved["profile"])


@pytest.mark.parametrize("args, message", [
    (["--speed", "0"], "--speed must be > 0"),
    (["--z-end", "-5"], "--z-end must be > 0"),
    (["--fidelity", "-1"], "--fidelity must be > 0"),
    (["--frame", "--fidelity", "10"], "which --frame does not use"),
    (["--frame", "--target", "metric"], "which --frame does not use"),
    (["--target", "volume"], "invalid choice"),
])
def test_tube_probe_refuses_bad_flags(args, message, capsys, load_script):
    probe = load_script("experiments/tube_probe.py")
    with pytest.raises(SystemExit) as exit_info:
        probe.main(args)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_tethered_obstacles_script_refuses_a_used_folder_and_names_unconverged_steps(tmp_path, load_script):
    script = ROOT / "experiments" / "tethered_obstacles.py"
    out = tmp_path / "run"
    (out).mkdir()
    (out / "scene.json").write_text("{}")  # a folder that holds a run
    done = subprocess.run([sys.executable, str(script), "--out", str(out), "--t-end", "0.1", "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 2 and done.stderr.startswith(f"error: {out} already holds a run"), done.stderr
    experiment = load_script("experiments/tethered_obstacles.py")
    assert experiment.exit_code({"unconverged_steps": [3]}) == 3
    assert experiment.exit_code({"stopped": True, "signal": "SIGTERM"}) == 143
    assert experiment.exit_code({"unconverged_steps": []}) == 0


def test_inverse_tube_recovers_kappa_and_sigma(tmp_path):
    """experiments/inverse_tube.py on two heights, measured by the ordinary time loop with control-point unknowns:
    summary.json with its keys, the fit's solves landing where the time loop's did (the loss at the hidden values
    at round-off), kappa and sigma within 1 %, the implicit gradient within 1e-5 of central differences of full
    trajectories, and a figure."""
    import json

    import matplotlib.image

    out = tmp_path / "inverse"
    subprocess.run([sys.executable, str(ROOT / "experiments" / "inverse_tube.py"), "--out", str(out), "--n", "9",
                    "--heights", "10", "20", "--max-iter", "12"], check=True, capture_output=True, timeout=600)
    summary = json.loads((out / "summary.json").read_text())
    for key in ("kappa_true", "sigma_true", "kappa_fit", "sigma_fit", "fd_rel_error", "gradient_cost", "wall_time",
                "loss_history", "loss_at_truth", "rel_std_per_nm", "rel_std_per_nm_windowed"):
        assert key in summary, key
    assert summary["unknowns"] == "control_points"
    assert summary["loss_at_truth"] < 1e-10 * summary["loss_history"][0]["loss"]
    assert abs(summary["kappa_fit"] / summary["kappa_true"] - 1) <= 0.01
    assert abs(summary["sigma_fit"] / summary["sigma_true"] - 1) <= 0.01
    assert summary["fd_rel_error"] <= 1e-5
    assert summary["loss_history"][-1]["loss"] < 1e-6 * summary["loss_history"][0]["loss"]
    assert matplotlib.image.imread(out / "inverse_tube.png").shape[0] > 100


def test_the_inverse_tube_s_windowed_noise_shares_the_overlapping_levels_noise(load_script):
    """window_correlation: exp(-dz^2 / 4w^2) within a height's profile, nothing across heights; standard_errors
    from a given Jacobian: the windowed (sandwich) errors equal the independent ones where the levels lie far
    apart, and exceed them where the windows overlap (levels 1 nm apart at 3 nm windows read one noise)."""
    from types import SimpleNamespace

    tube = load_script("experiments/inverse_tube.py")
    j = len(tube.LEVELS)
    low = SimpleNamespace(heights=[10.0, 20.0], profiled=[0, 1])
    corr = tube.window_correlation(low)
    assert corr.shape == (2 * j, 2 * j) and np.allclose(np.diag(corr), 1.0)
    dz = (tube.LEVELS[1] - tube.LEVELS[0]) * 10.0
    assert corr[0, 1] == pytest.approx(np.exp(-dz ** 2 / (4 * tube.WINDOW ** 2)), rel=1e-12)
    assert np.all(corr[:j, j:] == 0.0)  # different frames, independent noise
    # two forces, then radii that all read one combination of the parameters, as a smooth profile does
    rows = np.vstack([[[1.0, 1.0], [2.0, 1.0]], np.tile([1.0, -1.0], (2 * j, 1))])
    far = tube.standard_errors(SimpleNamespace(heights=[1e4, 2e4], profiled=[0, 1]), 1.0, 1.0, 0.1,
                               jacobian=(rows, 2))
    assert np.allclose(far["windowed"], far["independent"], rtol=1e-9)
    near = tube.standard_errors(low, 1.0, 1.0, 0.1, jacobian=(rows, 2))
    assert np.all(np.asarray(near["windowed"]) > np.asarray(near["independent"]))


def test_inverse_tube_errors_only_reports_a_design_without_fitting(tmp_path, load_script):
    """--errors-only: the design's standard errors at the hidden values in DIR/errors.json, no fit (no summary);
    the windowed errors above the independent ones, as the profiles' levels overlap."""
    import json

    out = tmp_path / "design"
    report = load_script("experiments/inverse_tube.py").main(["--out", str(out), "--heights", "10", "20",
                                                               "--errors-only"])
    saved = json.loads((out / "errors.json").read_text())
    assert not (out / "summary.json").exists()
    assert saved["rel_std_per_nm"] == report["rel_std_per_nm"] and saved["heights"] == [10.0, 20.0]
    for name in ("kappa", "sigma"):
        assert 0 < saved["rel_std_per_nm"][name] < saved["rel_std_per_nm_windowed"][name]


def test_tube_regularity_solves_the_inverse_tube_scene_at_one_height(load_script, capsys):
    """experiments/tube_regularity.py at 10 nm: the conformal regularity (0.1 pN/nm) and the mesh regularity at a
    smaller weight (0.03 pN/nm) give forces within 1 % (both near their limit of zero weight), the
    parametrization stays regular; a weight of zero is refused."""
    script = load_script("experiments/tube_regularity.py")
    forces = {}
    for regularity, weight in (("conformal", "0.1"), ("mesh", "0.03")):
        lines = script.main(["--regularity", regularity, "--weight", weight, "--heights", "10"])
        forces[regularity] = float(re.search(r"forces \[(\d+\.\d+)\] pN", lines[0]).group(1))
        low, high = map(float, re.search(r"sqrt\(a\)/sqrt\(a0\) (\d+\.\d+)\.\.(\d+\.\d+)", lines[2]).groups())
        assert 0.95 < low <= high < 1.2, (regularity, low, high)
    assert 2.0 < forces["conformal"] < 2.5
    assert abs(forces["conformal"] / forces["mesh"] - 1) < 0.01, forces
    with pytest.raises(SystemExit) as exit_info:
        script.main(["--weight", "0"])
    assert exit_info.value.code == 2 and "--weight must be > 0" in capsys.readouterr().err


def test_inverse_tube_weighs_each_observation_by_its_uncertainty_and_refuses_bad_ones(load_script, capsys):
    """The loss is sum ((F - F^m) / s_F)^2 + sum (R - R^m)^2 / (1 nm)^2; a non-positive s_F or negative noise exits 2."""
    import torch

    script = load_script("experiments/inverse_tube.py")
    forces, radii = torch.tensor([2.0, 4.0], dtype=torch.float64), torch.tensor([50.0, 40.0, 30.0], dtype=torch.float64)
    measured = (forces + torch.tensor([0.1, -0.2], dtype=torch.float64), radii + torch.tensor([1.0, 0.0, -2.0], dtype=torch.float64))
    assert float(script.loss_of(forces, radii, measured, 0.1)) == pytest.approx(1.0 + 4.0 + 1.0 + 4.0)
    assert float(script.loss_of(forces, radii, measured, 1.0)) == pytest.approx(0.01 + 0.04 + 5.0)
    for flag, value, message in (("--force-sigma", "0", "--force-sigma must be > 0"),
                                 ("--force-noise", "-1", "--force-noise must be >= 0")):
        with pytest.raises(SystemExit) as exit_info:
            script.main(["--out", "unused", flag, value])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
