"""The tube case of issue 7: a point pushed into a flat sheet under tension pulls a tube.

    python experiments/tube_probe.py [--n 25] [--speed 10] [--z-end 400] [--target area] [--fidelity 1e3]
                                     [--frame] [--out runs/tube]

A 500 x 500 nm sheet (periodic in x, n x n grid, radon7 q = 1) with bending kappa = 82 pN nm
and a surface tension sigma = 0.02 pN/nm ([effects.tension]: a lipid reservoir, so the
tube's area need not come from the edges).  A ring of 24 tethered anchors of radius
3 R0 = 136 nm around the centre holds the sheet down (Derenyi et al. 2002 hold it by a
frame); a free obstacle under the centre rises by ``speed`` nm per 1 s step.  The unknowns
are the normal displacements of the control points with a re-parametrization before every
step ([solver] coordinates = "normal", reparametrize = true) that spreads the area evenly
(``--target area``, 50 iterations, fidelity 1e3; ``--target metric`` is the shipped
default of the model problem, which leaves the tip to a few elements stretched 20-40 fold).
A tube of radius R0 = sqrt(kappa / (2 sigma)) = 45.3 nm should form, held by
f0 = 2 pi sqrt(2 kappa sigma) = 11.38 pN.

Every step prints the obstacle's height and force (also over f0), the anchors' summed force
(push minus tether), the range of sqrt(a)/sqrt(a0) and whether the solve converged; at the
end, the radius of the final shape at depths below the tip (the median distance from the
axis of the surface samples within 5 nm of each depth).  ``--frame`` instead holds the
two free edges where they start ([effects.edges], a frame), drops the anchors and takes
free xyz control points with a mesh regularity of 1e-4 pN/nm as the gauge (no
re-parametrization; its solves stall at z = 118 nm, docs/hard-cases.md).  tests/test_hard_cases.py
runs the default as the tube case.  ``tube_scene(..., unknowns="control_points")`` (no flag; the
scene of experiments/inverse_tube.py) keeps the anchors and takes free xyz control points whose
equilibrium is a stationary point of the energy: both edges held where they start ([effects.edges],
100 pN/nm^2) and the conformal regularity ([effects.conformal], MU_CONFORMAL = 0.1 pN/nm) hold the
tangential modes, with no re-parametrization.  ``--out`` writes ``tube.png`` (force against height,
radius against depth, a section of the final shape), ``tube.ply`` (the final mesh) and ``tube.json``
(the step lines and the radius profile) there.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from torchmembrane.runtime import keep_freed_memory
from torchmembrane.simulation.build import build
from torchmembrane.simulation.loop import simulate
from torchmembrane.simulation.scene import Scene

L, SIGMA, KAPPA = 500.0, 0.02, 82.0  # nm, pN/nm, pN nm
R0 = math.sqrt(KAPPA / (2 * SIGMA))
F0 = 2 * math.pi * math.sqrt(2 * KAPPA * SIGMA)


DEPTHS = (20, 40, 60, 80, 100, 140, 180, 220, 260, 300)  # nm below the tip for the radius profile
# pN/nm, the conformal regularity of the control-point scene: on the inverse tube (n = 9) 0.05 left the
# contact fixed point unstable at z = 40 nm, 0.1 solved everywhere from 0.7 to 1.6 kappa and 0.5 to 1.3
# sigma, and moved the force at 40 nm by about 2 % from its limit of zero weight (docs/model.md)
MU_CONFORMAL = 0.1
UNKNOWNS = ("normal", "control_points")


def tube_scene(n: int, speed: float, z_end: float, frame: bool = False, target: str = "area",
               fidelity: float = 1e3, unknowns: str = "normal") -> Scene:
    """The probe's scene; ``frame``: edges held, no anchors, xyz unknowns with mesh regularity;
    ``unknowns = "control_points"``: the anchors kept, xyz unknowns, edges held and the conformal regularity."""
    if unknowns not in UNKNOWNS:
        raise ValueError(f"unknowns must be one of {UNKNOWNS}, got {unknowns!r}")
    if frame and unknowns != "normal":
        raise ValueError("frame takes its own unknowns (xyz with a mesh regularity); leave unknowns at 'normal'")
    angles = np.arange(24) * 2 * math.pi / 24
    anchors = [{"position": [L / 2 + 3 * R0 * math.cos(a), L / 2 + 3 * R0 * math.sin(a), 0.0], "tethered": True}
               for a in angles]
    pusher = {"position": [L / 2, L / 2, -2.0], "tethered": False,
              "motion": {"kind": "piecewise_velocity", "times": [0.0], "velocities": [[0.0, 0.0, speed]]}}
    data = {
        "name": "tube",
        "membrane": {"n1": n, "n2": n, "x_max": L, "q": 1, "rule": "radon7", "initial": {"shape": "flat", "L2": L}},
        "effects": {"bending": {"mu_bend": KAPPA}, "tension": {"sigma": SIGMA}, "push": {"mu_push": 1e3},
                    "tether": {"mu_tether": 0.5, "f_max": 50.0}},
        "obstacles": [pusher] + anchors,
        "time": {"dt": 1.0, "t_end": z_end / speed},
        "solver": {"grad_tol": 1e-3, "max_outer": 30, "max_iter": 100},
    }
    if frame:
        data["obstacles"] = [pusher]
        data["effects"].pop("tether")
        data["effects"].update(edges={"mu_edge": 100.0}, mesh={"mu_mesh": 1e-4})
    elif unknowns == "control_points":
        data["effects"].update(edges={"mu_edge": 100.0}, conformal={"mu_conformal": MU_CONFORMAL})
    else:
        data["solver"].update(coordinates="normal", reparametrize=True, reparametrize_target=target,
                              reparametrize_iter=50, reparametrize_fidelity=fidelity)
    return Scene.from_dict(data)


def radius_profile(points: torch.Tensor, tip: float, depths) -> list[tuple[float, float]]:
    """(depth, median distance from the axis x = y = L/2) of the surface points (N, 3) within 5 nm of each depth."""
    r = torch.linalg.vector_norm(points[:, :2] - L / 2, dim=1)
    return [(d, float(r[(points[:, 2] - (tip - d)).abs() < 5.0].median())) for d in depths]


def save_outputs(out: Path, lines: list[dict], membrane, points: torch.Tensor) -> None:
    """tube.png, tube.ply and tube.json in ``out`` (see the module docstring)."""
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    mesh = membrane.to_trimesh(q=4)  # 16 triangles per element
    mesh.export(out / "tube.ply")
    tip = float(points[:, 2].max())
    dense = radius_profile(points, tip, np.arange(10.0, tip, 10.0))
    fig = Figure(figsize=(13.0, 4.2))
    ax = fig.add_subplot(1, 3, 1)
    ax.plot([line["z"] for line in lines], [line["force"] / F0 for line in lines], "o-", ms=3)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="obstacle height z (nm)", ylabel="force F / f0", title=f"f0 = {F0:.2f} pN")
    ax = fig.add_subplot(1, 3, 2)
    ax.plot([d for d, _ in dense], [r / R0 for _, r in dense], "o-", ms=3)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="depth below the tip (nm)", ylabel="radius / R0", ylim=(0.0, 3.0), title=f"R0 = {R0:.1f} nm")
    ax = fig.add_subplot(1, 3, 3)
    v = np.asarray(mesh.vertices)
    cut = v[np.abs(v[:, 1] - L / 2) < 4.0]  # mesh vertices within 4 nm of the plane y = L/2
    ax.plot(cut[:, 0] - L / 2, cut[:, 2], ".", ms=2)
    for side in (-R0, R0):
        ax.axvline(side, color="grey", lw=0.8, ls="--")
    ax.set(xlabel="x - L/2 (nm)", ylabel="z (nm)", title="final shape, section y = L/2 (dashed: x = +-R0)")
    ax.set_aspect("equal")
    fig.tight_layout()
    fig.savefig(out / "tube.png", dpi=110)
    (out / "tube.json").write_text(json.dumps({"f0": F0, "R0": R0, "lines": lines, "profile": dense}, indent=1))


def run_probe(n: int = 25, speed: float = 10.0, z_end: float = 400.0, frame: bool = False, target: str = "area",
              fidelity: float = 1e3, echo=print, out: Path | None = None) -> tuple[list[dict], list[tuple[float, float]]]:
    """Run the probe; return one dict per step and the final radius profile [(depth, radius)] in nm."""
    scene = tube_scene(n, speed, z_end, frame, target, fidelity)
    run = build(scene)
    echo(f"f0 = {F0:.3f} pN, R0 = {R0:.1f} nm")
    lines = []
    for rec in simulate(run, refine_events=False):  # steps of the scene's dt = 1 s
        line = dict(step=rec.step, converged=rec.converged, z=rec.obstacle_positions[0][2],
                    force=rec.obstacle_forces[0], anchors=sum(rec.obstacle_forces[1:]),
                    min_ratio=rec.min_area_ratio, max_ratio=rec.max_area_ratio, reason=rec.reason,
                    outer=rec.outer_iterations, iterations=rec.iterations)
        lines.append(line)
        echo(f"step {rec.step:3d} converged {rec.converged!s:5} z {line['z']:6.1f} nm  F {line['force']:.3f} pN "
             f"(F/f0 {line['force'] / F0:.3f})  anchors {line['anchors']:.2f} pN  sqrt(a/a0) "
             f"{line['min_ratio']:.3f}..{line['max_ratio']:.3f}")
        if not rec.converged:
            echo(f"step {rec.step} did not converge: {rec.reason} ({rec.outer_iterations} outer, "
                 f"{rec.iterations} L-BFGS iterations)")
            break
    with torch.no_grad():
        points = run.membrane().points
    tip = float(points[:, 2].max())
    profile = radius_profile(points, tip, [d for d in DEPTHS if d < tip])
    for depth, radius in profile:
        echo(f"{depth:4.0f} nm below the tip: radius {radius:6.1f} nm ({radius / R0:.2f} R0)")
    if out is not None:
        save_outputs(Path(out), lines, run.membrane, points)
        echo(f"wrote {Path(out) / 'tube.png'}, tube.ply and tube.json")
    return lines, profile


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=25)
    parser.add_argument("--speed", type=float, default=10.0, help="nm per 1 s step")
    parser.add_argument("--z-end", type=float, default=400.0, help="nm")
    parser.add_argument("--frame", action="store_true", help="edges held, no anchors, xyz unknowns")
    parser.add_argument("--target", choices=("area", "metric"), default=None,
                        help="what the re-parametrizer keeps regular (default area)")
    parser.add_argument("--fidelity", type=float, default=None, help="re-parametrizer fidelity (default 1e3)")
    parser.add_argument("--out", type=Path, default=None, help="folder for tube.png, tube.ply and tube.json")
    args = parser.parse_args(argv)
    for flag, value in (("--speed", args.speed), ("--z-end", args.z_end), ("--fidelity", args.fidelity)):
        if value is not None and not value > 0:
            parser.error(f"{flag} must be > 0, got {value}")
    if args.frame and (args.fidelity is not None or args.target is not None):
        parser.error("--fidelity and --target set the re-parametrizer, which --frame does not use")
    keep_freed_memory()  # torchmembrane.runtime: every step reuses the last one's memory
    lines, _ = run_probe(args.n, args.speed, args.z_end, args.frame, args.target or "area",
                         1e3 if args.fidelity is None else args.fidelity, echo=lambda text: print(text, flush=True),
                         out=args.out)
    return lines


if __name__ == "__main__":
    main()
