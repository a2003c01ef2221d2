"""A lamellipodial frontal piece (paper section 5, Fig. 8): membrane and actin filaments together.

    python experiments/lamellipodium.py --out DIR [--duration SECONDS] [--seed N] [--resume | --overwrite]
                                        [--scene FILE] [--behind NM] [--no-progress] [--threads 1]

The run folder gets everything ``torchmembrane run`` writes (records.jsonl, TensorBoard
scalars, checkpoints, meshes, figures/) and, from this script,

    summary.json             the run summary plus, per recorded step, the lists ``time`` (s),
                             ``thickness`` (nm, the distance between the dorsal and the ventral sheet
                             ``--behind`` nm behind the front), ``front`` (nm, y of the leading edge),
                             ``protrusion_speed`` (nm/s, of the front, between steps), ``leading_edge_curvature``
                             (1/nm, the mean k2 along the edge), ``n_tethered``, ``n_untethered``,
                             ``n_capped``; ``orientation_hist`` ({time: {"edges", "counts", "time"}}: the angle in
                             the (x, y) plane between an uncapped filament and +y, within 100 nm of the front;
                             at 60 and 120 s when the run reaches them, else at its middle and its end; "time"
                             is the recorded step's, the nearest: a sub-stepped step shifts the later ones);
                             ``wall_time`` (s)
    figures/series.png       each series against time
    figures/fig8.png         snapshots at t = 0, the middle and the end (60 and 120 s for the full run): the
                             membrane with the IRSp53 band coloured, filaments as segments, tethered ends marked
    figures/orientation.png  the orientation histograms
    meshes/fig8_*.ply        the snapshots with the filaments as thin cylinders (trimesh)
    tensorboard/             also the orientation histograms (add_histogram) and the series
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh

from torchmembrane.config import SceneError
from torchmembrane.filaments import CAPPED, TETHERED
from torchmembrane.filaments.measure import edge_curvature, front_position, orientation_histogram, thickness
from torchmembrane.io.checkpoint import write_json_atomic
from torchmembrane.io.render import membrane_at, render
from torchmembrane.io.trajectory import read_steps
from torchmembrane.runtime import keep_freed_memory
from torchmembrane.simulation.runner import RunFolderError, exit_code, run_scene
from torchmembrane.simulation.scene import Scene, load_scene

SCENE = Path(__file__).resolve().parent / "scenes" / "lamellipodium.toml"
SEGMENT = 60.0  # nm of each filament drawn behind its barbed end
BAND_COLOR = [150, 90, 40, 255]  # brown: the IRSp53 cluster, as in Fig. 8
MEMBRANE_COLOR = [200, 200, 200, 255]


def scene_from_args(args) -> Scene:
    data = load_scene(args.scene).to_dict()
    if args.duration is not None:
        data["time"]["t_end"] = args.duration
    if args.seed is not None:
        data["seed"] = args.seed
    return Scene.from_dict(data)


def filament_states(out: Path) -> list[dict]:
    """Per recorded step: time and the filament buffers (from trajectory/step_*.pt)."""
    return [{"time": s["time"], **s["processes"]["filaments"]} for s in read_steps(out)]


def requested_times(times: list[float]) -> list[float]:
    """The times the histograms and snapshots are for: 60 and 120 s if reached, else the middle and the end."""
    end = times[-1]
    wanted = [t for t in (60.0, 120.0) if t <= end + 1e-9]
    return wanted if len(wanted) == 2 else [end / 2, end]


def snapshot_times(times: list[float]) -> list[float]:
    """The recorded times nearest the requested ones (a sub-stepped step shifts the later steps off the dt grid)."""
    return [min(times, key=lambda t: abs(t - w)) for w in requested_times(times)]


def measure(out: Path, states: list[dict], behind: float) -> dict:
    """The lists of summary.json (see the module docstring) from the run folder and its filament states."""
    series = {k: [] for k in ("time", "front", "thickness", "leading_edge_curvature", "n_tethered",
                              "n_untethered", "n_capped")}
    for index, state in enumerate(states):
        membrane = membrane_at(out, index)
        status = state["status"].long()
        series["time"].append(float(state["time"]))
        series["front"].append(front_position(membrane))
        series["thickness"].append(thickness(membrane, behind))
        series["leading_edge_curvature"].append(edge_curvature(membrane))
        series["n_tethered"].append(int((status == TETHERED).sum()))
        series["n_capped"].append(int((status == CAPPED).sum()))
        series["n_untethered"].append(len(status) - series["n_tethered"][-1] - series["n_capped"][-1])
    t, y = np.array(series["time"]), np.array(series["front"])
    series["protrusion_speed"] = [0.0] + (np.diff(y) / np.maximum(np.diff(t), 1e-12)).tolist()
    hist = {}  # keyed by the requested time; "time" is the recorded step's
    for want, when in zip(requested_times(series["time"]), snapshot_times(series["time"])):
        state = states[series["time"].index(when)]
        hist[f"{want:g}"] = {**orientation_histogram(state["directions"], state["ends"], state["status"] != CAPPED,
                                                     series["front"][series["time"].index(when)]), "time": when}
    series["orientation_hist"] = hist
    series["thickness_behind"] = behind
    return series


def plot_series(out: Path, series: dict) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 7), constrained_layout=True)
    axes = fig.subplots(2, 3)
    t = series["time"]
    panels = [("thickness", f"thickness {series['thickness_behind']:g} nm behind the front (nm)"),
              ("front", "front position y (nm)"), ("protrusion_speed", "protrusion speed (nm/s)"),
              ("leading_edge_curvature", "leading-edge curvature k2 (1/nm)"), (None, "filaments"), (None, None)]
    for ax, (key, label) in zip(axes.flat, panels):
        if label is None:
            ax.axis("off")
            continue
        if key is None:
            for name, color in (("n_tethered", "tab:green"), ("n_untethered", "tab:gray"), ("n_capped", "k")):
                ax.plot(t, series[name], color=color, label=name[2:])
            ax.legend(frameon=False)
        else:
            ax.plot(t, series[key], color="tab:blue")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    path = out / "figures" / "series.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def plot_orientations(out: Path, hist: dict) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), constrained_layout=True)
    ax = fig.subplots()
    for when, h in hist.items():
        edges = np.array(h["edges"])
        ax.step(edges[:-1], h["counts"], where="post", label=f"t = {h['time']:g} s")
    ax.set_xlabel("angle to the protrusion direction +y in the (x, y) plane (degrees)")
    ax.set_ylabel("uncapped filaments within 100 nm of the front")
    ax.set_xlim(-180, 180)
    ax.legend(frameon=False)
    path = out / "figures" / "orientation.png"
    fig.savefig(path, dpi=110)
    return path


def _band_mask(membrane, mesh_params: np.ndarray, scene: Scene) -> np.ndarray:
    edge = scene.effects.leading_edge
    centre = edge.band_centre(membrane.grid.L2)
    return np.abs(mesh_params[:, 1] - centre) <= edge.width / 2


def snapshot_meshes(out: Path, scene: Scene, series: dict, states: list[dict]) -> dict:
    """For t = 0 and the snapshot times: (membrane mesh with the band coloured, ends, starts, status)."""
    shots = {}
    for when in [series["time"][0]] + snapshot_times(series["time"]):
        index = series["time"].index(when)
        membrane = membrane_at(out, index)
        mesh = membrane.to_trimesh()
        params = membrane.vertex_params().reshape(-1, 2)
        band = _band_mask(membrane, params, scene)
        colors = np.where(band[:, None], BAND_COLOR, MEMBRANE_COLOR).astype(np.uint8)
        mesh.visual.vertex_colors = colors
        state = states[index]
        ends = state["ends"].double().numpy()
        starts = ends - SEGMENT * state["directions"].double().numpy()
        shots[when] = (mesh, ends, starts, state["status"].numpy())
    return shots


def plot_fig8(out: Path, shots: dict) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5 * len(shots), 9), constrained_layout=True)
    for col, (when, (mesh, ends, starts, status)) in enumerate(shots.items()):
        for row, view in enumerate(((20, -65), (0, 0))):  # a perspective, and the profile seen along x
            ax = fig.add_subplot(2, len(shots), row * len(shots) + col + 1, projection="3d")
            faces = mesh.vertices[mesh.faces]
            face_colors = mesh.visual.vertex_colors[mesh.faces[:, 0]] / 255.0
            from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

            ax.add_collection3d(Poly3DCollection(faces, facecolors=face_colors, edgecolors="none", alpha=0.35))
            colors = np.where(status[:, None] == CAPPED, [0.95, 0.95, 0.95, 1.0], [0.8, 0.1, 0.1, 1.0])
            ax.add_collection3d(Line3DCollection(np.stack([starts, ends], 1), colors=colors, linewidths=0.8))
            tethered = status == TETHERED
            ax.scatter(*ends[tethered].T, color="tab:green", s=6, depthshade=False, label="tethered ends")
            lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
            centre, span = (lo + hi) / 2, float((hi - lo).max()) / 2
            for axis, c in zip("xyz", centre):
                getattr(ax, f"set_{axis}lim")(c - span, c + span)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(*view)
            ax.set_ylabel("y (nm)")
            ax.set_zlabel("z (nm)")
            if row == 0:
                ax.set_xlabel("x (nm)")
            else:  # seen along x: the profile
                ax.set_xticks([])
            if row == 0:
                ax.set_title(f"t = {when:g} s: {int(tethered.sum())} tethered, {int((status == CAPPED).sum())} "
                             f"capped of {len(status)}")
    path = out / "figures" / "fig8.png"
    fig.savefig(path, dpi=100)
    return path


def save_meshes(out: Path, shots: dict) -> list[Path]:
    """meshes/fig8_t*.ply: the membrane and the filaments as thin cylinders, one mesh each (trimesh)."""
    paths = []
    for when, (mesh, ends, starts, status) in shots.items():
        parts = [mesh]
        for a, b, s in zip(starts, ends, status):
            rod = trimesh.creation.cylinder(radius=2.0, segment=np.stack([a, b]), sections=6)
            rod.visual.vertex_colors = [240, 240, 240, 255] if s == CAPPED else [200, 30, 30, 255]
            parts.append(rod)
        path = out / "meshes" / f"fig8_t{when:g}.ply"
        path.parent.mkdir(parents=True, exist_ok=True)
        trimesh.util.concatenate(parts).export(path)
        paths.append(path)
    return paths


def write_tensorboard(out: Path, series: dict, states: list[dict]) -> None:
    """Orientation histograms of the uncapped filaments at every step and the measured series."""
    from torch.utils.tensorboard import SummaryWriter

    from torchmembrane.filaments import orientation_angles

    writer = SummaryWriter(str(out / "tensorboard" / "lamellipodium"))
    try:
        for step, state in enumerate(states):
            angles = orientation_angles(state["directions"])
            keep = (state["status"] != CAPPED) & torch.isfinite(angles)
            if bool(keep.any()):
                writer.add_histogram("filaments/orientation_deg", angles[keep], step)
            for key in ("thickness", "front", "protrusion_speed", "leading_edge_curvature", "n_tethered",
                        "n_untethered", "n_capped"):
                value = series[key][step]
                if math.isfinite(value):
                    writer.add_scalar(f"lamellipodium/{key}", value, step)
    finally:
        writer.close()


def simulate(scene: Scene, out: Path, *, resume: bool = False, overwrite: bool = False, progress: bool = True,
             behind: float = 150.0) -> dict:
    """Run the scene into ``out`` and write everything the module docstring lists; the summary.

    A run stopped early (``summary["stopped"]``) is returned as it is, with nothing measured.
    """
    summary = run_scene(scene, out, resume=resume, overwrite=overwrite, progress=progress)
    if summary.get("stopped"):
        return summary
    render(out)
    states = filament_states(out)  # read once: every recorded step's filament buffers
    series = measure(out, states, behind)
    summary.update(series)
    plot_series(out, series)
    plot_orientations(out, series["orientation_hist"])
    shots = snapshot_meshes(out, scene, series, states)
    plot_fig8(out, shots)
    save_meshes(out, shots)
    write_tensorboard(out, series, states)
    write_json_atomic(out / "summary.json", summary)
    return summary


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--duration", type=float, help="simulated seconds (default the scene's 120)")
    parser.add_argument("--seed", type=int, help="the run's seed (default the scene's)")
    parser.add_argument("--behind", type=float, default=150.0, help="where the thickness is measured, nm behind the "
                                                                    "front (default 150)")
    again = parser.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue from the newest checkpoint in --out")
    again.add_argument("--overwrite", action="store_true", help="replace the run that --out holds")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.behind <= 0:
        parser.error(f"--behind must be > 0 nm, got {args.behind}")
    scene = scene_from_args(args)
    if scene.filaments is None or "leading_edge" not in scene.effects.active:
        raise SceneError("filaments", "the lamellipodium needs [filaments] and [effects.leading_edge]")
    previous = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    keep_freed_memory()  # torchmembrane.runtime: every step reuses the last one's memory
    try:
        summary = simulate(scene, args.out, resume=args.resume, overwrite=args.overwrite,
                           progress=not args.no_progress, behind=args.behind)
        if summary.get("stopped"):
            print(f"stopped at step {summary['step']}; rerun with --resume to continue", file=sys.stderr)
            return summary
    finally:
        torch.set_num_threads(previous)
    last = {k: (summary[k][-1] if isinstance(summary.get(k), list) and summary[k] else summary.get(k))
            for k in ("time", "thickness", "front", "n_tethered", "n_untethered", "n_capped", "wall_time")}
    print(json.dumps(last, indent=2))
    return summary



if __name__ == "__main__":
    try:
        result = main()
    except (SceneError, RunFolderError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    if result.get("unconverged_steps"):
        print(f"error: {len(result['unconverged_steps'])} steps did not converge (records.jsonl has each reason)",
              file=sys.stderr)
    sys.exit(exit_code(result))
