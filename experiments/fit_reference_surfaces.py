"""Fit the reference surfaces, report their energies and errors, and write meshes and a figure.

    python experiments/fit_reference_surfaces.py --out runs/reference [--n 33] [--q 4]

Writes into the run folder: summary.json (energies, exact values, relative errors,
areas), one .ply mesh per surface (trimesh, with mean curvature per vertex) and
surfaces.png (the surfaces coloured by mean curvature).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tqdm import tqdm

import torchmembrane as tm
from torchmembrane.io.figures import save_meshes

MU_BEND = 82.0  # pN nm, about 20 kBT at 300 K


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--n", type=int, default=33, help="grid points n1 = n2")
    parser.add_argument("--q", type=int, default=4, help="paper-rule refinement")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    surfaces = {
        "sinusoidal sheet": tm.surfaces.SinusoidalSheet(),
        "hairpin": tm.surfaces.Hairpin(),
        "cylinder patch": tm.surfaces.CylinderPatch(),
    }
    rules = {"paper": dict(rule="paper", q=args.q), "radon7": dict(rule="radon7", q=1)}
    summary, meshes = {}, {}
    for name, surface in tqdm(surfaces.items(), desc="surfaces"):
        start = time.perf_counter()
        fitted = tm.Membrane.fit(surface.fn, args.n, args.n, surface.L1, surface.L2, q=args.q)
        entry = {"exact_bending_pN_nm": 2 * MU_BEND * surface.willmore, "exact_area_nm2": surface.area}
        for rule, kwargs in rules.items():
            mem = fitted.like(fitted.control_points.detach()) if rule == "paper" else tm.Membrane(
                args.n, args.n, surface.L1, surface.L2, control_points=fitted.control_points, **kwargs)
            with torch.no_grad():
                geo = mem()
                bending = tm.energies.Bending(MU_BEND)(geo).item()
            entry[rule] = {
                "bending_pN_nm": bending,
                "bending_relative_error": abs(bending / entry["exact_bending_pN_nm"] - 1),
                "area_nm2": geo.area.item(),
                "area_relative_error": abs(geo.area.item() / surface.area - 1),
                "points": mem.num_points,
            }
        entry["seconds"] = time.perf_counter() - start
        mesh = fitted.to_trimesh()
        mesh.export(args.out / f"{name.replace(' ', '_')}.ply")
        meshes[name] = mesh
        summary[name] = entry
        tqdm.write(f"{name:18s} E_bend = {entry['paper']['bending_pN_nm']:.6g} pN nm (exact {entry['exact_bending_pN_nm']:.6g}), "
                   f"error paper {entry['paper']['bending_relative_error']:.2e}, radon7 {entry['radon7']['bending_relative_error']:.2e}")
    save_meshes(args.out / "surfaces.png", meshes)
    (args.out / "summary.json").write_text(json.dumps({"n": args.n, "q": args.q, "mu_bend": MU_BEND, "surfaces": summary}, indent=2))
    print(f"wrote {args.out}/summary.json, meshes and surfaces.png")


if __name__ == "__main__":
    main()
