"""Relative error of int H^2 d sigma on the reference surfaces, against resolution and rule.

    python experiments/accuracy_table.py [--out docs/accuracy.md] [--max-n 129]

For every surface and n = 9, 17, 33, 65, 129 the control points are fitted once
(L2 projection, Membrane.fit) and the Willmore integral is evaluated with each rule;
the error is measured against the exact value computed without the spline
(torchmembrane.surfaces).  The observed order is log2(e(h) / e(h/2)).
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import time
from pathlib import Path

import torch

import torchmembrane as tm

RULES = {
    "paper q=1": dict(rule="paper", q=1),
    "paper q=2": dict(rule="paper", q=2),
    "paper q=4": dict(rule="paper", q=4),
    "radon7": dict(rule="radon7", q=1),
    "gauss 4x4": dict(rule="gauss", order=4, q=1),
}
SURFACES = {
    "sinusoidal sheet (A = 100 nm, L1 = L2 = 1000 nm)": tm.surfaces.SinusoidalSheet(),
    "hairpin (L1 = 400 nm, L2 = 600 nm)": tm.surfaces.Hairpin(),
}


def willmore(mem: tm.Membrane) -> float:
    geo = mem()
    return float((geo.mean_curvature**2 * geo.weights).sum())


def study(sizes):
    rows = []
    for label, surface in SURFACES.items():
        for n in sizes:
            fitted = tm.Membrane.fit(surface.fn, n, n, surface.L1, surface.L2, q=1)
            for rule, kwargs in RULES.items():
                g = fitted.grid
                mem = tm.Membrane(g.n1, g.n2, g.x_max, g.L2, control_points=fitted.control_points, **kwargs)
                with torch.no_grad():
                    start = time.perf_counter()
                    value = willmore(mem)
                    seconds = time.perf_counter() - start
                rows.append(dict(surface=label, n=n, rule=rule, points=mem.num_points,
                                 error=abs(value - surface.willmore) / surface.willmore, seconds=seconds))
    return rows


def render(rows, sizes) -> str:
    lines = [
        "# Accuracy of the bending energy",
        "",
        "Relative error of int H^2 d sigma against the exact value, with the observed order",
        "log2(e(h)/e(h/2)) in brackets.  Regenerate with `python experiments/accuracy_table.py`.",
        f"Measured {datetime.date.today()} on {os.cpu_count()} cores ({platform.processor() or platform.machine()}).",
        "",
    ]
    for surface in SURFACES:
        lines += [f"## {surface}", "", "| rule | " + " | ".join(f"n = {n}" for n in sizes) + " |",
                  "|---|" + "---|" * len(sizes)]
        for rule in RULES:
            errs = [r["error"] for r in rows if r["surface"] == surface and r["rule"] == rule]
            cells = []
            for k, e in enumerate(errs):
                order = "" if k == 0 or e == 0 else f" ({math.log2(errs[k - 1] / e):.2f})"
                cells.append(f"{e:.2e}{order}")
            lines.append(f"| {rule} | " + " | ".join(cells) + " |")
        lines.append("")
    pts = {r["rule"]: r["points"] for r in rows if r["n"] == sizes[-1]}
    lines += [f"Quadrature points at n = {sizes[-1]}: " + ", ".join(f"{k}: {v}" for k, v in pts.items()), ""]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "accuracy.md")
    parser.add_argument("--max-n", type=int, default=129)
    args = parser.parse_args(argv)
    sizes = [n for n in (9, 17, 33, 65, 129, 257) if n <= args.max_n]
    text = render(study(sizes), sizes)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
