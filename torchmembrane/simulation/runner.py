"""Run a scene into a run folder: step records, TensorBoard, meshes, checkpoints, resume.

Run folder layout (everything a later ``render``, ``export`` or notebook reads):

    scene.json            the scene as a dict (Scene.to_dict)
    records.jsonl         one StepRecord per line
    trajectory.pt         {"time": (S,), "control_points": (S, n1-1, n2+2, 3), "obstacles": (S, M, 3),
                           "tethered": (S, M)} for every step
    checkpoints/          atomic checkpoints every ``output.checkpoint_every`` steps and on SIGINT/SIGTERM
    tensorboard/          event files of the real SummaryWriter (scalars per term, meshes)
    meshes/step_XXXXXX.ply  membrane snapshots (trimesh) every ``output.mesh_every`` steps and at events
    final_state.pt        {"membrane": state_dict, "problem": state_dict, "step", "time"}
    summary.json          steps, wall time, convergence, ruptures, final energies

A checkpoint holds the membrane and problem state dicts (control points, obstacle
buffers, tether set, energy buffers), the step counter, the time, the records and
the trajectory so far, and the run's generator state; every other piece of state
(frozen shape, contact points, optimizer memory) is rebuilt at the start of each
solve from these, so a resumed run repeats an uninterrupted one exactly.
"""
from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import torch
from tqdm import tqdm

from ..io.checkpoint import load_latest_checkpoint, save_checkpoint, write_json_atomic
from .build import build
from .loop import simulate
from .scene import Scene


class _Stop(Exception):
    pass


def _snapshot(run) -> dict:
    obstacles = run.problem.obstacles
    return {
        "control_points": run.membrane.control_points.detach().cpu().clone(),
        "obstacles": obstacles.points.detach().cpu().clone() if obstacles is not None else torch.zeros(0, 3),
        "tethered": obstacles.tethered.detach().cpu().clone() if obstacles is not None else torch.zeros(0, dtype=torch.bool),
    }


def _stack(snapshots: list, times: list) -> dict:
    return {
        "time": torch.tensor(times, dtype=torch.float64),
        **{k: torch.stack([s[k] for s in snapshots]) for k in ("control_points", "obstacles", "tethered")},
    }


def run_scene(scene: Scene, out: Path | str, *, resume: bool = False, device=None, progress: bool = True,
              max_steps: int | None = None) -> dict:
    """Run ``scene`` into the folder ``out`` and return the summary dict.

    Args:
        resume: continue from the newest valid checkpoint in ``out/checkpoints``.
        device: torch device for the run (default CPU).
        progress: show a tqdm progress bar.
        max_steps: stop after this many new steps (for tests); the folder is then resumable.
    """
    out = Path(out)
    if scene.time is None:
        raise ValueError(f"scene {scene.name!r} has no [time] section, so there is nothing to run")
    scene.check_supported()
    run = build(scene, device=device)
    with torch.no_grad():
        initial_area_element = run.membrane().area_element.clone()  # the fit is deterministic: same on resume
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "scene.json", scene.to_dict())
    records, snapshots, times, step, t = [], [], [], 0, 0.0
    relax = True
    if resume:
        found = load_latest_checkpoint(out / "checkpoints")
        if found is not None:
            _, state = found
            run.membrane.load_state_dict(state["membrane"])
            run.problem.set_friction_reference()  # sizes the friction's reference buffers for the load
            run.problem.load_state_dict(state["problem"])
            run.generator.set_state(state["generator"])
            records, step, t = state["records"], state["step"], state["time"]
            traj = state["trajectory"]
            times = traj["time"].tolist()
            snapshots = [{k: traj[k][i] for k in ("control_points", "obstacles", "tethered")} for i in range(len(times))]
            relax = False
    from ..monitor import Monitor

    monitor = Monitor(out / "tensorboard", purge_step=step + 1 if not relax else None) if scene.output.tensorboard else None
    (out / "meshes").mkdir(exist_ok=True)

    def checkpoint():
        save_checkpoint(out / "checkpoints", step, {
            "membrane": run.membrane.state_dict(), "problem": run.problem.state_dict(),
            "generator": run.generator.get_state(), "records": records, "step": step, "time": t,
            "trajectory": _stack(snapshots, times) if snapshots else {},
        })

    stop = {"signal": None}

    def handler(signum, frame):
        stop["signal"] = signum

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    tcfg = scene.time
    total_steps = int(round(tcfg.t_end / tcfg.dt))
    bar = tqdm(total=total_steps, initial=min(int(round(t / tcfg.dt)), total_steps), disable=not progress,
               desc=scene.name, unit="step")
    start_wall = time.perf_counter()
    new_steps = 0
    try:
        for rec in simulate(run.problem, run.motion, t_end=tcfg.t_end, dt=tcfg.dt, settings=run.settings,
                            refine_events=tcfg.refine_events, start_step=step, start_time=t, relax=relax,
                            reference_area_element=initial_area_element, reparametrizer=run.reparametrizer):
            step, t = rec.step, rec.time
            records.append(rec.to_dict())
            snapshots.append(_snapshot(run))
            times.append(t)
            with (out / "records.jsonl").open("a") as f:
                f.write(json.dumps(rec.to_dict()) + "\n")
            if monitor is not None:
                monitor.log(rec)
            if step % scene.output.mesh_every == 0 or rec.ruptures:
                mesh = run.membrane.to_trimesh()
                mesh.export(out / "meshes" / f"step_{step:06d}.ply")
                if monitor is not None:
                    monitor.mesh("membrane", mesh, step)
            if not rec.converged:
                tqdm.write(f"step {step} (t = {t:.3f} s) did not converge: {rec.reason}")
            bar.n = min(int(round(t / tcfg.dt)), total_steps)
            bar.set_postfix(E=f"{rec.energy:.4g}", it=rec.iterations, tethers=rec.tethered)
            new_steps += 1
            if step % scene.output.checkpoint_every == 0:
                checkpoint()
            if stop["signal"] is not None:
                checkpoint()
                raise _Stop()
            if max_steps is not None and new_steps >= max_steps:
                checkpoint()
                raise _Stop()
    except _Stop:
        return {"stopped": True, "step": step, "time": t}
    except FloatingPointError as err:
        # keep the last good state: the last recorded step, checkpointed so that the run can resume
        if snapshots:
            with torch.no_grad():
                run.membrane.control_points.copy_(snapshots[-1]["control_points"].to(run.membrane.control_points))
                if run.problem.obstacles is not None:
                    run.problem.obstacles.move_to(snapshots[-1]["obstacles"].to(run.problem.obstacles.points))
                    run.problem.obstacles.tethered.copy_(snapshots[-1]["tethered"].to(run.problem.obstacles.tethered.device))
            checkpoint()
        raise FloatingPointError(f"{scene.name}: the run stopped after step {step} (t = {t:.4g} s): {err}; "
                                 f"the last good state is checkpointed in {out / 'checkpoints'}") from err
    finally:
        bar.close()
        for s, h in old.items():
            signal.signal(s, h)
        if monitor is not None:
            monitor.close()
    checkpoint()
    torch.save({"membrane": run.membrane.state_dict(), "problem": run.problem.state_dict(), "step": step, "time": t},
               out / "final_state.pt")
    torch.save(_stack(snapshots, times), out / "trajectory.pt")
    ruptures = [{"time": r["time"], "obstacle": i} for r in records for i in r["ruptures"]]
    summary = {
        "name": scene.name,
        "steps": len(records),
        "time": t,
        "wall_time": sum(r["wall_time"] for r in records),
        "wall_time_this_session": time.perf_counter() - start_wall,
        "converged_steps": sum(r["converged"] for r in records),
        "unconverged_steps": [r["step"] for r in records if not r["converged"]],
        "ruptures": ruptures,
        "final_energy": records[-1]["energy"],
        "final_parts": records[-1]["parts"],
        "min_area_ratio": min(r["min_area_ratio"] for r in records),
        "max_area_ratio": max(r["max_area_ratio"] for r in records),
    }
    write_json_atomic(out / "summary.json", summary)
    return summary
