"""Probe the thousand-step drift (issue 7): the free-edge minimal scene with a still or oscillating obstacle.

    python experiments/drift_probe.py [--periods 20] [--amplitude 10] [--reparametrize] [--mu-mesh 1e-3]

The scene is the one the thousand-step test used before it held the edges
(``tests/test_hard_cases.py::test_a_thousand_steps_do_not_drift`` now adds [effects.edges]
and [effects.mesh] and drops the friction): the minimal scene on a 9 x 9 grid (q = 2, xyz
control points, free edges, tangential friction 1e-3 pN/nm^3), one free obstacle under the
sheet's centre that rises by ``amplitude`` nm
in z in the first half of every 1 s period and comes back in the second (the test's 20 nm/s
for amplitude 10; ``--amplitude 0``: it stays put), steps of 0.1 s.  At every
period end (the obstacle back at its start) it prints the obstacle force, the range of
sqrt(a)/sqrt(a0), the bending and volume parts (pN nm), the y range of the free edges
and the x range of the control points (nm).  A run without drift prints the same line
at every period end.  ``--reparametrize`` runs simulation.remesh.Reparametrizer before
every step ([solver] reparametrize = true).  ``--mu-mesh`` adds [effects.mesh] (an elastic gauge towards the initial
parametrization, pN/nm) to the friction.  docs/hard-cases.md quotes its output.
"""
from __future__ import annotations

import argparse

import torch

from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import simulate
from torchmembrane.simulation.scene import Scene
from torchmembrane.simulation.sections import SolverConfig

L = 400.0  # nm
SETTINGS = SolverConfig(grad_tol=1e-4, fixed_point_tol=1e-3, max_outer=30, max_iter=40)  # as in the test


def drift_scene(periods: int, amplitude: float, mu_mesh: float | None = None, reparametrize: bool = False) -> Scene:
    """The test's scene: velocity +-amplitude / (1/2 s), switching every half period, steps of 0.1 s without
    event refinement, the solver config SETTINGS; mesh regularity if given, re-parametrization if asked."""
    speed = amplitude / 0.5
    motion = {"kind": "piecewise_velocity", "times": [0.5 * k for k in range(2 * periods)],
              "velocities": [[0.0, 0.0, speed if k % 2 == 0 else -speed] for k in range(2 * periods)]}
    effects = {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3}, "push": {"mu_push": 1e3},
               "volume": {"mu_vol": 1e-5}, "tangential": {"mu_tan": 1e-3},
               "rear": {"mu_rear": 100.0, "direction": [0.0, 0.0, 1.0]}}
    if mu_mesh is not None:
        effects["mesh"] = {"mu_mesh": mu_mesh}
    return Scene.from_dict({"name": "drift", "membrane": {"n1": 9, "n2": 9, "x_max": L, "q": 2,
                                                          "initial": {"shape": "flat", "L2": L}},
                            "effects": effects,
                            "obstacles": [{"position": [L / 2, L / 2, -5.0], "tethered": False, "motion": motion}],
                            "time": {"t_end": float(periods), "dt": 0.1, "refine_events": False},
                            "solver": {**SETTINGS.to_dict(), "reparametrize": reparametrize}})


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--periods", type=int, default=20)
    parser.add_argument("--amplitude", type=float, default=10.0, help="nm the obstacle rises and falls per period; 0 keeps it still")
    parser.add_argument("--reparametrize", action="store_true")
    parser.add_argument("--mu-mesh", type=float, default=None, help="pN/nm; adds mesh regularity")
    args = parser.parse_args(argv)
    if args.periods < 1:
        parser.error(f"--periods must be >= 1, got {args.periods}")
    run = build(drift_scene(args.periods, args.amplitude, args.mu_mesh, args.reparametrize))
    lines = []
    for rec in simulate(run):
        if rec.step % 10:
            continue
        with torch.no_grad():
            edges = run.membrane.boundary().points[:, 1]
            x = run.membrane.control_points.detach()[..., 0]
        line = dict(step=rec.step, converged=rec.converged, force=rec.obstacle_forces[0],
                    min_ratio=rec.min_area_ratio, max_ratio=rec.max_area_ratio, bending=rec.parts["bending"],
                    volume=rec.parts["volume"], mesh=rec.parts.get("mesh", 0.0),
                    edge_y=(float(edges.min()), float(edges.max())),
                    control_x=(float(x.min()), float(x.max())))
        lines.append(line)
        print(f"step {rec.step:4d} converged {rec.converged!s:5} F {line['force']:.5f} pN  sqrt(a/a0) "
              f"{line['min_ratio']:.3f}..{line['max_ratio']:.3f}  bending {line['bending']:.4f}  volume "
              f"{line['volume']:.4f}  mesh {line['mesh']:.4f}  edges y "
              f"{line['edge_y'][0]:.3f}..{line['edge_y'][1]:.3f}  control x "
              f"{line['control_x'][0]:.2f}..{line['control_x'][1]:.2f}", flush=True)
    return lines


if __name__ == "__main__":
    main()
