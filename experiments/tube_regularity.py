"""How the gauge of the inverse tube moves its physics: the tube solved forward at one regularity and weight.

    python experiments/tube_regularity.py [--regularity conformal] [--weight 0.1] [--n 9]
                                          [--heights 10 20 30 40] [--scan]

The scene of experiments/inverse_tube.py (free control points, both edges held, the obstacle raised
through ``--heights``, Newton solves to 5e-9 of the force scale, each step from the last) at the
hidden kappa = 82 pN nm and sigma = 0.02 pN/nm, with the tangential modes held by
``--regularity conformal`` ([effects.conformal], the default of the inverse tube) or ``mesh``
([effects.mesh], the symmetric Dirichlet density, which also resists a change of area) of weight
``--weight`` pN/nm; ``normal`` is the tube probe's scene instead (normal unknowns, free edges, no
re-parametrization, re-based solves; ``--weight`` unused).  Prints the force-height curve, the radius
profile at the last height (inverse_tube.TubeModel.observe), the range of sqrt(a)/sqrt(a0) and the
heights of the surface at the end.  ``--scan`` solves the trajectory instead at kappa and sigma of
(0.7 .. 1.6) x and (0.5 .. 1.3) x the hidden values and prints whether every solve converged: the
range the fit from a start 30 % off must solve in.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inverse_tube import TubeModel, scene_of  # noqa: E402
from tube_probe import KAPPA, SIGMA  # noqa: E402

from torchmembrane.implicit import EquilibriumError  # noqa: E402
from torchmembrane.simulation.scene import Scene  # noqa: E402

SCAN = ((1.0, 1.0), (1.3, 0.7), (0.7, 1.3), (1.3, 1.3), (0.7, 0.7), (1.6, 0.5))  # (kappa, sigma) / hidden
WEIGHTS = {"conformal": "mu_conformal", "mesh": "mu_mesh"}


def regularity_scene(n: int, heights, regularity: str, weight: float) -> Scene:
    """The inverse tube's scene with its conformal regularity replaced by ``regularity`` of ``weight`` pN/nm."""
    if regularity == "normal":
        return scene_of(n, heights, "normal")
    data = scene_of(n, heights, "control_points").to_dict()
    del data["effects"]["conformal"]
    data["effects"][regularity] = {WEIGHTS[regularity]: weight}
    return Scene.from_dict(data)


def main(argv=None) -> list:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--regularity", choices=("conformal", "mesh", "normal"), default="conformal")
    parser.add_argument("--weight", type=float, default=0.1, help="pN/nm")
    parser.add_argument("--n", type=int, default=9, help="grid points per side")
    parser.add_argument("--heights", type=float, nargs="+", default=[10.0, 20.0, 30.0, 40.0], help="nm")
    parser.add_argument("--scan", action="store_true", help="only whether the solves converge over a range")
    args = parser.parse_args(argv)
    if not args.weight > 0:
        parser.error(f"--weight must be > 0, got {args.weight}")
    if not all(b > a for a, b in zip(args.heights, args.heights[1:])) or args.heights[0] <= 0:
        parser.error(f"--heights must be positive and increasing, got {args.heights}")
    torch.set_num_threads(1)
    model = TubeModel(regularity_scene(args.n, args.heights, args.regularity, args.weight), args.heights,
                      profiles="last")
    lines = []
    for f_kappa, f_sigma in (SCAN if args.scan else SCAN[:1]):
        theta = [torch.tensor(v, dtype=torch.float64) for v in (f_kappa * KAPPA, f_sigma * SIGMA)]
        try:
            with torch.no_grad():
                states = model.trajectory(*theta)
        except EquilibriumError as error:
            lines.append(f"kappa {f_kappa:g} x, sigma {f_sigma:g} x: FAILED ({error})")
            print(lines[-1], flush=True)
            continue
        if args.scan:
            lines.append(f"kappa {f_kappa:g} x, sigma {f_sigma:g} x: converged")
            print(lines[-1], flush=True)
            continue
        with torch.no_grad():
            forces, radii = model.observe(states)
            geo = model.run.membrane()
            ratio = geo.area_element / model.run.reference_area_element
        lines += [f"forces {[round(float(v), 4) for v in forces]} pN at z = {args.heights} nm",
                  f"radii {[round(float(v), 2) for v in radii]} nm",
                  f"sqrt(a)/sqrt(a0) {float(ratio.min()):.3f}..{float(ratio.max()):.3f}, "
                  f"z {float(geo.points[:, 2].min()):.2f}..{float(geo.points[:, 2].max()):.2f} nm"]
        print("\n".join(lines[-3:]), flush=True)
    return lines


if __name__ == "__main__":
    main()
