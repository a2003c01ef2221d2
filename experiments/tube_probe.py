"""Probe the tube case of issue 7: a point pushed into a flat sheet under tension.

    python experiments/tube_probe.py [--n 25] [--speed 5] [--z-end 150] [--mu-tan 1e-3]

A 500 x 500 nm sheet (periodic in x, n x n grid, radon7 q = 1, xyz control points with
tangential friction ``mu_tan``) under a line tension sigma = 0.02 pN/nm pulled at both
free edges, with a global area term (1e-3) and 16 tethered anchors 40 nm inside the
edges (F_max 20 pN) that keep it from lifting off.  A free obstacle under the centre
rises by ``speed`` nm per 1 s step.  A tube of radius R = sqrt(kappa / (2 sigma)) = 45 nm
should form, held by the force f0 = 2 pi sqrt(2 kappa sigma) = 11.4 pN (kappa = 82 pN nm).
Every step prints the obstacle's height and force (also over f0), the anchors' summed
force (push minus tether), the range of sqrt(a)/sqrt(a0) and whether the solve converged.
It is not a test: with these unknowns the case does not work yet (docs/hard-cases.md).
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import simulate
from torchmembrane.simulation.scene import Scene

L, SIGMA, KAPPA = 500.0, 0.02, 82.0  # nm, pN/nm, pN nm


def tube_scene(n: int, speed: float, z_end: float, mu_tan: float) -> Scene:
    anchors = [{"position": [x, y, 0.0], "tethered": True, "f_max": 20.0}
               for y in (40.0, L - 40.0) for x in np.arange(0.0, L, L / 8) + L / 16]
    pusher = {"position": [L / 2, L / 2, -2.0], "tethered": False,
              "motion": {"kind": "piecewise_velocity", "times": [0.0], "velocities": [[0.0, 0.0, speed]]}}
    return Scene.from_dict({
        "name": "tube",
        "membrane": {"n1": n, "n2": n, "x_max": L, "q": 1, "rule": "radon7", "initial": {"shape": "flat", "L2": L}},
        "effects": {"bending": {"mu_bend": KAPPA}, "area": {"mu_area": 1e-3}, "pull": {"mu_pull": SIGMA},
                    "push": {"mu_push": 1e3}, "tether": {"mu_tether": 0.5, "f_max": 20.0},
                    "rear": {"mu_rear": 100.0, "direction": [0.0, 0.0, 1.0]}, "tangential": {"mu_tan": mu_tan}},
        "obstacles": [pusher] + anchors,
        "time": {"dt": 1.0, "t_end": z_end / speed},
        "solver": {"grad_tol": 1e-3, "max_outer": 30, "max_iter": 60},
    })


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=25)
    parser.add_argument("--speed", type=float, default=5.0, help="nm per 1 s step")
    parser.add_argument("--z-end", type=float, default=150.0, help="nm")
    parser.add_argument("--mu-tan", type=float, default=1e-3, help="pN/nm^3")
    args = parser.parse_args(argv)
    scene = tube_scene(args.n, args.speed, args.z_end, args.mu_tan)
    run = build(scene)
    f0 = 2 * math.pi * math.sqrt(2 * KAPPA * SIGMA)
    print(f"f0 = {f0:.3f} pN, R = {math.sqrt(KAPPA / (2 * SIGMA)):.1f} nm", flush=True)
    lines = []
    for rec in simulate(run.problem, run.motion, t_end=scene.time.t_end, dt=1.0, settings=run.settings,
                        refine_events=False):
        line = dict(step=rec.step, converged=rec.converged, z=rec.obstacle_positions[0][2],
                    force=rec.obstacle_forces[0], anchors=sum(rec.obstacle_forces[1:]),
                    min_ratio=rec.min_area_ratio, max_ratio=rec.max_area_ratio)
        lines.append(line)
        print(f"step {rec.step:3d} converged {rec.converged!s:5} z {line['z']:6.1f} nm  F {line['force']:.3f} pN "
              f"(F/f0 {line['force'] / f0:.3f})  anchors {line['anchors']:.2f} pN  sqrt(a/a0) "
              f"{line['min_ratio']:.3f}..{line['max_ratio']:.3f}", flush=True)
        if not rec.converged:
            break
    return lines


if __name__ == "__main__":
    main()
