"""The command line: describe, validation before anything is written, run, render, export, TensorBoard."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from torchmembrane.simulation.build import build
from torchmembrane.simulation.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
MINIMAL = ROOT / "experiments" / "scenes" / "minimal.toml"
_SCRIPT = Path(sys.executable).with_name("torchmembrane")  # the console script of this environment
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "torchmembrane.cli"]


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600, cwd=cwd)


def minimal_text(**overrides) -> str:
    """The shipped minimal scene's TOML with some `key = value` lines replaced."""
    text = MINIMAL.read_text()
    for key, value in overrides.items():
        text, count = re.subn(rf"^{key} = [^\n#]*", f"{key} = {value}", text, flags=re.M)
        assert count == 1, key
    return text


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    """A completed run of the minimal scene on a 9 x 9 grid, q = 2, steps 0, 1, 2 (t_end = 0.2 s)."""
    base = tmp_path_factory.mktemp("cli")
    scene = base / "small.toml"
    scene.write_text(minimal_text(n1=9, n2=9, q=2, t_end=0.2, checkpoint_every=1, mesh_every=1))
    out = base / "run"
    done = cli("run", scene, "--out", out, "--no-progress")
    assert done.returncode == 0, done.stderr
    return out


def test_describe_prints_active_terms_and_sizes():
    done = cli("describe", MINIMAL)
    assert done.returncode == 0, done.stderr
    text = done.stdout
    run = build(load_scene(MINIMAL))
    assert f"{run.membrane.grid.num_control} control points" in text
    assert f"{run.membrane.num_points} quadrature points" in text
    assert "1 obstacle (0 tethered)" in text and "dtype = float64" in text
    assert "the relaxation (step 0) and 10 steps, 11 records" in text  # t_end = 1 s in steps of 0.1 s
    assert "target_area=160000)" in text  # not 160000.00000000058
    table = {line.split()[0]: line.split() for line in text.splitlines()[4:] if line.strip()}
    for name in ("bending", "area", "push", "volume", "edges", "friction", "mesh"):
        assert name in table, name
        float(table[name][1]), float(table[name][2])  # value and the time of one evaluation
    # terms the scene does not name are not listed
    for name in ("tether", "pull", "area_local", "rear"):
        assert name not in table, name


@pytest.mark.parametrize("edit, field, reason", [
    (("mu_bend = 82.0", "mu_bend = 82.0\nmu_bnd = 3.0"), "effects.bending.mu_bnd", "unknown key; did you mean 'mu_bend'"),
    (("mu_push = 1e3", "mu_push = -1e3"), "effects.push.mu_push", "must be > 0"),
])
def test_bad_scene_exits_2_naming_field_and_line_and_writes_nothing(tmp_path, edit, field, reason):
    text = MINIMAL.read_text().replace(*edit)
    assert text != MINIMAL.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    line = next(i for i, row in enumerate(text.splitlines(), 1) if row.startswith(field.rsplit(".", 1)[1] + " ="))
    out = tmp_path / "out"
    done = cli("run", bad, "--out", out, "--no-progress")
    assert done.returncode == 2
    assert f"bad.toml:{line}: {field}: {reason}" in done.stderr
    assert not out.exists()
    assert cli("describe", bad).returncode == 2


def test_run_folder_has_summary_and_loadable_final_state(run_folder):
    summary = json.loads((run_folder / "summary.json").read_text())
    assert summary["steps"] == 3 and summary["converged_steps"] == 3
    assert summary["time"] == pytest.approx(0.2)
    final = torch.load(run_folder / "final_state.pt")
    assert final["step"] == 2
    points = final["membrane"]["control_points"]
    assert points.dtype == torch.float64 and points.shape[-1] == 3
    traj = torch.load(run_folder / "trajectory.pt")
    assert torch.equal(traj["control_points"][-1], points)
    assert summary["final_energy"] == pytest.approx(sum(summary["final_parts"].values()), rel=1e-12)


def test_render_writes_real_pngs(run_folder):
    import matplotlib.image

    done = cli("render", run_folder)
    assert done.returncode == 0, done.stderr
    paths = [Path(p) for p in done.stdout.split()]
    assert {p.name for p in paths} == {"energies.png", "solver.png", "forces.png", "snapshots.png"}
    for path in paths:
        image = matplotlib.image.imread(path)
        assert image.ndim == 3 and image.shape[2] in (3, 4)
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert float(image[..., :3].std()) > 0.01  # not a blank canvas


def test_export_obj_files_load_back_with_trimesh(run_folder):
    import trimesh

    done = cli("export", run_folder, "--format", "obj")
    assert done.returncode == 0, done.stderr
    plys = sorted((run_folder / "meshes").glob("step_*.ply"))
    objs = sorted((run_folder / "export").glob("step_*.obj"))
    assert [p.stem for p in plys] == ["step_000000", "step_000001", "step_000002"]
    assert [p.stem for p in objs] == [p.stem for p in plys]
    for ply, obj in zip(plys, objs):
        a, b = trimesh.load(ply, process=False), trimesh.load(obj, process=False)
        assert isinstance(b, trimesh.Trimesh) and len(b.faces) > 0
        assert b.vertices.shape == a.vertices.shape and (b.faces == a.faces).all()
        assert abs(b.vertices - a.vertices).max() < 1e-6 * max(1.0, abs(a.vertices).max())


def test_tensorboard_scalars_one_value_per_step(run_folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    records = [json.loads(line) for line in (run_folder / "records.jsonl").read_text().splitlines()]
    acc = EventAccumulator(str(run_folder / "tensorboard"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("energy/total", "energy/bending", "solver/iterations", "obstacles/count", "events/count"):
        assert tag in tags, tag
        assert [e.step for e in acc.Scalars(tag)] == [0, 1, 2], tag
    assert [e.value for e in acc.Scalars("energy/total")] == pytest.approx([r["energy"] for r in records], rel=1e-6)
    assert [e.value for e in acc.Scalars("solver/iterations")] == [r["iterations"] for r in records]
    assert [e.value for e in acc.Scalars("obstacles/count")] == [1, 1, 1]
    assert "tethers/count" not in tags  # the minimal scene has no tether effect, so nothing of it is logged


def test_run_rejects_a_thread_count_below_one(tmp_path):
    done = cli("run", MINIMAL, "--out", tmp_path / "run", "--threads", "0")
    assert done.returncode == 2
    assert "--threads must be >= 1, got 0" in done.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("variable, value", [("TORCHMEMBRANE_NATIVE", "yes"), ("TORCHMEMBRANE_MALLOC", "jemalloc")])
def test_a_bad_setting_in_the_environment_exits_2_naming_it_and_writes_nothing(tmp_path, variable, value):
    """Checked before the run starts, whether or not the scene would reach the code that reads it."""
    import os

    out = tmp_path / "out"
    done = subprocess.run([*CLI, "run", str(MINIMAL), "--out", str(out), "--no-progress"], capture_output=True,
                          text=True, timeout=600, env={**os.environ, variable: value})
    assert done.returncode == 2
    assert done.stderr.startswith(f"error: {variable} must be") and value in done.stderr
    assert "Traceback" not in done.stderr and done.stdout == ""
    assert not out.exists()
