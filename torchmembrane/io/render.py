"""Figures of a run folder: energies and solver work per step, obstacle forces, snapshots."""
from __future__ import annotations

import json
from pathlib import Path

from .figures import _figure, save_meshes
from .records import read_records
from .trajectory import membrane_at, read_trajectory, step_paths

__all__ = ["membrane_at", "read_records", "render"]


ITERATION_LABELS = {"newton": "Newton steps", "lbfgs": "L-BFGS iterations"}  # what a record's "iterations" count


def _solver_method(folder: Path) -> str | None:
    """The run's [solver] method from its scene.json, or None when the folder has none."""
    try:
        return json.loads((folder / "scene.json").read_text())["solver"]["method"]
    except (OSError, KeyError, TypeError, ValueError):
        return None


def solver_figure(records: list[dict], method: str | None = None):
    """The solver's work per time step (iterations of ``method``, line-search evaluations) and the
    extremes of the area ratio sqrt(a)/sqrt(a0), against time."""
    t = [r["time"] for r in records]
    fig = _figure(figsize=(9, 3.5))
    axes = fig.subplots(1, 2)
    axes[0].plot(t, [r["iterations"] for r in records], label=ITERATION_LABELS.get(method, "solver iterations"))
    axes[0].plot(t, [r["line_search_steps"] for r in records], label="line-search evaluations")
    axes[0].set_xlabel("time (s)")
    axes[0].set_ylabel("per time step")
    axes[0].legend(fontsize=8)
    axes[1].plot(t, [r["min_area_ratio"] for r in records], label="min sqrt(a)/sqrt(a0)")
    axes[1].plot(t, [r["max_area_ratio"] for r in records], label="max sqrt(a)/sqrt(a0)")
    axes[1].set_xlabel("time (s)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    return fig


def render(folder: Path | str, snapshots: int = 6) -> list[Path]:
    """Write figures/energies.png, figures/solver.png, figures/forces.png and figures/snapshots.png."""
    folder = Path(folder)
    records = read_records(folder)
    out = folder / "figures"
    out.mkdir(exist_ok=True)
    t = [r["time"] for r in records]
    paths = []

    fig = _figure(figsize=(6.5, 4))
    ax = fig.subplots()
    for name in records[0]["parts"]:
        ax.plot(t, [r["parts"][name] for r in records], label=name)
    ax.plot(t, [r["energy"] for r in records], "k--", label="total")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("energy (pN nm)")
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "energies.png")
    fig.savefig(paths[-1], dpi=110)

    fig = solver_figure(records, _solver_method(folder))
    paths.append(out / "solver.png")
    fig.savefig(paths[-1], dpi=110)

    if records[0]["obstacle_forces"]:
        fig = _figure(figsize=(6.5, 4))
        ax = fig.subplots()
        forces = list(zip(*[r["obstacle_forces"] for r in records]))
        for i, f in enumerate(forces):
            ax.plot(t, f, label=f"obstacle {i}")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("force on the membrane (pN)")
        ax.set_title("> 0: the obstacle pushes; < 0: its tether pulls", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        paths.append(out / "forces.png")
        fig.savefig(paths[-1], dpi=110)
    
    if step_paths(folder):
        traj = read_trajectory(folder)
        count = len(traj["time"])
        picks = sorted({round(k * (count - 1) / max(snapshots - 1, 1)) for k in range(snapshots)})
        meshes, obstacles = {}, {}
        for k in picks:
            title = f"t = {float(traj['time'][k]):.2f} s"
            meshes[title] = membrane_at(folder, k).to_trimesh()
            obstacles[title] = traj["obstacles"][k].double().numpy()
        paths.append(save_meshes(out / "snapshots.png", meshes, obstacles, ncols=3))
    return paths
