"""The torchmembrane command line: run, describe, render, export.

    torchmembrane run SCENE --out DIR [--resume] [--device cpu|cuda]
    torchmembrane describe SCENE
    torchmembrane render DIR
    torchmembrane export DIR --format ply|obj|stl
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _describe(scene_path: str) -> int:
    import torch

    from .simulation.build import build
    from .simulation.scene import load_scene

    scene = load_scene(scene_path)
    run = build(scene)
    mem, problem = run.membrane, run.problem
    m = scene.membrane
    print(f"scene {scene.name!r} ({scene_path})")
    print(f"  membrane: n1 = {m.n1}, n2 = {m.n2}, x_max = {m.x_max} nm, L2 = {m.L2} nm, rule = {m.rule}, q = {m.q}")
    unknowns = mem.grid.num_control * (1 if scene.solver.coordinates == "normal" else 3)
    print(f"  sizes: {mem.grid.num_control} control points ({unknowns} unknowns, {scene.solver.coordinates}), "
          f"{mem.num_points} quadrature points, {len(scene.obstacles)} obstacles "
          f"({sum(o.tethered for o in scene.obstacles)} tethered)")
    print(f"  inputs computed: {', '.join(sorted(problem.requires)) or 'geometry only'}")
    print(f"  processes: {', '.join(p.name for p in run.processes) or 'none'}")
    with torch.no_grad():
        problem.start_solve()
        problem.freeze()
        start = time.perf_counter()
        geo = mem()
        t_geo = time.perf_counter() - start
        inputs = problem.inputs(geo)
        print(f"  {'term':12s} {'value (pN nm)':>16s} {'time (ms)':>10s}")
        print(f"  {'geometry':12s} {'':>16s} {1e3 * t_geo:10.2f}")
        for name, term in problem.energy.terms.items():
            start = time.perf_counter()
            value = term(inputs)
            print(f"  {name:12s} {float(value):16.6g} {1e3 * (time.perf_counter() - start):10.2f}   {term!r}")
    if scene.time is not None:
        print(f"  time: dt = {scene.time.dt} s, t_end = {scene.time.t_end} s, "
              f"{int(round(scene.time.t_end / scene.time.dt))} steps")
    return 0


def _export(folder: str, fmt: str) -> int:
    import trimesh

    folder = Path(folder)
    meshes = sorted((folder / "meshes").glob("step_*.ply"))
    if not meshes:
        print(f"no meshes in {folder / 'meshes'}", file=sys.stderr)
        return 1
    target = folder / "export"
    target.mkdir(exist_ok=True)
    for path in meshes:
        trimesh.load(path, process=False).export(target / f"{path.stem}.{fmt}")
    print(f"wrote {len(meshes)} {fmt} files to {target}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchmembrane", description="Cell membranes pushed and held by the cytoskeleton.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run a scene into a run folder")
    p.add_argument("scene")
    p.add_argument("--out", required=True)
    p.add_argument("--resume", action="store_true", help="continue from the newest valid checkpoint")
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--threads", type=int, default=1,
                   help="CPU threads of torch (default 1: faster than 2 for the shipped scenes, see README)")
    p = sub.add_parser("describe", help="print the active terms, sizes and the cost of each term")
    p.add_argument("scene")
    p = sub.add_parser("render", help="figures from a run folder")
    p.add_argument("folder")
    p = sub.add_parser("export", help="convert a run folder's meshes")
    p.add_argument("folder")
    p.add_argument("--format", choices=("ply", "obj", "stl"), default="ply")
    args = parser.parse_args(argv)
    if getattr(args, "threads", 1) < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")

    from .simulation.scene import SceneError

    try:
        if args.command == "run":
            import json

            import torch

            from .io.render import render
            from .simulation.runner import run_scene
            from .simulation.scene import load_scene

            scene = load_scene(args.scene)  # validated before anything is written
            torch.set_num_threads(args.threads)
            summary = run_scene(scene, args.out, resume=args.resume, device=args.device, progress=not args.no_progress)
            if not summary.get("stopped"):
                render(args.out)
            print(json.dumps(summary, indent=2))
            return 0
        if args.command == "describe":
            return _describe(args.scene)
        if args.command == "render":
            from .io.render import render

            for path in render(args.folder):
                print(path)
            return 0
        return _export(args.folder, args.format)
    except SceneError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
