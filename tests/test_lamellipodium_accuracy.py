"""The lamellipodium's accuracy study (experiments/lamellipodium_accuracy.py): its statistics, and a quick study."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import lamellipodium_accuracy as study  # noqa: E402


def test_total_variation_is_half_the_l1_distance_of_the_normalized_histograms():
    assert study.total_variation([1, 1, 2], [2, 2, 4]) == 0.0  # the same shape, other totals
    assert study.total_variation([1, 0], [0, 3]) == 1.0  # disjoint
    p, q = np.array([3.0, 1.0, 0.0]), np.array([1.0, 1.0, 2.0])
    assert study.total_variation(p, q) == pytest.approx(0.5 * (0.5 + 0.0 + 0.5))
    assert np.isnan(study.total_variation([0, 0], [1, 2]))


def fake_run(sweep, setting, seed, thickness, counts, wall=10.0):
    return {"sweep": sweep, "setting": setting, "seed": seed, "thickness": thickness, "counts": counts,
            "wall_time": wall, "steps": 10, "converged_steps": 9}


def test_a_setting_is_compared_with_its_sweeps_finest_by_mean_standard_error_and_pooled_histogram():
    runs = [fake_run("resolution", "coarse", k, t, c, 5.0) for k, (t, c) in
            enumerate([(170.0, [4, 0]), (174.0, [2, 2])])]
    runs += [fake_run("resolution", "fine", k, t, c, 50.0) for k, (t, c) in
             enumerate([(160.0, [1, 3]), (162.0, [3, 1])])]
    coarse, fine = study.summarize(runs)
    assert fine["reference"] and not coarse["reference"]
    assert coarse["thickness_mean"] == 172.0 and coarse["thickness_diff"] == pytest.approx(11.0)
    # standard error of a difference of two means of two: sqrt(s1^2 / 2 + s2^2 / 2), s1^2 = 8, s2^2 = 2
    assert coarse["thickness_se"] == pytest.approx(np.sqrt(8 / 2 + 2 / 2))
    assert coarse["thickness_error"] == pytest.approx(11.0 / 161.0)
    assert coarse["orientation_tv"] == pytest.approx(study.total_variation([6, 2], [4, 4]))
    assert fine["orientation_floor"] == pytest.approx(study.total_variation([1, 3], [3, 1]))
    assert coarse["unconverged"] == 2 and coarse["steps"] == 20
    # 11 nm apart, standard error 2.2 nm: (11 + 4.5) / 161 = 9.6 %, within 10 % but not 5 %
    ten, five, two = study.recommend([coarse, fine])
    assert "within 10%**: coarse" in ten and "+11.0 nm" in ten
    assert "within 5%**: fine" in five and "the reference itself" in five and "within 2%**: fine" in two
    near = dict(coarse, thickness_diff=1.0)  # (1 + 4.5) / 161 = 3.4 %, but the histogram is 0.25 off (floor 0.5)
    assert [("coarse" in line) for line in study.recommend([near, fine])] == [True, True, False]
    assert not study.meets(dict(near, orientation_tv=0.6), 0.10)  # beyond the seeds' own spread


def test_each_sweep_has_three_settings_with_the_scenes_own_in_both():
    grid = study.settings(quick=False)
    for sweep in ("resolution", "time step"):
        assert len([s for s in grid if s.sweep == sweep]) == 3
    assert sum(s.slug == "13x25_dt0.1" for s in grid) == 2
    data = study.scene_data(grid[0], 2, 60.0)
    assert (data["membrane"]["n1"], data["membrane"]["n2"], data["time"]["dt"], data["seed"]) == (9, 17, 0.1, 2)
    assert data["time"]["t_end"] == 60.0


@pytest.mark.slow
def test_the_quick_study_runs_every_setting_and_writes_its_table_and_figure(tmp_path):
    out = tmp_path / "study"
    proc = subprocess.run([sys.executable, str(ROOT / "experiments" / "lamellipodium_accuracy.py"), "--out", str(out),
                           "--quick", "--jobs", "2"], capture_output=True, text=True, timeout=900)
    data = json.loads((out / "study.json").read_text())
    unconverged = sum(r["unconverged"] for r in data["settings"])
    assert proc.returncode == (3 if unconverged else 0), proc.stderr[-2000:]  # 3: steps missed their tolerance
    assert ("missed their tolerance" in proc.stderr) == bool(unconverged) and "Recommendation" in proc.stdout
    assert len(data["runs"]) == 8 and len(data["settings"]) == 4
    assert len({r["slug"] for r in data["runs"]}) == 3  # 7 x 13 at dt 0.1 is run once for both sweeps
    assert all(np.isfinite(r["thickness"]) and sum(r["counts"]) > 0 for r in data["runs"])
    assert "Recommendation" in (out / "table.md").read_text()
    from PIL import Image

    assert Image.open(out / "accuracy.png").size[0] > 500


def test_the_rows_for_accuracy_vs_time_carry_the_grid_the_time_and_both_errors():
    setting = {"sweep": "time step", "setting": "13 x 25, dt 0.05 s", "wall_time": 900.0, "thickness_error": 0.02,
               "orientation_tv": 0.1}
    rows = study.study_rows([setting])
    assert [(r["case"], r["n"], r["seconds"], r["error"]) for r in rows] == [
        ("thickness", 13, 900.0, 0.02), ("orientation", 13, 900.0, 0.1)]
    assert {r["study"] for r in rows} == {study.STUDY} and {r["method"] for r in rows} == {"time step"}


def test_report_only_tables_the_finished_runs_of_the_sweeps_whose_reference_is_done(tmp_path):
    def finished(slug, seed, thickness):
        folder = tmp_path / "runs" / f"{slug}_seed{seed}"
        folder.mkdir(parents=True)
        hist = {"edges": [-90.0, 0.0, 90.0], "counts": [seed + 1, 2], "time": 60.0}
        (folder / "summary.json").write_text(json.dumps({
            "time": [0.0, 59.9, 60.05], "thickness": [180.0, thickness, thickness + 1.0], "wall_time": 100.0 + seed,
            "steps": 600, "converged_steps": 590, "orientation_hist": {"30": hist, "60": hist}}))

    for seed, t in enumerate((170.0, 172.0)):
        finished("13x25_dt0.1", seed, t)
        finished("17x33_dt0.1", seed, t - 5.0)
    finished("9x17_dt0.1", 0, 150.0)  # one seed only: left out
    runs, rows = study.lamellipodium_study(tmp_path, report_only=True)
    assert [(r["sweep"], r["setting"]) for r in rows] == [("resolution", "13 x 25, dt 0.1 s"),
                                                         ("resolution", "17 x 33, dt 0.1 s"),
                                                         ("time step", "13 x 25, dt 0.1 s")]
    assert rows[0]["thickness_diff"] == pytest.approx(5.0) and runs[0]["time"] == 60.05
    # the time-step sweep's reference (dt 0.05 s) has not run: the measures, but no comparison
    assert rows[2]["thickness_mean"] == pytest.approx(172.0) and np.isnan(rows[2]["thickness_diff"])
    assert not rows[2]["reference"] and np.isnan(rows[2]["orientation_tv"])
    assert "the reference has not finished" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "accuracy.png").exists() and "13 x 25" in (tmp_path / "table.md").read_text()


def _running(pid: int) -> bool:
    """Whether ``pid`` is alive and not a zombie (Linux /proc)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process states from /proc")
def test_a_worker_leaves_when_the_study_that_started_it_is_killed():
    """The study's pool workers watch their parent: a SIGKILLed study leaves no worker taking the next run."""
    import signal
    import time

    worker = (f"import os, sys, time; sys.path.insert(0, {str(ROOT / 'experiments')!r}); "
              "import lamellipodium_accuracy as s; s.exit_with_parent(os.getppid(), poll=0.1); time.sleep(60)")
    study_process = (f"import subprocess, sys, time; w = subprocess.Popen([sys.executable, '-c', {worker!r}]); "
                     "print(w.pid, flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", study_process], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    time.sleep(1.0)
    assert _running(child)  # alive while its parent is
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10.0
    while _running(child) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _running(child)


def test_a_run_stopped_between_its_end_and_its_measures_is_measured_when_read_back(tmp_path, monkeypatch):
    """run_scene writes summary.json at the end of a run; a study stopped before it added the measures (the
    lists) must not read that file as done: reading it back measures the run and writes them."""
    setting = study.Setting("resolution", 7, 13, 0.1)
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "summary.json").write_text(json.dumps({"time": 0.3, "wall_time": 1.0, "steps": 3}))
    calls = []

    def measured(out, states, behind):
        calls.append(out)
        return {"time": [0.0, 0.3], "thickness": [160.0, 161.0],
                "orientation_hist": {"0.3": {"edges": [0.0, 1.0], "counts": [2]}}}

    import lamellipodium
    monkeypatch.setattr(lamellipodium, "measure", measured)
    monkeypatch.setattr(lamellipodium, "filament_states", lambda out: [])
    row = study.run_one(setting, 0, 0.3, str(folder))
    assert calls == [folder] and row["thickness"] == 161.0 and row["time"] == 0.3
    assert json.loads((folder / "summary.json").read_text())["thickness"] == [160.0, 161.0]
    assert study.run_one(setting, 0, 0.3, str(folder))["thickness"] == 161.0 and len(calls) == 1  # now done
