"""The paper's model problem (section 4, Fig. 6): a hairpin membrane around five tethered obstacles.

    python experiments/tethered_obstacles.py --out runs/tethered_obstacles [--t-end 3.0] [--n1 17 --n2 25 --q 4]
                                             [--dtype float64] [--grad-tol 2.5e-3] [--resume | --overwrite] [--no-progress]
                                             [--threads 1]

The central obstacle moves out at 100 nm/s for 1 s and back at 100 nm/s after.  The run
folder gets everything ``torchmembrane run`` writes (records.jsonl, TensorBoard events,
checkpoints, meshes/step_*.ply, figures/) and, from this script,

    summary.json       the run summary plus the Fig. 6 account: tip_displacement_1s (nm),
                       hausdorff_t0_t2 (nm), control_point_change_t2 (nm), rupture_time (s),
                       hausdorff_t0_final (nm), wall_time (s); the median surface distances
                       median_distance_t0_t2 and median_distance_t0_final (nm) beside the
                       Hausdorff (largest) ones
    figures/fig6.png   six snapshots like Fig. 6 (t = 0, 0.5, 1, 2, 2.5 s and just after the rupture), one
                       shared colour scale of H, all obstacles (bronze tethered, silver broken) and
                       beside each the y-z section at x = x_max/2 (dashed: at x = 0)
    figures/hysteresis.png   force on the central obstacle against its displacement
    meshes/fig6_*.ply  the six snapshots with the obstacles as small spheres (trimesh)
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh
from matplotlib.figure import Figure

from torchmembrane.io.checkpoint import write_json_atomic
from torchmembrane.io.figures import save_meshes, section
from torchmembrane.io.render import membrane_at, read_records, render
from torchmembrane.runtime import keep_freed_memory
from torchmembrane.simulation import analysis
from torchmembrane.config import SceneError
from torchmembrane.simulation.runner import RunFolderError, exit_code, run_scene
from torchmembrane.simulation.scene import Scene, load_scene

SCENE = Path(__file__).resolve().parent / "scenes" / "tethered_obstacles.toml"
CENTRAL = 0  # index of the moving obstacle in the scene
TETHERED_COLOR = [184, 115, 51, 255]  # bronze, as in the paper's figures
FREE_COLOR = [192, 192, 192, 255]  # silver


def scene_from_args(args) -> Scene:
    """The shipped scene with the command-line overrides applied."""
    data = load_scene(args.scene).to_dict()
    for key in ("n1", "n2", "q"):
        if getattr(args, key) is not None:
            data["membrane"][key] = getattr(args, key)
    if args.dtype is not None:
        data["dtype"] = args.dtype
    if args.t_end is not None:
        data["time"]["t_end"] = args.t_end
    if args.grad_tol is not None:
        data["solver"]["grad_tol"] = args.grad_tol
    return Scene.from_dict(data)


def nearest_step(times: np.ndarray, t: float) -> int:
    return int(np.argmin(np.abs(times - t)))


def snapshot_steps(records: list[dict]) -> dict[str, int]:
    """Steps of Fig. 6's panels: t = 0, 0.5, 1, 2, 2.5 s and the step after the central tether broke."""
    times = np.array([r["time"] for r in records])
    picks = {f"{label} t = {t:g} s": nearest_step(times, t)
             for label, t in zip("ABCDE", (0.0, 0.5, 1.0, 2.0, 2.5)) if t <= times[-1] + 1e-9}
    broke = analysis.rupture_times(records).get(CENTRAL)
    if broke is not None:
        k = nearest_step(times, broke)
        picks[f"F t = {times[k]:.2f} s (after rupture)"] = k
    return picks


def mesh_with_obstacles(membrane, obstacles: np.ndarray, tethered: np.ndarray, radius: float = 6.0) -> trimesh.Trimesh:
    """The membrane mesh plus a sphere per obstacle (bronze: tethered, silver: free)."""
    mesh = membrane.to_trimesh()
    mesh.visual.face_colors = [170, 170, 200, 255]
    parts = [mesh]
    for point, tied in zip(obstacles, tethered):
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=radius)
        sphere.apply_translation(point)
        sphere.visual.face_colors = TETHERED_COLOR if tied else FREE_COLOR
        parts.append(sphere)
    return trimesh.util.concatenate(parts)


def hysteresis_figure(records: list[dict], path: Path) -> Path:
    """Force on the central obstacle against its displacement: out, back with tether, after rupture."""
    t, disp, force = analysis.force_displacement(records, CENTRAL)
    broke = analysis.rupture_times(records).get(CENTRAL, np.inf)
    fig = Figure(figsize=(6.0, 4.2))
    ax = fig.subplots()
    phases = [("pushing out (t <= 1 s)", t <= 1.0 + 1e-9, "tab:red"),
              ("pulling back, tethered", (t >= 1.0 - 1e-9) & (t < broke), "tab:blue"),
              ("after the rupture", t >= broke, "tab:gray")]
    for label, mask, color in phases:
        if mask.any():
            ax.plot(disp[mask], force[mask], "o-", ms=3, color=color, label=label)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel("displacement of the central obstacle in y (nm)")
    ax.set_ylabel("force on the membrane (pN)")
    ax.set_title("> 0: the obstacle pushes the membrane; < 0: its tether pulls it", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def fig6_account(out: Path) -> dict:
    """The measured Fig. 6 account of a finished run folder (see the module docstring)."""
    records = read_records(out)
    times = np.array([r["time"] for r in records])
    m = {k: membrane_at(out, k) for k in {0, len(records) - 1}}

    def at(t):
        k = nearest_step(times, t)
        if k not in m:
            m[k] = membrane_at(out, k)
        return m[k] if abs(times[k] - t) < 1e-6 else None

    account = {"rupture_time": analysis.rupture_times(records).get(CENTRAL)}
    start, one, two = at(0.0), at(1.0), at(2.0)
    account["tip_displacement_1s"] = (analysis.tip_position(one) - analysis.tip_position(start)) if one else None
    account["obstacle_displacement_1s"] = 100.0 if one else None
    dist = analysis.surface_distances(start, two) if two else None
    account["hausdorff_t0_t2"] = float(dist.max()) if two else None
    account["median_distance_t0_t2"] = float(np.median(dist)) if two else None
    account["control_point_change_t2"] = analysis.control_point_change(start, two) if two else None
    final = m[len(records) - 1]
    dist = analysis.surface_distances(start, final)
    account["hausdorff_t0_final"] = float(dist.max())
    account["median_distance_t0_final"] = float(np.median(dist))
    account["final_time"] = float(times[-1])
    return account


def write_figures_and_meshes(out: Path) -> list[Path]:
    records = read_records(out)
    traj = torch.load(out / "trajectory.pt")
    picks = snapshot_steps(records)
    meshes, obstacles, tethered, sections, paths = {}, {}, {}, {}, []
    for title, k in picks.items():
        membrane = membrane_at(out, k)
        meshes[title] = membrane.to_trimesh()
        obstacles[title] = traj["obstacles"][k].double().numpy()  # (M, 3): all obstacles at step k
        tethered[title] = traj["tethered"][k].numpy()  # (M,)
        # (K, 3) profiles along s1 = x_max/2 (through the central obstacle) and s1 = 0 (the period's edge)
        sections[title] = {"x = x_max/2": section(membrane), "x = 0": section(membrane, 0.0)}
        path = out / "meshes" / f"fig6_{title[0]}.ply"
        mesh_with_obstacles(membrane, obstacles[title], tethered[title]).export(path)
        paths.append(path)
    paths.append(save_meshes(out / "figures" / "fig6.png", meshes, obstacles, view=(15, -20), ncols=2,
                             tethered=tethered, sections=sections, shared_scale=True, color_quantile=0.995,
                             section_title="y-z section at x = x_max/2"))
    paths.append(hysteresis_figure(records, out / "figures" / "hysteresis.png"))
    return paths


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--t-end", type=float)
    parser.add_argument("--n1", type=int)
    parser.add_argument("--n2", type=int)
    parser.add_argument("--q", type=int)
    parser.add_argument("--dtype", choices=("float32", "float64"))
    parser.add_argument("--grad-tol", type=float)
    again = parser.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    again.add_argument("--overwrite", action="store_true", help="replace the run that --out holds")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--threads", type=int, default=1,
                        help="CPU threads of torch (default 1: faster than 2 on this scene, see README)")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    scene = scene_from_args(args)
    previous = torch.get_num_threads()  # restored: main() also runs inside the tests' process
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # torchmembrane.runtime: every step reuses the last one's memory
    try:
        return _run(args, scene)
    finally:
        torch.set_num_threads(previous)


def _run(args, scene: Scene) -> dict:
    summary = run_scene(scene, args.out, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress)
    if summary.get("stopped"):
        print(f"stopped at step {summary['step']}; rerun with --resume to continue", file=sys.stderr)
        return summary
    render(args.out)
    write_figures_and_meshes(args.out)
    summary.update(fig6_account(args.out))
    write_json_atomic(args.out / "summary.json", summary)
    keys = ("tip_displacement_1s", "hausdorff_t0_t2", "median_distance_t0_t2", "control_point_change_t2",
            "rupture_time", "hausdorff_t0_final", "median_distance_t0_final", "wall_time", "min_area_ratio",
            "max_area_ratio")
    print(json.dumps({k: summary.get(k) for k in keys}, indent=2))
    return summary



if __name__ == "__main__":
    try:
        result = main()
    except (SceneError, RunFolderError) as err:  # bad input: one line on stderr, nothing written
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    if result.get("unconverged_steps"):
        print(f"error: steps {result['unconverged_steps']} did not converge (records.jsonl has each reason)",
              file=sys.stderr)
    sys.exit(exit_code(result))
