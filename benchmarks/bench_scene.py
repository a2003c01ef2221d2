"""The whole section 4 scene, and the time per quasistatic step against resolution, for both solvers.

    python benchmarks/bench_scene.py [--threads 1] [--quick]

Two tables from one run, each with the shipped solver beside the one before it:

* "newton" (shipped since issue 16): the scene as shipped, Newton with the exact sparse Hessian
  and the elastic push predictor;
* "lbfgs": the same scene with ``solver.method = "lbfgs"``, the push predictor off and the
  tether predictor on, as it shipped before (the preconditioned L-BFGS, the re-parametrizer
  with its projected preconditioner).

1. time per quasistatic step against resolution: the scene on grids n1 x n2 (the shipped
   17 x 25 and coarser/finer ones with the same aspect), relaxed at t = 0 and then three
   steps of 0.1 s (the bulge growing); wall time of the relaxation and the mean per step,
   iterations (Newton steps, or L-BFGS iterations) per step, energy evaluations per step, the number of unknowns;
2. the whole scene (experiments/scenes/tethered_obstacles.toml, 0 to 3 s): wall time,
   steps, iterations, the rupture time.

Thread settings are applied before numpy and torch load.  ``--quick`` uses toy grids and
a 0.2 s scene (for the tests).
"""
from __future__ import annotations

import argparse
import os
import sys


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import time

    import torch

    from torchmembrane.runtime import keep_freed_memory
    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.loop import simulate
    from torchmembrane.simulation.scene import Scene, load_scene

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    from _scenes import SCENE, configured

    base = load_scene(SCENE).to_dict()
    grids = [(9, 13), (13, 19)] if args.quick else [(9, 13), (13, 19), (17, 25), (25, 37), (33, 49)]
    steps = 1 if args.quick else 3

    methods = ("newton", "lbfgs")
    print("| n1 x n2 | unknowns | method | relaxation (s) | per step (s) | iterations / step | evaluations / step |")
    print("|---|---|---|---|---|---|---|")
    for (n1, n2), method in ((grid, method) for grid in grids for method in methods):
        data = configured({**base, "membrane": {**base["membrane"], "n1": n1, "n2": n2}}, method)
        run = build(Scene.from_dict(data))
        records, times = [], []
        start = time.perf_counter()
        for rec in simulate(run, t_end=0.1 * steps, dt=0.1, refine_events=False):
            times.append(time.perf_counter() - start)
            records.append(rec)
            start = time.perf_counter()
        later = records[1:]
        print(f"| {n1} x {n2} | {run.membrane.control_points.shape[0] * run.membrane.control_points.shape[1]} "
              f"| {method} | {times[0]:.2f} | {sum(times[1:]) / len(later):.2f} "
              f"| {sum(r.iterations for r in later) / len(later):.0f} | {sum(r.evaluations for r in later) / len(later):.0f} |")
        sys.stdout.flush()

    t_end = 0.2 if args.quick else base["time"]["t_end"]
    data = {**base, "time": {**base["time"], "t_end": t_end}}
    if args.quick:
        data["membrane"] = {**base["membrane"], "n1": 9, "n2": 13}
    print()
    print("| scene | grid | method | simulated (s) | steps | wall (s) | / newton | iterations | evaluations / step "
          "| unconverged steps | ruptures (t, obstacle) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    m = data["membrane"]
    reference = None
    for method in methods:
        run = build(Scene.from_dict(configured(data, method)))
        start = time.perf_counter()
        records = list(simulate(run))  # the scene's t_end, dt, event refinement and solver config
        wall = time.perf_counter() - start
        reference = reference or wall
        ruptures = [(r.time, e["obstacle"]) for r in records for e in r.events if e["kind"] == "rupture"]
        print(f"| tethered_obstacles | {m['n1']} x {m['n2']}, {m['rule']} q={m['q']} | {method} | {t_end:g} "
              f"| {len(records)} | {wall:.1f} | {wall / reference:.2f} | {sum(r.iterations for r in records)} "
              f"| {sum(r.evaluations for r in records) / len(records):.1f} | {sum(not r.converged for r in records)} "
              f"| {', '.join(f'({t:.3f} s, {i})' for t, i in ruptures) or 'none'} |")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
