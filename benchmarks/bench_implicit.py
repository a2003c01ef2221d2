"""One gradient through an equilibrium: the implicit adjoint against unrolling the solver, in forward solves.

    python benchmarks/bench_implicit.py [--threads 1] [--sizes 9 13 17] [--quick]

The minimal scene (q = 2, the obstacle pushing from the start, a rear pull added) at n1 = n2 = n, with
the six parameters mu_bend, mu_vol, mu_pull, mu_push, mu_area and the obstacle's position and the loss
a fixed random linear functional of X*:

* forward: the Newton solve from the flat start (solver.method = "newton", |g| <= 1e-9 of the force
  scale), the unit of the table;
* implicit: the backward pass of torchmembrane.implicit.Equilibrium (the Hessian check's eigensolve,
  one sparse factorization, GMRES on J^T v, one product in theta);
* unrolled: the same Newton iteration written as differentiable steps, X_{k+1} = X_k - H_k^-1 G(X_k),
  the frozen shape and the contact points recomputed from X_k in the graph and H_k the exact sparse
  Hessian (its LU detached, as an optimizer's curvature is), until |G| reaches the same tolerance;
  its time is that of the steps with their graph plus the backward pass through all of them.

Columns: wall times in units of the forward solve (the implicit backward pass beside the unrolled
steps, which replace the forward solve, and their backward pass); the largest relative difference
of the unrolled gradient from the implicit one (the unrolled derivative converges to it as the
steps converge).  Unrolled Newton is the kindest case for unrolling (a few steps, each with the
exact Hessian); unrolling L-BFGS would keep the graph of its hundreds of evaluations.
"""
from __future__ import annotations

import argparse
import os


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--sizes", type=int, nargs="+", default=[9, 13, 17])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import time
    import torch

    import torchmembrane as tm
    from torchmembrane.implicit import Equilibrium
    from torchmembrane.implicit.parameters import Binding
    from torchmembrane.implicit.residual import frozen_state_gradient
    from torchmembrane.runtime import keep_freed_memory
    from torchmembrane.simulation.coordinates import ControlPointCoordinates
    from torchmembrane.simulation.solver import force_scale
    from torchmembrane.testing import pushed_minimal_data

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's
    sizes = [7] if args.quick else args.sizes
    names = ["bending.mu_bend", "volume.mu_vol", "pull.mu_pull", "push.mu_push", "area.mu_area", "obstacles.points"]

    def scene(n):
        return tm.Scene.from_dict(pushed_minimal_data(n))

    class _Solve(torch.autograd.Function):
        """v -> H^-1 v with a detached sparse LU; H symmetric, so the backward applies it again."""

        @staticmethod
        def forward(ctx, apply, v):
            ctx.solve = apply
            return apply(v)

        @staticmethod
        def backward(ctx, grad):
            return None, ctx.solve(grad)

    def unrolled(run, settings, values, c, x0):
        """(gradient list, steps, time of the steps with their graph, time of the backward pass through them)."""
        problem = run.problem
        binding = Binding(problem, names)
        theta = [v.clone().requires_grad_(True) for v in values]
        begin = time.perf_counter()
        tol = settings.grad_tol * force_scale(problem)
        with torch.no_grad():
            problem.membrane.control_points.copy_(x0)
        binding.assign(values)
        problem.start_solve()
        coords = ControlPointCoordinates(problem.membrane)
        x, steps = x0.clone().requires_grad_(True), 0  # a leaf: the first G is differentiated in it
        with binding.bound(theta):
            for steps in range(1, settings.max_outer + 1):
                with torch.no_grad():
                    problem.membrane.control_points.copy_(x.detach())
                problem.freeze()  # the contact points' search (no gradient); their move is in the graph
                grad = frozen_state_gradient(problem, x.clone(), x.clone())
                if float(grad.detach().abs().max()) <= tol and steps > 1:
                    break
                apply = problem.exact_hessian(coords.directions()).factorize(x0, shift=1e-12)
                x = x - _Solve.apply(apply, grad.reshape(-1)).view_as(x)
        loss = (c * x).sum()
        steps_time = time.perf_counter() - begin
        begin = time.perf_counter()
        grads = torch.autograd.grad(loss, theta)
        return grads, steps, steps_time, time.perf_counter() - begin

    rows = []
    for n in sizes:
        run = tm.build(scene(n))
        settings = run.settings.model_copy(update=dict(method="newton", newton_shift=1e-12, grad_tol=1e-9,
                                                       fixed_point_tol=1e-10, max_outer=200))
        eq = Equilibrium(run.problem, settings, names)
        values = [torch.tensor(v, dtype=torch.float64) for v in (82.0, 1e-5, 0.05, 10.0, 1e-3)]
        values.append(run.obstacles.points.clone())
        x0 = run.membrane.control_points.detach().clone()
        c = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        theta = [v.clone().requires_grad_(True) for v in values]
        begin = time.perf_counter()
        x = eq(theta, x0)
        forward = time.perf_counter() - begin
        begin = time.perf_counter()
        implicit = torch.autograd.grad((c * x).sum(), theta)
        backward = time.perf_counter() - begin
        stats = eq.stats
        unrolled_grads, steps, steps_time, unrolled_backward = unrolled(run, settings, values, c, x0)
        difference = max(float((u - i).abs().max() / i.abs().max()) for u, i in zip(unrolled_grads, implicit))
        rows.append((n, x0.numel(), forward, eq.summary.outer_iterations, backward, stats.adjoint_products,
                     steps_time, unrolled_backward, steps, difference))
    print(f"Minimal scene (q = 2, obstacle pushing, rear pull), {len(names)} parameters; times in units of one "
          "forward solve (Newton to |g| <= 1e-9 of the force scale):")
    print()
    print("| n1 x n2 | unknowns | forward (s) | Newton steps | implicit backward | J^T v products | "
          "unrolled steps with graph | unrolled backward | unrolled steps | unrolled vs implicit |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n, unknowns, forward, outer, backward, products, steps_time, unrolled_backward, steps, difference in rows:
        print(f"| {n} x {n} | {unknowns} | {forward:.2f} | {outer} | {backward / forward:.3f} | {products} | "
              f"{steps_time / forward:.2f} | {unrolled_backward / forward:.3f} | {steps} | {difference:.1e} |")


if __name__ == "__main__":
    main()
