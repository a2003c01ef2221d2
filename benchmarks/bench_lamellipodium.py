"""The lamellipodium: wall time per simulated second, and how its parts grow with the filaments.

    python benchmarks/bench_lamellipodium.py [--counts 100 1000 10000] [--steps 3] [--threads 1] [--quick]

For each filament count, the shipped scene (experiments/scenes/lamellipodium.toml) with that
many filaments at t = 0: the relaxation, then ``--steps`` time steps of 0.1 s.  Per step, the
time goes to:

* filament step: the stochastic step itself (filaments.step.filament_step);
* distances: the contact searches of the obstacles (QuasistaticProblem.contacts: the grid search
  and the projection), wherever they run (the filament process's freeze and the solver's);
* coupled growth: the per-end elimination of the growth (filaments.growth.optimal_growth), inside
  the solve's evaluations and freezes;
* membrane solve: the rest of the step (the Newton iterations with their Hessians, the
  re-parametrization, the bookkeeping).

The parts are timed by wrapping the two functions, so the split sums to the step.  The table
gives s per simulated second (10 steps) and each part's share.  ``--quick``: 7 x 13, counts 20
and 50, one step (for the tests).
"""
from __future__ import annotations

import argparse
import copy
import time
import tomllib
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "experiments" / "scenes" / "lamellipodium.toml"


def measure(count: int, steps: int, quick: bool) -> dict:
    import torchmembrane as tm
    from torchmembrane.filaments import growth as filament_growth
    from torchmembrane.filaments import process as filament_process
    from torchmembrane.simulation.problem import QuasistaticProblem

    data = copy.deepcopy(tomllib.loads(SCENE.read_text()))
    data["filaments"]["count"] = count
    data["output"].update(figures=False, tensorboard=False)
    if quick:
        data["membrane"].update(n1=7, n2=13)
    run = tm.build(tm.Scene.from_dict(data))
    sim = tm.Simulation(run, t_end=0.1 * (steps + 1))
    timed = {"filament step": (filament_process, "filament_step"), "distances": (QuasistaticProblem, "contacts"),
             "growth": (filament_growth, "optimal_growth")}
    spent = {name: 0.0 for name in timed}
    originals = {name: getattr(owner, attr) for name, (owner, attr) in timed.items()}

    def wrapper(name):
        function = originals[name]

        def timed_call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return function(*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - start
        return timed_call

    sim.step()  # the relaxation, not timed
    for name, (owner, attr) in timed.items():
        setattr(owner, attr, wrapper(name))
    try:
        start = time.perf_counter()
        records = [sim.step() for _ in range(steps)]
        total = time.perf_counter() - start
    finally:
        for name, (owner, attr) in timed.items():
            setattr(owner, attr, originals[name])
    f = next(p for p in run.processes if p.name == "filaments").filaments
    per_step = {k: v / steps for k, v in spent.items()}
    per_step["membrane solve"] = total / steps - sum(per_step.values())
    return {"count": count, "filaments at the end": len(f), "per step": total / steps, **per_step,
            "converged": sum(r.converged for r in records), "steps": steps,
            "outer": sum(r.outer_iterations for r in records) / steps}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    from torchmembrane.runtime import keep_freed_memory

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    counts, steps = ([20, 50], 1) if args.quick else (args.counts, args.steps)
    rows = [measure(n, steps, args.quick) for n in counts]
    print(f"Lamellipodium scene ({'7 x 13' if args.quick else '13 x 25'}), after its relaxation, {steps} steps of "
          f"0.1 s per row, {args.threads} thread(s):\n")
    print("| filaments at t = 0 | at the end | s per simulated second | membrane solve | distances | filament step "
          "| coupled growth | filament step + distances | outer iterations / step | converged |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        second = 10 * r["per step"]
        share = {k: r[k] / r["per step"] for k in ("membrane solve", "distances", "filament step", "growth")}
        print(f"| {r['count']} | {r['filaments at the end']} | {second:.1f} | {10 * r['membrane solve']:.1f} s "
              f"({share['membrane solve']:.0%}) | {10 * r['distances']:.2f} s ({share['distances']:.1%}) | "
              f"{10 * r['filament step']:.3f} s ({share['filament step']:.1%}) | "
              f"{10 * r['growth']:.2f} s ({share['growth']:.1%}) | "
              f"{share['distances'] + share['filament step']:.1%} | {r['outer']:.1f} | {r['converged']}/{r['steps']} |")


if __name__ == "__main__":
    main()
