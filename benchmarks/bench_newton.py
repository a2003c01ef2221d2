"""Newton with the exact sparse Hessian against the preconditioned L-BFGS, per quasistatic step.

    python benchmarks/bench_newton.py [--threads 1] [--t-end 0.5] [--quick] [--methods lbfgs newton-torch newton]
                                      [--no-evaluation] [--no-scaling]

Two tables from one run:

1. the section 4 scene (tethered_obstacles.toml) from its relaxation to ``--t-end``, once
   as it shipped before issue 16 (``"lbfgs"``: the preconditioned L-BFGS, the tether predictor)
   and once as shipped now (``"newton"``: the exact Hessian, the elastic push predictor), one
   after the other in this process (benchmarks/_scenes.py), and Newton once more with the torch code alone
   (``"newton-torch"``: ``TORCHMEMBRANE_NATIVE=off``) beside the compiled kernels it ships with (optim.native):
   wall time per step, energy evaluations per step, and
   where the time goes (energy + gradient evaluations, Hessian or preconditioner builds,
   sparse factorizations, the re-parametrization before each step, the distance search,
   the rest);
2. one energy + gradient of the solve (the issue's goal: 1.5 ms at the section 4 size), at the state
   the last method's run ends in, with the compiled kernels and without them (interleaved, medians), and
   where its time goes: the basis products, the surface fields (geometry.fused), the boundary and contact
   samples the terms read, the terms themselves, the backward pass; and beside it the floor under the
   goal, what any energy + gradient of this discretization pays before its terms (the basis products
   both ways, the surface-field kernels alone, one empty backward pass) and what one torch operation in
   the graph costs;
3. scaling: the time of one Newton step (relaxation, then one 0.1 s step) against the
   number of unknowns.

Each part's time is measured by wrapping the function that does it; a part called inside
another (the re-parametrization's own factorization) counts for the outer one, so the
parts do not overlap and "rest" is the step's wall time minus them.  One nested part is
shown beside its owner: the re-parametrization's Hessian (its exact preconditioner).

``--methods newton --no-scaling --t-end 3`` times the whole shipped scene alone; run from
another checkout's root with ``PYTHONPATH`` set to it, the same script times that code
(the parts it wraps exist in both), so two commits can run side by side, one core each.
"""
from __future__ import annotations

import argparse
import os


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--t-end", type=float, default=0.5)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--methods", nargs="+", choices=("lbfgs", "newton-torch", "newton"),
                        default=["lbfgs", "newton-torch", "newton"])
    parser.add_argument("--no-evaluation", action="store_true", help="skip the energy + gradient table")
    parser.add_argument("--no-scaling", action="store_true", help="skip the table against resolution")
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import time
    from collections import defaultdict

    import torch

    from torchmembrane.optim import preconditioner
    from torchmembrane.runtime import keep_freed_memory
    from torchmembrane.simulation import problem as problem_module
    from torchmembrane.simulation import remesh
    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.loop import Simulation
    from torchmembrane.simulation.scene import Scene, load_scene

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    clock = defaultdict(float)
    calls = defaultdict(int)  # outermost calls of each part
    active = []  # the timed calls in progress: only the outermost one counts

    def timed(owner, name, label, nested=False):
        original = getattr(owner, name)

        def wrapper(*a, **k):
            if active and not nested:
                return original(*a, **k)
            active.append(label)
            start = time.perf_counter()
            try:
                return original(*a, **k)
            finally:
                clock[label] += time.perf_counter() - start
                calls[label] += 1
                active.pop()

        setattr(owner, name, wrapper)

    P = problem_module.QuasistaticProblem
    from torchmembrane.optim.closure import DeferredClosure  # the solve's closure: forward and backward apart

    timed(DeferredClosure, "evaluate", "evaluations")
    timed(DeferredClosure, "gradient", "evaluations")
    timed(P, "exact_hessian", "Hessian")
    timed(P, "hessian", "Hessian")
    timed(preconditioner.HessianApproximation, "factorize", "factorization")
    timed(remesh.Reparametrizer, "exact_preconditioner", "its Hessian", nested=True)
    timed(remesh.Reparametrizer, "step", "re-parametrization")
    timed(P, "contacts", "distances")
    from torchmembrane.effects import push

    timed(push.PushPredictor, "step", "predictor")

    from _scenes import SCENE, configured

    base = load_scene(SCENE).to_dict()
    if args.quick:
        base["membrane"].update(n1=9, n2=13)
    t_end = 0.1 if args.quick else args.t_end

    parts = ["evaluations", "Hessian", "factorization", "re-parametrization", "predictor", "distances"]
    print(f"Section 4 scene, {base['membrane']['n1']} x {base['membrane']['n2']}, relaxation and steps to "
          f"t = {t_end:g} s; per step (s), the relaxation included as one step:\n")
    print("| method | steps | wall / step (s) | / " + args.methods[0] + " | evaluations / step | outer iterations / step | "
          + " | ".join(p if p != "re-parametrization" else "re-parametrization (its Hessian)" for p in parts)
          + " | rest | Hessian builds / step | per build (ms) | converged | energy at the end (pN nm) |")
    print("|---" * (11 + len(parts)) + "|")
    reference = None
    from torchmembrane.optim import native

    for method in args.methods:
        run = build(Scene.from_dict(configured(base, method.removesuffix("-torch"))))
        sim = Simulation(run, t_end=t_end)
        clock.clear()
        calls.clear()
        kept = os.environ.get(native.ENV)
        os.environ[native.ENV] = "off" if method.endswith("-torch") else (kept or "on")
        try:
            start = time.perf_counter()
            records = list(sim)
            wall = time.perf_counter() - start
        finally:
            if kept is None:
                del os.environ[native.ENV]
            else:
                os.environ[native.ENV] = kept
        n = len(records)
        spent = {k: clock[k] for k in parts}
        rest = wall - sum(spent.values())
        per = wall / n
        reference = reference or per
        print(f"| {method} | {n} | {per:.3f} | {per / reference:.2f} | "
              f"{sum(r.evaluations for r in records) / n:.1f} | {sum(r.outer_iterations for r in records) / n:.1f} | "
              + " | ".join(f"{spent[k] / n:.3f}" + (f" ({clock['its Hessian'] / n:.3f})" if k == "re-parametrization"
                                                     else "") for k in parts)
              + f" | {rest / n:.3f} | {calls['Hessian'] / n:.1f} | {1e3 * clock['Hessian'] / max(calls['Hessian'], 1):.0f} "
              f"| {sum(r.converged for r in records)}/{n} | {records[-1].energy:.4f} |")

    if not args.no_evaluation:
        evaluation_table(sim.problem, native)
        floor_table(sim.problem, native)
    if args.no_scaling:
        return
    print("\nOne Newton step (the 0.1 s step after the relaxation) against resolution:\n")
    print("| n1 x n2 | unknowns | step (s) | evaluations | Hessian (s) | evaluations (s) | re-parametrization (s) |")
    print("|---|---|---|---|---|---|---|")
    grids = [(9, 13)] if args.quick else [(9, 13), (13, 19), (17, 25), (25, 37), (33, 49)]
    for n1, n2 in grids:
        data = {**base, "membrane": {**base["membrane"], "n1": n1, "n2": n2}}
        run = build(Scene.from_dict(data))
        sim = Simulation(run, t_end=0.1)
        sim.step()
        clock.clear()
        start = time.perf_counter()
        record = sim.step()
        wall = time.perf_counter() - start
        unknowns = (n1 - 1) * (n2 + 2)
        print(f"| {n1} x {n2} | {unknowns} | {wall:.3f} | {record.evaluations} | {clock['Hessian']:.3f} | "
              f"{clock['evaluations']:.3f} | {clock['re-parametrization']:.3f} |")


def evaluation_table(problem, native, repeat: int = 40) -> None:
    """One energy + gradient of ``problem`` and its parts, kernels on and off interleaved (medians, ms)."""
    import statistics
    import time

    import torch

    mem = problem.membrane

    def closure():
        problem.closure()

    def forward():
        problem.membrane.zero_grad(set_to_none=True)
        problem()

    def products():
        mem.derivatives()

    derivs = mem.derivatives().detach().requires_grad_()

    def fields():
        mem.geometry_from_periodic(derivs)

    with torch.no_grad():
        geometry = mem()

    def samples():
        problem.inputs(geometry)

    inputs = problem.inputs(geometry)  # the terms alone: their inputs computed once

    def terms():
        problem.energy(inputs)
    rows = {"energy + gradient": closure, "forward": forward, "  basis products": products,
            "  surface fields": fields, "  boundary and contact samples": samples, "  the terms": terms}
    times = {(name, mode): [] for name in rows for mode in ("on", "off")}
    kept = os.environ.get(native.ENV)
    try:
        for _ in range(repeat):
            for mode in ("on", "off"):
                os.environ[native.ENV] = mode
                for name, fn in rows.items():
                    start = time.perf_counter()
                    fn()
                    times[(name, mode)].append(time.perf_counter() - start)
    finally:
        if kept is None:
            os.environ.pop(native.ENV, None)
        else:
            os.environ[native.ENV] = kept
    med = {key: 1e3 * statistics.median(v[2:]) for key, v in times.items()}  # the first two as warm-up
    n, c = mem.basis.params.shape[0], mem.control_points.numel() // 3
    print(f"\nOne energy + gradient of the solve at the end of the run ({n} points, "
          f"{c} control points; goal 1.5 ms), compiled kernels on and off interleaved, "
          f"median of {repeat - 2} (ms); the forward's parts are timed alone, with the graph built:\n")
    print("| part | kernels (ms) | torch code (ms) | kernels / torch |")
    print("|---|---|---|---|")
    for name in rows:
        on, off = med[(name, "on")], med[(name, "off")]
        print(f"| {name} | {on:.2f} | {off:.2f} | {on / off:.2f} |")
    back_on = med[("energy + gradient", "on")] - med[("forward", "on")]
    back_off = med[("energy + gradient", "off")] - med[("forward", "off")]
    print(f"| backward (the difference) | {back_on:.2f} | {back_off:.2f} | {back_on / back_off:.2f} |")


def floor_table(problem, native, repeat: int = 40) -> None:
    """What one energy + gradient of ``problem``'s discretization costs before any term (medians, ms).

    Each row is timed alone, in this process: the basis products forward and backward (torch's gather,
    batched product and scatter), the surface-field kernels called directly (no autograd around them),
    autograd's fixed cost for one backward pass, and a chain of multiplications of (N,) tensors forward
    and backward (so the cost of one operation in a graph); beside them the number of autograd nodes in
    one energy's graph, each of which is at least one such operation each way.
    """
    import statistics
    import time

    import torch

    from torchmembrane.testing import autograd_nodes

    mem = problem.membrane
    y = mem.periodic_part().detach()
    n = mem.num_points
    cotangent = y.new_ones(6, n, 3)

    def products():
        leaf = y.clone().requires_grad_()
        mem.basis.derivatives(leaf).backward(cotangent)

    derivs = mem.derivatives().detach()
    derivs = mem._with_affine(derivs, mem.basis.params[:, 0])
    ones = y.new_ones(n)
    field_cotangents = [y.new_ones(n, 3), None, ones, None, ones, None, None, None]

    def kernels():
        native.surface_fields(derivs)
        native.surface_fields_vjp(derivs, field_cotangents)

    one = y.new_ones(1).requires_grad_()

    def backward_call():
        (one * 1.0).sum().backward()

    a = torch.rand(n, dtype=y.dtype, device=y.device, requires_grad=True)
    b = torch.rand(n, dtype=y.dtype, device=y.device)
    chain = 20

    def operations():  # one multiplication forward and one backward per node, as most nodes here take
        x = a
        for _ in range(chain):
            x = x * b
        x.backward(ones)

    rows = {"basis products, forward + backward": products}
    if native.library() is not None:
        rows["surface-field kernels alone, forward + backward"] = kernels
    rows.update({"one empty backward pass (autograd's fixed cost)": backward_call,
                 f"{chain} multiplications of (N,) tensors, forward + backward": operations})
    times = {name: [] for name in rows}
    for _ in range(repeat):
        for name, fn in rows.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    med = {name: 1e3 * statistics.median(v[2:]) for name, v in times.items()}
    problem.membrane.zero_grad(set_to_none=True)
    nodes = autograd_nodes(problem()[0])
    counted = {"SurfaceFieldsBackward", "PointProductBackward", "BmmBackward0", "IndexSelectBackward0",
               "AccumulateGrad"}  # the products' and the kernels' own nodes, timed in the rows above
    others = sum(type(node).__name__ not in counted for node in nodes)
    print(f"\nThe floor under the goal ({n} points; goal 1.5 ms): each part timed alone, median of "
          f"{repeat - 2} (ms); one energy's graph has {len(nodes)} autograd nodes, {others} of them outside the "
          f"products and the kernels:\n")
    print("| part | ms |")
    print("|---|---|")
    for name, value in med.items():
        print(f"| {name} | {value:.3f} |")
    per_op = (med[f"{chain} multiplications of (N,) tensors, forward + backward"]
              - med["one empty backward pass (autograd's fixed cost)"]) / chain
    fixed = sum(v for k, v in med.items() if "multiplications" not in k)
    print(f"| one operation in the graph, forward + backward (the row above less the empty pass, / {chain}) "
          f"| {per_op:.3f} |")
    print(f"| the products, the kernels and the empty pass together | {fixed:.3f} |")
    print(f"| estimate: those and one operation for each other node ({others}) | {fixed + others * per_op:.3f} |")


if __name__ == "__main__":
    main()
