"""Run a scene into a run folder: a loop over Simulation.step with writers, checkpoints and resume.

Run folder layout (everything a later ``render``, ``export`` or notebook reads):

    scene.json            the scene as a dict (Scene.to_dict)
    records.jsonl         one StepRecord per line, appended as the run goes
    trajectory/           the state of every step (io.trajectory) and the grid (membrane.json)
    trajectory.pt         the whole trajectory in one file (io.trajectory.read_trajectory), at the end
    checkpoints/          atomic checkpoints of the simulation state every ``output.checkpoint_every``
                          steps and on SIGINT/SIGTERM
    tensorboard/          event files of the real SummaryWriter (scalars per term, meshes)
    meshes/step_XXXXXX.ply  membrane snapshots (trimesh) every ``output.mesh_every`` steps and at events
    final_state.pt        {"state": SimulationState, "membrane": state_dict, "step", "time"}
    summary.json          steps, wall time, convergence, ruptures, final energies

A checkpoint holds the simulation state alone (simulation.state); on resume the records
after it are dropped and those steps are run again, so a resumed run repeats an
uninterrupted one exactly.
"""
from __future__ import annotations

import hashlib
import json
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import torch
from tqdm import tqdm

from ..io.checkpoint import load_latest_checkpoint, write_bytes_atomic, write_json_atomic
from ..io.records import read_records
from ..io.trajectory import read_trajectory, write_membrane_spec
from ..io.writers import CheckpointWriter, MeshWriter, RecordsWriter, TensorBoardWriter, TrajectoryWriter
from .build import build
from .loop import Simulation
from .scene import Scene
from .state import SimulationState


class _Stop(Exception):
    pass


class RunFolderError(ValueError):
    """A run folder cannot be used as asked: it holds another run, or has no checkpoint to resume."""


def exit_code(summary: dict) -> int:
    """The command line's exit code of a run's summary: 0 done, 3 unconverged steps, 128 + signal when
    stopped by one (1 when stopped otherwise), as ``torchmembrane run`` documents."""
    if summary.get("stopped"):
        return 128 + int(signal.Signals[summary["signal"]]) if summary.get("signal") else 1
    return 3 if summary.get("unconverged_steps") else 0


def scene_hash(scene: Scene | dict) -> str:
    """sha256 of the validated scene's canonical JSON (Scene.to_dict, or such a dict itself; sorted keys)."""
    data = scene if isinstance(scene, dict) else scene.to_dict()
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def _flat(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(_flat(item, f"{prefix}.{key}" if prefix else str(key)))
        return out
    if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
        out = {}
        for i, item in enumerate(value):
            out.update(_flat(item, f"{prefix}[{i}]"))
        return out
    return {prefix: value}


def scene_differences(old: dict, new: dict) -> list[str]:
    """``"path: old -> new"`` for every field where two scene dicts differ (``(absent)`` where missing)."""
    a, b = _flat(old), _flat(new)
    return [f"{key}: {a.get(key, '(absent)')!r} -> {b.get(key, '(absent)')!r}"
            for key in sorted(set(a) | set(b)) if a.get(key, "(absent)") != b.get(key, "(absent)")]


def _prepare(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse a folder that holds another run (unless ``overwrite`` clears it) or files that are not a run's."""
    if resume or not out.exists():
        return
    if not out.is_dir():
        raise RunFolderError(f"{out} is a file, not a run folder")
    if not any(out.iterdir()):
        return
    if not (out / "scene.json").exists():
        raise RunFolderError(f"{out} holds files that are not a torchmembrane run; choose another --out")
    if not overwrite:
        raise RunFolderError(f"{out} already holds a run; continue it with --resume, replace it with --overwrite, "
                             "or choose another --out")
    shutil.rmtree(out)


def _membrane_spec(scene: Scene) -> dict:
    m = scene.membrane
    return {"n1": m.n1, "n2": m.n2, "x_max": m.x_max, "L2": m.L2, "q": m.q, "rule": m.rule, "order": m.order,
            "dtype": scene.dtype}


def _resume(sim: Simulation, out: Path, scene: Scene) -> None:
    """Restore the newest valid checkpoint of the same scene and drop the records after it."""
    found = load_latest_checkpoint(out / "checkpoints")
    if found is None:
        raise RunFolderError(f"--resume: {out / 'checkpoints'} holds no valid checkpoint to resume from; "
                             "run without --resume to start afresh")
    payload = found[1]
    if payload.get("scene_hash") != scene_hash(scene):
        differences = scene_differences(payload.get("scene", {}), scene.to_dict())
        raise RunFolderError(f"--resume: the checkpoint in {out} belongs to another scene; it differs in "
                             + "; ".join(differences[:8]) + (" ..." if len(differences) > 8 else ""))
    state = SimulationState.from_dict(payload["state"])
    sim.restore(state)
    path = out / "records.jsonl"
    kept = [r for r in read_records(out) if r["step"] <= state.step] if path.exists() else []
    write_bytes_atomic(path, "".join(json.dumps(r) + "\n" for r in kept).encode(), ".records.")
    return True


def _writers(scene: Scene, run, out: Path, resumed_at: int | None):
    writers = [RecordsWriter(out), TrajectoryWriter(out)]
    monitor = None
    if scene.output.tensorboard:
        from ..monitor import Monitor

        monitor = Monitor(out / "tensorboard", purge_step=None if resumed_at is None else resumed_at + 1)
        writers.append(TensorBoardWriter(monitor, run.effects))
    writers.append(MeshWriter(out, run.membrane, scene.output.mesh_every, monitor))
    checkpoints = CheckpointWriter(out, scene.output.checkpoint_every,
                                   extra={"scene": scene.to_dict(), "scene_hash": scene_hash(scene)})
    return writers + [checkpoints], checkpoints


def summarize(scene: Scene, out: Path, wall_this_session: float) -> dict:
    """The summary dict of a finished run folder, from its records."""
    records = read_records(out)
    ruptures = [{"time": r["time"], "obstacle": e["obstacle"]} for r in records for e in r["events"]
                if e["kind"] == "rupture"]
    return {
        "name": scene.name,
        "steps": len(records),
        "time": records[-1]["time"],
        "wall_time": sum(r["wall_time"] for r in records),
        "wall_time_this_session": wall_this_session,
        "converged_steps": sum(r["converged"] for r in records),
        "unconverged_steps": [r["step"] for r in records if not r["converged"]],
        "ruptures": ruptures,
        "final_energy": records[-1]["energy"],
        "final_parts": records[-1]["parts"],
        "min_area_ratio": min(r["min_area_ratio"] for r in records),
        "max_area_ratio": max(r["max_area_ratio"] for r in records),
    }


def run_scene(scene: Scene, out: Path | str, *, resume: bool = False, overwrite: bool = False, device=None,
              progress: bool = True, max_steps: int | None = None) -> dict:
    """Run ``scene`` into the folder ``out`` and return the summary dict.

    A folder is one run: one that already holds a run is refused (RunFolderError) unless
    ``resume`` continues it (its checkpoint must belong to the same scene) or ``overwrite``
    clears it; a folder with other files is never cleared.  A run stopped by SIGINT or
    SIGTERM (or ``max_steps``) checkpoints and returns ``{"stopped": True, "signal": ...}``.

    Args:
        resume: continue from the newest valid checkpoint in ``out/checkpoints``.
        overwrite: clear a folder that holds another run first.
        device: torch device for the run (default CPU).
        progress: show a tqdm progress bar.
        max_steps: stop after this many new steps (for tests); the folder is then resumable.
    """
    out = Path(out)
    if scene.time is None:
        raise ValueError(f"scene {scene.name!r} has no [time] section, so there is nothing to run")
    _prepare(out, resume, overwrite)
    run = build(scene, device=device)
    sim = Simulation(run)
    if resume:
        _resume(sim, out, scene)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "scene.json", scene.to_dict())
    write_membrane_spec(out, _membrane_spec(scene))
    writers, checkpoints = _writers(scene, run, out, sim.step_index if resume else None)
    stop = {"signal": None}

    def handler(signum, frame):
        stop["signal"] = signum

    # only the main thread may take signals; in a worker thread (a sweep's Dask task) the process's own
    # handling applies, and a run cut short there resumes from its last checkpoint
    on_main = threading.current_thread() is threading.main_thread()
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)} if on_main else {}
    total_steps = int(round(scene.time.t_end / scene.time.dt))
    bar = tqdm(total=total_steps, initial=min(int(round(sim.time / scene.time.dt)), total_steps),
               disable=not progress, desc=scene.name, unit="step")
    start_wall, new_steps, last = time.perf_counter(), 0, sim.state()
    try:
        while not sim.done:
            rec = sim.step()
            last = sim.state()
            for writer in writers:
                writer.on_step(rec, last)
            if not rec.converged:
                tqdm.write(f"step {rec.step} (t = {rec.time:.3f} s) did not converge: {rec.reason}", file=sys.stderr)
            bar.n = min(int(round(rec.time / scene.time.dt)), total_steps)
            bar.set_postfix(E=f"{rec.energy:.4g}", it=rec.iterations)
            new_steps += 1
            if stop["signal"] is not None or (max_steps is not None and new_steps >= max_steps):
                checkpoints.save(last)
                raise _Stop()
    except _Stop:
        name = signal.Signals(stop["signal"]).name if stop["signal"] is not None else None
        return {"stopped": True, "signal": name, "step": sim.step_index, "time": sim.time}
    except FloatingPointError as err:
        # keep the last good state: the last recorded step, checkpointed so that the run can resume
        if last.relaxed:
            sim.restore(last)
            checkpoints.save(last)
        raise FloatingPointError(f"{scene.name}: the run stopped after step {last.step} (t = {last.time:.4g} s): "
                                 f"{err}; the last good state is checkpointed in {out / 'checkpoints'}") from err
    finally:
        bar.close()
        for s, h in old.items():
            signal.signal(s, h)
        for writer in writers:
            writer.close()
    checkpoints.save(last)
    torch.save({"state": last.to_dict(), "membrane": run.membrane.state_dict(), "step": last.step,
                "time": last.time}, out / "final_state.pt")
    torch.save(read_trajectory(out), out / "trajectory.pt")
    summary = summarize(scene, out, time.perf_counter() - start_wall)
    write_json_atomic(out / "summary.json", summary)
    return summary
