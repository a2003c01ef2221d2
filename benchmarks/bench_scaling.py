"""Energy + gradient time against resolution: is the cost linear in the number of points?

    python benchmarks/bench_scaling.py [--sizes 17 33 65 129] [--q 4] [--repeat 5] [--threads 1] [--clock wall]

On the sinusoidal sheet fitted with n1 = n2 = n and the paper rule with q, measures in one
run, interleaved over n (so drift of a shared machine affects all sizes alike), the median
time of the forward alone (no grad) and of the forward + backward of Bending + AreaGlobal.
Prints a markdown table with the time per quadrature point and the exponent p of
time ~ points^p fitted over n >= 33 (the smallest grids are dominated by fixed overheads);
p = 1 is linear growth.  Both clocks are read on every sample; ``--clock`` picks the one
the table is built on, the other is shown in the last column (the process CPU clock with
one thread measures the work even while other jobs share the cores).
"""
from __future__ import annotations

import argparse
import datetime
import math
import os
import statistics
import time


def _threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def _slope(x, y) -> float:
    """Least-squares slope of log y against log x."""
    lx, ly = [math.log(v) for v in x], [math.log(v) for v in y]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[17, 33, 65, 129])
    parser.add_argument("--q", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    args = parser.parse_args(argv)
    _threads(args.threads)
    import torch

    import torchmembrane as tm

    torch.set_num_threads(args.threads)
    sheet = tm.surfaces.SinusoidalSheet()
    energy = tm.energies.EnergySum(bending=tm.energies.Bending(82.0), area=tm.energies.AreaGlobal(1e-3, sheet.area))
    mems = {n: tm.Membrane.fit(sheet.fn, n, n, sheet.L1, sheet.L2, q=args.q) for n in args.sizes}

    def forward(mem):
        def run():
            with torch.no_grad():
                energy(mem())

        return run

    def forward_backward(mem):
        def run():
            mem.zero_grad(set_to_none=True)
            total, _ = energy(mem())
            total.backward()

        return run

    jobs = [((kind, n), make(mems[n])) for n in args.sizes for kind, make in (("fwd", forward), ("fwd+bwd", forward_backward))]
    for _, job in jobs:  # warm up
        job()
    wall, cpu = {key: [] for key, _ in jobs}, {key: [] for key, _ in jobs}
    for _ in range(args.repeat):
        for key, job in jobs:
            start, start_cpu = time.perf_counter(), time.process_time()
            job()
            wall[key].append(time.perf_counter() - start)
            cpu[key].append(time.process_time() - start_cpu)
    med = {key: statistics.median(v) for key, v in (wall if args.clock == "wall" else cpu).items()}
    other = {key: statistics.median(v) for key, v in (cpu if args.clock == "wall" else wall).items()}
    other_name = "cpu" if args.clock == "wall" else "wall"

    points = {n: mems[n].num_points for n in args.sizes}
    print(f"# Energy + gradient against resolution ({datetime.date.today()}, {os.cpu_count()} cores, "
          f"{args.threads} threads, paper rule q = {args.q}, sinusoidal sheet, Bending + AreaGlobal, "
          f"median of {args.repeat}, {args.clock} clock)\n")
    print("| n1 = n2 | points | control points | forward (s) | forward + backward (s) | "
          f"per point (us) | per point / smallest n | forward + backward, {other_name} clock (s) |")
    print("|---|---|---|---|---|---|---|---|")
    first = med[("fwd+bwd", args.sizes[0])] / points[args.sizes[0]]
    for n in args.sizes:
        fb = med[("fwd+bwd", n)]
        per = fb / points[n]
        print(f"| {n} | {points[n]} | {mems[n].grid.num_control} | {med[('fwd', n)]:.4f} | {fb:.4f} | "
              f"{per * 1e6:.3f} | {per / first:.2f} | {other[('fwd+bwd', n)]:.4f} |")
    big = [n for n in args.sizes if n >= 33] if sum(n >= 33 for n in args.sizes) >= 2 else list(args.sizes)
    if len(big) >= 2:
        x = [points[n] for n in big]
        p_fb = _slope(x, [med[("fwd+bwd", n)] for n in big])
        p_f = _slope(x, [med[("fwd", n)] for n in big])
        p_other = _slope(x, [other[("fwd+bwd", n)] for n in big])
        print(f"\n* fitted exponent p of time ~ points^p over n in {big}: forward + backward {p_fb:.2f}, "
              f"forward {p_f:.2f}, forward + backward by the {other_name} clock {p_other:.2f} (1 = linear)")


if __name__ == "__main__":
    main()
