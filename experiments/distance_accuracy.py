"""Accuracy and cost of the paper's grid distance against the exact closest-point distance.

    python experiments/distance_accuracy.py [--points 2000] [--n 17 33 65] [--q 1 2 4 8] [--threads 2]

The sinusoidal sheet (A = 100 nm, L1 = L2 = 1000 nm; smallest radius of curvature 253 nm)
is fitted with Membrane.fit(s.fn, n, n, 1000, 1000, q=q).  Obstacles are placed at
random parameter points (s2 in [50, 950] nm, away from the rear edges) at a uniform
random height in [-50, 50] nm along the exact surface normal, so the whole seam range
of x is covered.  For each (n, q) the table reports the error of the grid (normal-plane)
distance against the exact one (projection onto the spline surface), and the time of
one call of each for all obstacles.  Prints a markdown table.
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import time


def _threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def obstacles_near(sheet, count: int, spread: float, seed: int):
    """(count, 3) points at heights in [-spread, spread] along the exact normal of the sheet."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    s1 = torch.rand(count, generator=gen, dtype=torch.float64) * sheet.L1
    s2 = 0.05 * sheet.L2 + torch.rand(count, generator=gen, dtype=torch.float64) * 0.9 * sheet.L2
    height = (2 * torch.rand(count, generator=gen, dtype=torch.float64) - 1) * spread
    k = 2 * math.pi / sheet.L1
    slope = sheet.amplitude * k * torch.cos(k * s1)
    normal = torch.stack([-slope, torch.zeros_like(s1), torch.ones_like(s1)], -1) / torch.sqrt(1 + slope**2)[:, None]
    return sheet.fn(s1, s2) + height[:, None] * normal, height


def timed(fn):
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2000)
    parser.add_argument("--spread", type=float, default=50.0)
    parser.add_argument("--n", type=int, nargs="+", default=[17, 33, 65])
    parser.add_argument("--q", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    _threads(args.threads)
    import torch

    import torchmembrane as tm

    torch.set_num_threads(args.threads)
    sheet = tm.surfaces.SinusoidalSheet()
    points, height = obstacles_near(sheet, args.points, args.spread, args.seed)
    rows = []
    for n in args.n:
        for q in args.q:
            mem = tm.Membrane.fit(sheet.fn, n, n, sheet.L1, sheet.L2, q=q)
            with torch.no_grad():
                geo = mem()
                grid, t_grid = timed(lambda: mem.signed_distance(points, geometry=geo))
                exact, t_exact = timed(lambda: mem.signed_distance(points, method="exact", geometry=geo))
            err = (grid - exact).abs()
            rel = err / exact.abs().clamp_min(1.0)
            rows.append(dict(n=n, q=q, points=mem.num_points, spacing=sheet.L1 / ((n - 1) * q),
                             max=err.max().item(), rms=err.pow(2).mean().sqrt().item(), rel=rel.max().item(),
                             fit=(exact + height).abs().max().item(), t_grid=t_grid, t_exact=t_exact))
    print(f"# Grid distance against the exact distance ({datetime.date.today()}, {os.cpu_count()} cores "
          f"({platform.machine()}), {args.threads} threads, {args.points} obstacles within {args.spread:g} nm)\n")
    print("| n | q | fine points | h/q (nm) | max abs error (nm) | RMS error (nm) | max error / max(abs(d), 1 nm) "
          "| exact vs. placed height (nm) | grid time (s) | exact time (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['n']} | {r['q']} | {r['points']} | {r['spacing']:.1f} | {r['max']:.2e} | {r['rms']:.2e} "
              f"| {r['rel']:.2e} | {r['fit']:.2e} | {r['t_grid']:.3f} | {r['t_exact']:.3f} |")


if __name__ == "__main__":
    main()
