"""Sweeps on Dask distributed: keys and values, bad input, the index, a killed worker, a stopped sweep.

Every sweep here runs on a real LocalCluster (processes, loopback) with the real run path; the
reference runs are ``run_scene`` in this process on one thread, compared bitwise.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

import torchmembrane as tm
from torchmembrane.cli import main
from torchmembrane.io.checkpoint import list_checkpoints
from torchmembrane.io.records import read_records
from torchmembrane.sweep import SweepError, parse_vary, plan_sweep, read_index, summary_numbers
from torchmembrane.sweep.execute import task_key
from torchmembrane.sweep.plan import folder_name

from test_resume import CLI, assert_same, small_scene_toml

pytest.importorskip("distributed")

PLUGIN = '''
"""A plugin effect with no energy term that fails at build when asked: a run that fails at run time."""
from torchmembrane.config import Config, Flag
from torchmembrane.effects import Effect, register_effect


class FailConfig(Config):
    fail: Flag = False


@register_effect
class FailAtBuild(Effect):
    name, Config = "sweep_fail", FailConfig

    def build(self, context):
        if self.config.fail:
            raise ValueError("asked to fail (effects.sweep_fail.fail = true)")
        return {}
'''


def scene_file(folder: Path, plugin: bool = False, **overrides) -> Path:
    """The minimal scene on 9 x 9, q = 2, a checkpoint every step, no figures; optionally with the plugin."""
    folder.mkdir(parents=True, exist_ok=True)
    path = small_scene_toml(folder, **{"t_end": 0.2, "figures": "false", **overrides})
    if plugin:
        (folder / "sweep_fail.py").write_text(PLUGIN)
        path.write_text('plugins = ["sweep_fail.py"]\n' + path.read_text() + "\n[effects.sweep_fail]\nfail = false\n")
    return path


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serial_run(run, folder: Path) -> dict:
    """The planned run made alone in this process, on one thread like a sweep's worker."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return tm.run_scene(tm.Scene.from_dict(run.scene), folder, progress=False)
    finally:
        torch.set_num_threads(threads)


def assert_same_run(a: Path, b: Path) -> None:
    """Two run folders with bitwise equal final states and summaries (wall times aside)."""
    assert_same(torch.load(a / "final_state.pt"), torch.load(b / "final_state.pt"), str(a))
    keep = lambda s: {k: v for k, v in s.items() if not k.startswith("wall_time")}  # noqa: E731
    assert keep(json.loads((a / "summary.json").read_text())) == keep(json.loads((b / "summary.json").read_text()))


def committed_step(folder: Path) -> int:
    """The newest checkpoint of a run folder whose checksum is written, -1 if none."""
    steps = [s for s, p in list_checkpoints(folder / "checkpoints") if p.with_name(p.name + ".sha256").exists()]
    return max(steps, default=-1)


# ---------------------------------------------------------------------- keys, values, plan
def test_values_are_toml_values_and_bare_words_are_strings():
    assert parse_vary("effects.bending.mu_bend=60, 82.5,1e-3").values == (60, 82.5, 1e-3)
    assert parse_vary("solver.method=newton,\"lbfgs\"").values == ("newton", "lbfgs")
    assert parse_vary("obstacles[0].position=[0, 0, -5],[1.5, 2, 3]").values == ([0, 0, -5], [1.5, 2, 3])
    assert parse_vary("output.figures=true,false").values == (True, False)
    for spec, message in [("time.t_end", "expected KEY=V1,V2"), ("time.t_end=", "expected KEY=V1,V2"),
                          ("time.t_end=0.1,,0.2", "an empty value"), ("time..t_end=1", "not a dotted scene key"),
                          ("time.t_end=0.1,0.1", "given twice"), ("time.t_end=[1,", "not a TOML value")]:
        with pytest.raises(SweepError, match=message):
            parse_vary(spec)


def test_the_plan_is_the_product_with_seeds_from_the_scenes_own(tmp_path):
    scene = scene_file(tmp_path, seed=5)
    plan = plan_sweep(scene, ["time.t_end=0.1,0.2", "solver.max_outer=5,7,9"], seeds=2)
    assert plan.keys == ["time.t_end", "solver.max_outer", "seed"]
    assert [(r.values["time.t_end"], r.values["solver.max_outer"], r.seed) for r in plan.runs] == [
        (t, m, s) for t in (0.1, 0.2) for m in (5, 7, 9) for s in (5, 6)]
    assert plan.runs[0].name == "time.t_end=0.1__solver.max_outer=5__seed=5"
    for run in plan.runs:  # each run's scene is the base scene with its own values, validated
        assert run.scene["time"]["t_end"] == run.values["time.t_end"] and run.scene["seed"] == run.seed
        assert tm.Scene.from_dict(run.scene).solver.max_outer == run.values["solver.max_outer"]
    assert folder_name({"obstacles[0].position": [0.0, 1.0, -5.0], "solver.method": "a b"}, 0) == \
        "obstacles_0_.position=_0.0_1.0_-5.0___solver.method=a_b__seed=0"
    assert [r.seed for r in plan_sweep(scene, ["seed=3,9"]).runs] == [3, 9]


# ---------------------------------------------------------------------- bad input: exit 2, nothing started
@pytest.mark.parametrize("args, message", [
    (["--vary", "effects.bending.mu_bnd=60"],
     "error: --vary effects.bending.mu_bnd=60: effects.bending.mu_bnd: unknown key; did you mean 'mu_bend'?"),
    (["--vary", "time.t_end=0.2", "--vary", "effects.bending.mu_bend=60,-1"],
     "error: --vary effects.bending.mu_bend=-1: effects.bending.mu_bend: must be > 0, got -1"),
    (["--vary", "solver.method=newton,bfgs"], "error: --vary solver.method='bfgs': solver.method: must be one of"),
    (["--vary", "effects.tether.f_max=1,2"], "error: --vary effects.tether.f_max: the scene has no effects.tether"),
    (["--vary", "time=1"], "error: --vary time: is a table; vary one of its keys (dt, refine_events, t_end)"),
    (["--vary", "seed=1,2", "--seeds", "3"], "error: --vary seed=... and --seeds N > 1 do not mix"),
    (["--vary", "time.t_end=0.2", "--scheduler", "tcp://127.0.0.1:PORT", "--connect-timeout", "2"],
     "error: --scheduler tcp://127.0.0.1:PORT: cannot reach a Dask scheduler there"),
])
def test_bad_input_exits_2_names_the_problem_and_writes_nothing(tmp_path, capsys, args, message):
    port = str(closed_port())
    scene = scene_file(tmp_path / "scene")
    out = tmp_path / "sweep"
    code = main(["sweep", str(scene), *[a.replace("PORT", port) for a in args], "--out", str(out), "--no-progress"])
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    assert message.replace("PORT", port) in captured.err, captured.err
    assert "Traceback" not in captured.err
    assert not out.exists()


def test_a_folder_holding_another_scenes_run_is_refused_before_anything_runs(tmp_path, capsys):
    scene = scene_file(tmp_path / "scene")
    plan = plan_sweep(scene, ["time.t_end=0.1,0.2"])
    other = tm.Scene.from_dict({**plan.runs[0].scene, "time": {**plan.runs[0].scene["time"], "dt": 0.05}})
    tm.run_scene(other, tmp_path / "sweep" / plan.runs[0].name, progress=False)
    code = main(["sweep", str(scene), "--vary", "time.t_end=0.1,0.2", "--out", str(tmp_path / "sweep"),
                 "--scheduler", f"tcp://127.0.0.1:{closed_port()}"])
    err = capsys.readouterr().err
    assert code == 2 and "holds a run of another scene (it differs in time.dt: 0.05 -> 0.1)" in err, err
    assert sorted(p.name for p in (tmp_path / "sweep").iterdir()) == [plan.runs[0].name]  # nothing added


# ---------------------------------------------------------------------- the index
def test_the_index_has_a_row_per_run_with_its_summary_and_failures_do_not_stop_the_sweep(tmp_path, capsys):
    scene = scene_file(tmp_path / "scene", plugin=True)
    out = tmp_path / "sweep"
    code = main(["sweep", str(scene), "--vary", "effects.sweep_fail.fail=false,true", "--vary", "time.t_end=0.1,0.2",
                 "--out", str(out), "--workers", "2", "--no-progress"])
    captured = capsys.readouterr()
    assert code == 1, captured.err  # a run failed
    result = json.loads(captured.out)
    assert (result["runs"], result["done"], result["failed"], result["pending"]) == (4, 2, 2, 0)
    assert "dashboard: http://127.0.0.1:" in captured.err
    assert "error: run effects.sweep_fail.fail=true__time.t_end=0.1__seed=0 failed: ValueError: asked to fail" \
        in captured.err
    index = read_index(out)
    assert list(index.columns[:3]) == ["effects.sweep_fail.fail", "time.t_end", "seed"]
    assert list(index.columns[3:4]) == ["status"] and list(index.columns[-3:]) == ["wall_time", "error", "folder"]
    assert list(index["effects.sweep_fail.fail"]) == [False, False, True, True]
    assert list(index["time.t_end"]) == [0.1, 0.2, 0.1, 0.2] and list(index["seed"]) == [0, 0, 0, 0]
    assert list(index["status"]) == ["done", "done", "failed", "failed"]
    for row in index.to_dict("records"):
        folder = out / row["folder"]
        if row["status"] == "done":
            summary = json.loads((folder / "summary.json").read_text())
            numbers = summary_numbers(summary)
            assert numbers and all(row[k] == v for k, v in numbers.items()), row  # bitwise, as read back
            assert row["wall_time"] == summary["wall_time"] and row["steps"] == round(row["time.t_end"] / 0.1) + 1
            assert row["n_unconverged_steps"] == 0 and isinstance(row["error"], float)  # empty: NaN
        else:
            assert row["error"].startswith("ValueError: asked to fail") and row["wall_time"] > 0
            assert row["steps"] != row["steps"] and not (folder / "summary.json").exists()  # NaN: no summary
    assert json.loads((out / "sweep.json").read_text())["vary"] == {"effects.sweep_fail.fail": [False, True],
                                                                  "time.t_end": [0.1, 0.2]}
    assert (out / "sweep.png").stat().st_size > 10_000


# ---------------------------------------------------------------------- lose nothing
@pytest.mark.slow  # about 40 s on two cores
def test_a_killed_worker_costs_nothing_every_run_equals_the_same_run_made_alone(tmp_path):
    from distributed import Client, LocalCluster

    scene = scene_file(tmp_path / "scene", t_end=1.0)
    plan = plan_sweep(scene, ["effects.bending.mu_bend=60,82,100"])
    out = tmp_path / "sweep"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        pids = client.run(os.getpid)
        result = {}
        sweep = threading.Thread(target=lambda: result.update(index=tm.run_sweep(
            scene, ["effects.bending.mu_bend=60,82,100"], out=out, client=client)))
        sweep.start()
        victim = None
        deadline = time.monotonic() + 180
        while victim is None:  # a run with a checkpoint past step 1 and steps to go, and its worker
            assert sweep.is_alive() and time.monotonic() < deadline
            for run in plan.runs:
                folder = out / run.name
                if committed_step(folder) >= 2 and not (folder / "summary.json").exists():
                    busy = [w for w, keys in client.processing().items() if task_key(out, run.name) in keys]
                    if busy and len(read_records(folder)) < 8:
                        victim = run, busy[0]
                        break
            time.sleep(0.02)
        run, worker = victim
        os.kill(pids[worker], signal.SIGKILL)
        time.sleep(0.2)
        before = read_records(out / run.name)
        kept = committed_step(out / run.name)
        sweep.join(timeout=300)
        assert not sweep.is_alive()
    index = result["index"]
    assert list(index["status"]) == ["done"] * 3
    after = read_records(out / run.name)
    assert kept >= 2 and [r for r in after if r["step"] <= kept] == [r for r in before if r["step"] <= kept]  # resumed
    assert after[-1]["time"] == pytest.approx(1.0)
    for spec in plan.runs:
        serial = tmp_path / "serial" / spec.name
        serial_run(spec, serial)
        assert_same_run(out / spec.name, serial)


@pytest.mark.slow  # about 60 s on two cores (each of the two sweeps starts its cluster)
def test_a_stopped_sweep_restarts_without_recomputing_finished_runs_and_resumes_the_others(tmp_path):
    # 26 steps on the shipped 17 x 17 grid, about 0.4 s each: a run outlives the workers' 4 s of grace when the
    # cluster closes (on 9 x 9, at 0.17 s a step on an idle machine, a run stopped at its third step finished
    # within the grace, and none was left to resume)
    scene = scene_file(tmp_path / "scene", t_end=2.5, n1=17, n2=17)
    vary = ["effects.bending.mu_bend=60,70,82"]
    plan = plan_sweep(scene, vary)
    out = tmp_path / "sweep"
    command = [*CLI, "sweep", str(scene), "--vary", vary[0], "--out", str(out), "--workers", "2", "--no-progress"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    folders = [out / run.name for run in plan.runs]
    while not (any((f / "summary.json").exists() for f in folders) and any(
            committed_step(f) >= 2 and len(read_records(f)) <= 6 for f in folders)):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else ""
        time.sleep(0.02)
    first_done = {f.name for f in folders if (f / "summary.json").exists()}
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 143 and stdout == "", stderr
    assert "stopped by SIGTERM" in stderr and "continue by running the same command again" in stderr
    index = read_index(out)
    done = [f for f in folders if (f / "summary.json").exists()]
    # the index is true: done where the run finished (one may finish while the cluster shuts down)
    assert first_done <= set(index.loc[index["status"] == "done", "folder"]) <= {f.name for f in done}
    assert "pending" in set(index["status"])
    finished = {f: ((f / "summary.json").stat().st_mtime_ns, (f / "records.jsonl").read_bytes()) for f in done}
    started = {f: (committed_step(f), read_records(f)) for f in folders if f not in done and committed_step(f) >= 0}
    assert started

    again = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert again.returncode in (0, 3), again.stderr  # 3: done, with unconverged steps (17 x 17 near t = 2.5 s)
    assert json.loads(again.stdout)["done"] == len(plan.runs)
    assert list(read_index(out)["status"]) == ["done"] * len(plan.runs)
    for f, (mtime, records) in finished.items():  # not recomputed
        assert (f / "summary.json").stat().st_mtime_ns == mtime and (f / "records.jsonl").read_bytes() == records
    for f, (step, records) in started.items():  # resumed: the records up to its checkpoint kept as they were
        assert [r for r in read_records(f) if r["step"] <= step] == [r for r in records if r["step"] <= step]
    for spec in plan.runs:  # the resumed runs end as if never stopped
        if out / spec.name in started:
            serial = tmp_path / "serial" / spec.name
            serial_run(spec, serial)
            assert_same_run(out / spec.name, serial)


def test_import_torchmembrane_leaves_dask_and_pandas_until_a_sweep_asks():
    probe = ("import sys, torchmembrane as tm; a = [m in sys.modules for m in ('dask', 'distributed', 'pandas')]; "
             "f = tm.run_sweep; print(a, 'run_sweep' in tm.__all__, f.__module__, 'distributed' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[0] == "[False, False, False] True torchmembrane.sweep.run False", out.stderr
