"""Sweep throughput: runs per minute of the minimal scene on a LocalCluster of 1 and of 2 workers.

    python benchmarks/bench_sweep.py [--runs 8] [--t-end 0.3] [--workers 1 2] [--threads 1] [--quick]

The minimal scene (experiments/scenes/minimal.toml) as shipped but shortened to ``--t-end``
(the relaxation and t_end / dt steps, figures drawn as the scene asks), ``--runs`` seeds of it
(seeds change nothing in this scene, so every run does the same work).  For each worker count, one
after the other in this run: a new LocalCluster (processes, one thread each), the sweep into a new
folder (execute, the code path of ``torchmembrane sweep``), and where the time went:

* task: one run's task on its worker (run_scene and the figures), mean over the runs;
* run_scene: the run without its figures (build, steps, writers: records, TensorBoard, meshes,
  checkpoints, the trajectory);
* steps: the run's own solver time (summary.json ``wall_time``, the sum of its steps);
* idle: worker-seconds not spent in a task, per run: (workers x sweep - sum of tasks) / runs, which
  holds the worker's import of torch and torchmembrane before its first task, Dask's scheduling
  and the tail where one worker waits for the last run.

Then one ``torchmembrane run`` of the same scene as a subprocess: what a shell loop over runs would
pay per run (interpreter, imports) beyond the task.  ``--threads`` is accepted for run_all.py; each
worker runs torch on one thread.  ``--quick``: a 9 x 9 grid, q = 2, t_end = 0.1, 2 runs (for the tests).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "experiments" / "scenes" / "minimal.toml"


def _scene_file(t_end: float, quick: bool, folder: Path) -> Path:
    """The shipped minimal scene with t_end (and, quick, the toy grid) replaced, written into ``folder``."""
    text = SCENE.read_text()
    for key, value in {"t_end": t_end, **({"n1": 9, "n2": 9, "q": 2} if quick else {})}.items():
        text, count = re.subn(rf"^{key} = [^\n#]*", f"{key} = {value}", text, flags=re.M)
        assert count == 1, key
    path = folder / "scene.toml"
    path.write_text(text)
    return path


def _sweep(scene: Path, runs: int, workers: int, folder: Path) -> dict:
    from torchmembrane.sweep.execute import connect, execute
    from torchmembrane.sweep.plan import plan_sweep

    plan = plan_sweep(scene, seeds=runs)
    start = time.perf_counter()
    with connect(workers=workers) as client:
        client.wait_for_workers(workers)
        started = time.perf_counter()
        outcomes = execute(plan, folder, client)
        ended = time.perf_counter()
    assert all(o.status == "done" for o in outcomes.values()), [o.error for o in outcomes.values()]
    tasks = [o.wall_time for o in outcomes.values()]
    steps = [o.summary["wall_time"] for o in outcomes.values()]
    runs_ = [o.summary["wall_time_this_session"] for o in outcomes.values()]
    sweep = ended - started
    return {"workers": workers, "runs": runs, "cluster": started - start, "sweep": sweep,
            "per_minute": 60.0 * runs / sweep, "task": sum(tasks) / runs, "run": sum(runs_) / runs, "steps": sum(steps) / runs,
            "idle": (workers * sweep - sum(tasks)) / runs}


def _cli_run(scene: Path, folder: Path) -> tuple[float, float]:
    """(wall time of a ``torchmembrane run`` subprocess, its run_scene time) for the scene file."""
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "torchmembrane", "run", str(scene), "--out", str(folder / "run"),
                           "--no-progress"], capture_output=True, text=True, check=True, cwd=ROOT)
    return time.perf_counter() - start, json.loads(proc.stdout)["wall_time_this_session"]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--t-end", type=float, default=0.3)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.runs, args.t_end = 2, 0.1
    from torchmembrane.simulation.scene import load_scene

    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    path = _scene_file(args.t_end, args.quick, tmp)
    scene = load_scene(path)
    m = scene.membrane
    print(f"# Sweep throughput ({datetime.date.today()}, {os.cpu_count()} cores, minimal scene shortened to "
          f"t_end = {args.t_end:g} s: {m.n1} x {m.n2}, q = {m.q}, {int(round(args.t_end / scene.time.dt))} steps "
          f"and the relaxation, figures on; {args.runs} runs per sweep, LocalCluster, one thread per worker)")
    print()
    print("| workers | runs | cluster start (s) | sweep (s) | runs / minute | speed-up | task / run (s) | "
          "run_scene / run (s) | steps / run (s) | idle worker-s / run |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    try:
        for workers in args.workers:
            row = _sweep(path, args.runs, workers, tmp / f"w{workers}")
            rows.append(row)
            print(f"| {workers} | {row['runs']} | {row['cluster']:.1f} | {row['sweep']:.1f} | "
                  f"{row['per_minute']:.1f} | {row['per_minute'] / rows[0]['per_minute']:.2f} | {row['task']:.2f} | "
                  f"{row['run']:.2f} | {row['steps']:.2f} | {row['idle']:.2f} |", flush=True)
        total, inside = _cli_run(path, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(f"One `torchmembrane run` of the same scene as a subprocess: {total:.1f} s, of which run_scene "
          f"{inside:.1f} s; the rest ({total - inside:.1f} s: the interpreter, the imports of torch and "
          f"torchmembrane, the figures) is what a shell loop pays per run and a sweep's worker pays once.")


if __name__ == "__main__":
    main()
