"""Energy + gradient time against resolution: is the cost linear in the number of points?

    python benchmarks/bench_scaling.py [--sizes 17 33 65 129] [--q 4] [--repeat 5] [--threads 1] [--clock wall]
                                       [--malloc both|kept|system]

On the sinusoidal sheet fitted with n1 = n2 = n and the paper rule with q, measures in one
run, interleaved over n (so drift of a shared machine affects all sizes alike), the median
time of the forward alone (no grad) and of the forward + backward of Bending + AreaGlobal.
Prints a markdown table with the time per quadrature point and the exponent p of
time ~ points^p fitted over n >= 33 (the smallest grids are dominated by fixed overheads);
p = 1 is linear growth.  Both clocks are read on every sample; ``--clock`` picks the one
the table is built on, the other is shown in the last column (the process CPU clock with
one thread measures the work even while other jobs share the cores).  With ``--malloc both`` (the
default) the same measurement runs first in a child process with glibc's malloc defaults, then here
with freed memory kept (torchmembrane.runtime, as the entry points run), and the table shows both
and the minor page faults of each forward + backward.
"""
from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import statistics
import subprocess
import sys
import time


def _threads(n: int) -> None:
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def _slope(x, y) -> float:
    """Least-squares slope of log y against log x."""
    lx, ly = [math.log(v) for v in x], [math.log(v) for v in y]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly)) / sum((a - mx) ** 2 for a in lx)


def measure(args) -> dict:
    """Medians over ``args.repeat`` interleaved samples: {"wall"|"cpu": {"fwd"|"fwd+bwd": {n: s}}, "faults": {n: per
    forward + backward}, "points": {n}, "control": {n}} (the minor page faults from resource.getrusage, Unix only)."""
    import torch

    import torchmembrane as tm

    torch.set_num_threads(args.threads)
    if args.malloc != "system":
        tm.keep_freed_memory()
    try:
        import resource

        faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt  # noqa: E731
    except ImportError:  # Windows
        faults = lambda: 0  # noqa: E731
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
    fault = {key: 0 for key, _ in jobs}
    for _ in range(args.repeat):
        for key, job in jobs:
            start, start_cpu, start_faults = time.perf_counter(), time.process_time(), faults()
            job()
            wall[key].append(time.perf_counter() - start)
            cpu[key].append(time.process_time() - start_cpu)
            fault[key] += faults() - start_faults
    out = {clock: {kind: {n: statistics.median(samples[(kind, n)]) for n in args.sizes} for kind in ("fwd", "fwd+bwd")}
           for clock, samples in (("wall", wall), ("cpu", cpu))}
    out["faults"] = {n: fault[("fwd+bwd", n)] / args.repeat for n in args.sizes}
    out["points"] = {n: mems[n].num_points for n in args.sizes}
    out["control"] = {n: mems[n].grid.num_control for n in args.sizes}
    return out


def _child(args) -> dict:
    """:func:`measure` with glibc's malloc defaults, in a fresh process (the setting cannot be undone)."""
    command = [sys.executable, __file__, "--sizes", *map(str, args.sizes), "--q", str(args.q), "--repeat",
               str(args.repeat), "--threads", str(args.threads), "--malloc", "system", "--json"]
    env = {**os.environ, "TORCHMEMBRANE_MALLOC": "system"}
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode != 0:  # its traceback, not only CalledProcessError's exit status
        sys.exit(f"the measurement with glibc's defaults failed (exit {done.returncode}):\n{done.stderr}")
    data = json.loads(done.stdout)
    return {k: ({kind: {int(n): v for n, v in d.items()} for kind, d in v.items()} if k in ("wall", "cpu")
                else {int(n): x for n, x in v.items()}) for k, v in data.items()}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[17, 33, 65, 129])
    parser.add_argument("--q", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    parser.add_argument("--malloc", choices=["both", "kept", "system"], default="both",
                        help="kept: torchmembrane.keep_freed_memory(), as the entry points run; system: glibc's "
                             "defaults; both (default): kept here and system in a child process, side by side")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # the child's output
    args = parser.parse_args(argv)
    _threads(args.threads)
    system = _child(args) if args.malloc == "both" else None  # first, so that this process starts as fresh
    res = measure(args)
    if args.json:
        print(json.dumps(res))
        return
    med, other = res[args.clock], res["cpu" if args.clock == "wall" else "wall"]
    other_name = "cpu" if args.clock == "wall" else "wall"
    points = res["points"]
    setting = {"both": "malloc kept", "kept": "malloc kept", "system": "glibc's malloc defaults"}[args.malloc]
    print(f"# Energy + gradient against resolution ({datetime.date.today()}, {os.cpu_count()} cores, "
          f"{args.threads} threads, paper rule q = {args.q}, sinusoidal sheet, Bending + AreaGlobal, "
          f"median of {args.repeat}, {args.clock} clock, {setting})\n")
    extra = (" forward + backward, glibc defaults (s) | defaults / kept | page faults per evaluation, kept / "
             "defaults |" if system else " page faults per evaluation |")
    print("| n1 = n2 | points | control points | forward (s) | forward + backward (s) | "
          f"per point (us) | per point / smallest n | forward + backward, {other_name} clock (s) |" + extra)
    print("|---" * (8 + (3 if system else 1)) + "|")
    first = med["fwd+bwd"][args.sizes[0]] / points[args.sizes[0]]
    for n in args.sizes:
        fb = med["fwd+bwd"][n]
        per = fb / points[n]
        row = (f"| {n} | {points[n]} | {res['control'][n]} | {med['fwd'][n]:.4f} | {fb:.4f} | "
               f"{per * 1e6:.3f} | {per / first:.2f} | {other['fwd+bwd'][n]:.4f} |")
        if system:
            fs = system[args.clock]["fwd+bwd"][n]
            row += f" {fs:.4f} | {fs / fb:.2f} | {res['faults'][n]:.0f} / {system['faults'][n]:.0f} |"
        else:
            row += f" {res['faults'][n]:.0f} |"
        print(row)
    big = [n for n in args.sizes if n >= 33] if sum(n >= 33 for n in args.sizes) >= 2 else list(args.sizes)
    if len(big) >= 2:
        x = [points[n] for n in big]
        p_fb = _slope(x, [med["fwd+bwd"][n] for n in big])
        p_f = _slope(x, [med["fwd"][n] for n in big])
        p_other = _slope(x, [other["fwd+bwd"][n] for n in big])
        line = (f"\n* fitted exponent p of time ~ points^p over n in {big}: forward + backward {p_fb:.2f}, "
                f"forward {p_f:.2f}, forward + backward by the {other_name} clock {p_other:.2f}")
        if system:
            p_system = _slope(x, [system[args.clock]["fwd+bwd"][n] for n in big])
            line += f", forward + backward with glibc's defaults {p_system:.2f}"
        print(line + " (1 = linear)")
    if system:
        print("* glibc's defaults measured first, in a child process (TORCHMEMBRANE_MALLOC=system), then malloc kept "
              "here (torchmembrane.runtime): each frees and maps its temporaries' pages, or reuses them")


if __name__ == "__main__":
    main()
