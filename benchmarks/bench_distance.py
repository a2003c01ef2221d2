"""Obstacle terms (distance search + Push + Tether) against the bending energy, forward and backward.

    python benchmarks/bench_distance.py [--n 129] [--q 4] [--repeat 5] [--threads 2] [--spread 20] [--clock wall]

On the sinusoidal sheet fitted with n1 = n2 = n and the paper rule with q (n = 129, q = 4:
524288 fine points) and M = 10, 100, 1000, 10000 obstacles at random heights in
[-spread, spread] nm along the sheet's normal (half of them tethered), measures in one run:

  * bending: ``Bending(membrane()).backward()``, the reference;
  * obstacles alone: ``signed_distance(F)`` (its own no-grad forward of the fine grid, the
    search, the differentiable distance at the M nearest parameter points), Push + Tether,
    backward;
  * shared: bending + Push + Tether on one ``membrane()`` with ``signed_distance(F, geometry=...)``
    reusing it, backward (the total), and the obstacle part of it measured directly: the
    search on that forward, the terms, and their backward to the geometry's points and
    normals (the rest of the backward is shared with bending).

Prints a markdown table of median times and their ratio to bending.  ``--clock cpu`` times
with the process CPU clock instead of the wall clock: with one thread on a machine shared
with other jobs it measures the work rather than the waiting.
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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=129)
    parser.add_argument("--q", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--spread", type=float, default=20.0)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 100, 1000, 10000])
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    args = parser.parse_args(argv)
    _threads(args.threads)
    import torch

    import torchmembrane as tm
    from torchmembrane.energies import Bending, EnergyInputs, Push, Tether
    from torchmembrane.runtime import keep_freed_memory

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    sheet = tm.surfaces.SinusoidalSheet()
    mem = tm.Membrane.fit(sheet.fn, args.n, args.n, sheet.L1, sheet.L2, q=args.q)
    bending, push, tether = Bending(82.0), Push(1.0), Tether(1.0, 10.0)

    def obstacles(m, seed=0):
        gen = torch.Generator().manual_seed(seed)
        s1 = torch.rand(m, generator=gen, dtype=torch.float64) * sheet.L1
        s2 = torch.rand(m, generator=gen, dtype=torch.float64) * sheet.L2
        height = (2 * torch.rand(m, generator=gen, dtype=torch.float64) - 1) * args.spread
        k = 2 * math.pi / sheet.L1
        slope = sheet.amplitude * k * torch.cos(k * s1)
        normal = torch.stack([-slope, torch.zeros_like(s1), torch.ones_like(s1)], -1) / torch.sqrt(1 + slope**2)[:, None]
        return sheet.fn(s1, s2) + height[:, None] * normal, torch.arange(m) % 2 == 0

    def run_bending():
        mem.zero_grad(set_to_none=True)
        bending(mem()).backward()

    def run_alone(points, tethered):
        def run():
            mem.zero_grad(set_to_none=True)
            geo = None  # the terms need no geometry: the distance builds what it needs
            d = mem.signed_distance(points)
            inputs = EnergyInputs(geometry=geo, distances=d, tethered=tethered)
            (push(inputs) + tether(inputs)).backward()

        return run

    def run_shared(points, tethered):
        def run():
            mem.zero_grad(set_to_none=True)
            geo = mem()
            inputs = EnergyInputs(geometry=geo, distances=mem.signed_distance(points, geometry=geo), tethered=tethered)
            (bending(inputs) + push(inputs) + tether(inputs)).backward()

        return run

    shared_geo = mem()

    def run_part(points, tethered):
        def run():
            d = mem.signed_distance(points, geometry=shared_geo)
            inputs = EnergyInputs(geometry=shared_geo, distances=d, tethered=tethered)
            torch.autograd.grad(push(inputs) + tether(inputs), [shared_geo.points, shared_geo.normals], retain_graph=True)

        return run

    kinds = (("alone", run_alone), ("shared", run_shared), ("part", run_part))
    cases = {m: obstacles(m) for m in args.sizes}
    samples = {"bending": []} | {(kind, m): [] for m in args.sizes for kind, _ in kinds}
    jobs = [("bending", run_bending)] + [((kind, m), fn(*cases[m])) for m in args.sizes for kind, fn in kinds]
    for _, job in jobs:  # warm up
        job()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    for _ in range(args.repeat):  # interleaved, so drift of the machine affects all alike
        for key, job in jobs:
            start = clock()
            job()
            samples[key].append(clock() - start)
    med = {key: statistics.median(v) for key, v in samples.items()}
    base = med["bending"]
    print(f"# Obstacle terms against bending ({datetime.date.today()}, {os.cpu_count()} cores, {args.threads} threads, "
          f"n1 = n2 = {args.n}, q = {args.q}, {mem.num_points} fine points, obstacles within {args.spread:g} nm, "
          f"median of {args.repeat}, {args.clock} clock)\n")
    print(f"Bending forward + backward: {base:.4f} s\n")
    print("| M | obstacles alone (s) | / bending | shared forward: obstacle part (s) | / bending "
          "| shared forward: bending + obstacles (s) | / bending |")
    print("|---|---|---|---|---|---|---|")
    for m in args.sizes:
        alone, part, shared = med[("alone", m)], med[("part", m)], med[("shared", m)]
        print(f"| {m} | {alone:.4f} | {alone / base:.3f} | {part:.4f} | {part / base:.3f} | {shared:.4f} | {shared / base:.3f} |")


if __name__ == "__main__":
    main()
