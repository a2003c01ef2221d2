"""Probe the section-4 scene: run its first steps, optionally with other weights, and print each step.

    python experiments/model_problem_probe.py [--t-end 0.3] [--area-local MU ALPHA BETA] [--mu-tan MU] [--mu-pull MU]

The model problem is not reproduced yet (issue 4); this prints what the solver does per
step (convergence, outer and L-BFGS iterations, gradient, element distortion, obstacle
forces) so the effect of a weight can be measured.  Without options it runs the shipped
scene; ``--area-local 1e-3 0.5 2.0 --mu-tan 1e-3 --mu-pull 0.01`` gives Table 1's local-area
weight with the earlier friction and tension.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import simulate
from torchmembrane.simulation.scene import Scene, load_scene

SCENE = Path(__file__).resolve().parent / "scenes" / "tethered_obstacles.toml"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--t-end", type=float, default=0.3)
    parser.add_argument("--area-local", type=float, nargs=3, metavar=("MU", "ALPHA", "BETA"))
    parser.add_argument("--mu-tan", type=float)
    parser.add_argument("--mu-pull", type=float)
    parser.add_argument("--mu-mesh", type=float)
    parser.add_argument("--reparametrize", action="store_true")
    parser.add_argument("--drop", nargs="*", default=[], help="effects to switch off, e.g. area_local tangential")
    parser.add_argument("--coordinates", choices=("normal", "control_points"))
    args = parser.parse_args(argv)
    data = load_scene(args.scene).to_dict()
    for name in args.drop:
        data["effects"].pop(name)
    if args.reparametrize:
        data["solver"]["reparametrize"] = True
    if args.coordinates:
        data["solver"]["coordinates"] = args.coordinates
    if args.area_local:
        mu, alpha, beta = args.area_local
        data["effects"]["area_local"] = {"mu_area_local": mu, "alpha": alpha, "beta": beta}
    if args.mu_tan is not None:
        data["effects"]["tangential"] = {"mu_tan": args.mu_tan}
    if args.mu_mesh is not None:
        data["effects"]["mesh"] = {"mu_mesh": args.mu_mesh}
    if args.mu_pull is not None:
        data["effects"]["pull"] = {"mu_pull": args.mu_pull}
    run = build(Scene.from_dict(data))
    start = time.perf_counter()
    for rec in simulate(run, t_end=args.t_end):  # the scene's dt, solver config and re-parametrization
        forces = ", ".join(f"{f:.2f}" for f in rec.obstacle_forces)
        print(f"t = {rec.time:.3f} s  converged {rec.converged}  outer {rec.outer_iterations}  L-BFGS {rec.iterations}  "
              f"|g| {rec.grad_norm:.1e} pN  sqrt(a)/sqrt(a0) in [{rec.min_area_ratio:.3f}, {rec.max_area_ratio:.3f}]  "
              f"forces [{forces}] pN  area {rec.area:.0f}  {rec.wall_time:.1f} s", flush=True)
    print(f"total {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
