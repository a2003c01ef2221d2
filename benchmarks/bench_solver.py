"""Our preconditioned L-BFGS against torch's L-BFGS and scipy's L-BFGS-B on quasistatic steps of section 4.

    python benchmarks/bench_solver.py [--quick] [--threads 1] [--repeat 1] [--max-iter 1000]
                                      [--n1 N --n2 N --q Q] [--out benchmarks/results/solver.md | --no-write]

The scene is experiments/scenes/tethered_obstacles.toml (the paper's model problem).  A
first run of the time loop (``Simulation``) brings the membrane to the start of each
measured step and saves its state (``Simulation.state()``: control points, obstacles,
processes): t = 0 (after the initial relaxation), 0.5 s and 1.4 s (fixed steps of
dt = 0.1 s, no event refinement), so the measured steps end at t = 0.1 s, 0.6 s
(the bulge growing) and 1.5 s (coming back).  ``--quick`` relaxes at t = 0 only and
measures the first step.

Each measured step is what the time loop does first: restore the state, re-parametrize,
move the obstacles to t + dt (without the tether predictor), freeze the contact points
and the frozen shape, and minimise over the normal coordinates w (simulation.coordinates)
from w = 0 down to

    max |dE/dw| <= tol = grad_tol * force_scale(problem)       (the scene's grad_tol)

with, from the identical state (control points restored, ``freeze()`` and ``rebase()``
again before every method):

  * ours:  PreconditionedLBFGS(history 10) with the sparse projected-Hessian preconditioner;
    its wall time includes building and factorizing the preconditioner;
  * newton: Newton steps with the exact sparse Hessian (QuasistaticProblem.exact_hessian, the
    solver's Levenberg shift), one build per step, on the same frozen problem; its wall time
    includes the builds (reported as its "preconditioner" time);
  * torch: torch.optim.LBFGS(history_size 10, line_search_fn="strong_wolfe", lr 1);
  * scipy: scipy.optimize.minimize(method="L-BFGS-B", maxcor 10, ftol 0) on float64 numpy copies.

All four get max_iter = 1000 (``--max-iter``).  Energy evaluations are counted in each
closure (one evaluation = energy + gradient).  The final energy and gradient are
re-evaluated at each method's returned point (outside the timing), so the columns
compare like with like.  Only one inner minimization of the step is measured (the time
loop's fixed point then re-freezes the contacts and solves again).  Wall times are one
run each (``--repeat`` > 1: the median of interleaved repeats); on a shared machine they
are noisy, the iteration and evaluation counts are not.
"""
from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCENE = ROOT / "experiments" / "scenes" / "tethered_obstacles.toml"
DT = 0.1
STARTS_FULL = (0.0, 0.5, 1.4)  # the measured steps end at t = 0.1, 0.6, 1.5 s
STARTS_QUICK = (0.0,)
METHODS = ("ours", "newton", "torch", "scipy")
METHOD_NAMES = {
    "ours": "ours (preconditioned L-BFGS)",
    "newton": "ours (Newton, exact Hessian)",
    "torch": "torch.optim.LBFGS (strong Wolfe)",
    "scipy": "scipy L-BFGS-B",
}


def _threads(n: int) -> None:
    """Thread counts of the BLAS / OpenMP pools; must run before numpy, scipy and torch load."""
    loaded = [m for m in ("numpy", "scipy", "torch") if m in sys.modules]
    if loaded:
        print(f"warning: {', '.join(loaded)} already imported, the thread variables may not take effect",
              file=sys.stderr)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(n)


def _parse(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="relax at t = 0 only and measure the first step")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=1, help="interleaved repeats per method (median wall time)")
    parser.add_argument("--max-iter", type=int, default=1000)
    parser.add_argument("--history", type=int, default=10)
    parser.add_argument("--scene", type=Path, default=SCENE)
    parser.add_argument("--n1", type=int, help="override the scene's membrane.n1 (toy runs)")
    parser.add_argument("--n2", type=int, help="override the scene's membrane.n2 (toy runs)")
    parser.add_argument("--q", type=int, help="override the scene's membrane.q (toy runs)")
    parser.add_argument("--out", type=Path, help="markdown file (default benchmarks/results/solver.md, "
                                                 "solver_quick.md with --quick)")
    parser.add_argument("--no-write", action="store_true", help="print the table only")
    args = parser.parse_args(argv)
    if args.repeat < 1 or args.max_iter < 1 or args.threads < 1:
        parser.error("--repeat, --max-iter and --threads must be >= 1")
    return args


def _command(argv) -> str:
    return "python benchmarks/bench_solver.py" + ("" if not argv else " " + " ".join(argv))


def main(argv=None) -> int:
    shown_argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(argv)
    _threads(args.threads)

    import numpy as np
    import scipy
    import scipy.optimize
    import torch

    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from torchmembrane.optim import PreconditionedLBFGS
    from torchmembrane.runtime import keep_freed_memory
    from torchmembrane.simulation.build import build
    from torchmembrane.simulation.coordinates import NormalCoordinates
    from torchmembrane.simulation.loop import Simulation
    from torchmembrane.simulation.scene import Scene, load_scene
    from torchmembrane.simulation.solver import NEWTON_SHIFT, _newton_step, force_scale

    torch.set_num_threads(args.threads)
    keep_freed_memory()  # as the entry points ship (torchmembrane.runtime); TORCHMEMBRANE_MALLOC=system: glibc's

    scene = load_scene(args.scene)
    if args.n1 is not None or args.n2 is not None or args.q is not None:
        data = scene.to_dict()
        for key in ("n1", "n2", "q"):
            if getattr(args, key) is not None:
                data["membrane"][key] = getattr(args, key)
        scene = Scene.from_dict(data)
    run = build(scene)
    problem, membrane, obstacles = run.problem, run.membrane, run.problem.obstacles
    settings = run.settings
    starts = STARTS_QUICK if args.quick else STARTS_FULL

    # ---------------------------------------------------------------- reach the start states
    saved = {}  # start time -> SimulationState
    prep_start = time.perf_counter()
    # fixed steps of DT: with refine_events the loop cuts steps into dt/4 while a tether is
    # near F_max, and the records then miss t = 0.5 and 1.4
    sim = Simulation(run, t_end=max(max(starts), DT), dt=DT, settings=settings, refine_events=False)
    prep_records = []
    while not sim.done and len(saved) < len(starts):
        rec = sim.step()
        prep_records.append(rec)
        for t in starts:
            if abs(rec.time - t) < 1e-6:
                saved[t] = sim.state()
    prep_seconds = time.perf_counter() - prep_start
    missing = [t for t in starts if t not in saved]
    if missing:
        raise RuntimeError(f"the time loop never reached t = {missing} (times: {[r.time for r in prep_records]})")
    prep_unconverged = [(r.time, r.reason) for r in prep_records if not r.converged]

    # ---------------------------------------------------------------- the three solvers
    def method_ours(coords, tol):
        w = coords.parameter
        start = time.perf_counter()
        opt = PreconditionedLBFGS([w], history=args.history, max_iter=args.max_iter, grad_tol=0.0,
                                  grad_tol_abs=tol)
        opt.set_preconditioner(problem.hessian().factorize(w, reduction=coords.reduction()))
        precond = time.perf_counter() - start
        opt.step(lambda: coords.closure(problem.closure))
        res = opt.last_result
        wall = time.perf_counter() - start
        return dict(wall=wall, precond=precond, iterations=res.iterations, evaluations=res.evaluations,
                    stop=res.reason)

    def method_torch(coords, tol):
        w = coords.parameter
        count = [0]
        start = time.perf_counter()
        opt = torch.optim.LBFGS([w], lr=1, max_iter=args.max_iter, history_size=args.history,
                                line_search_fn="strong_wolfe", tolerance_grad=tol, tolerance_change=0)

        def closure():
            count[0] += 1
            opt.zero_grad()
            loss, _ = coords.closure(problem.closure)  # zeroes the control points' grads, backprops, sets w.grad
            return loss

        opt.step(closure)
        wall = time.perf_counter() - start
        state = opt.state[w]
        max_eval = opt.param_groups[0]["max_eval"]
        iterations = int(state.get("n_iter", 0))
        if iterations >= args.max_iter:
            stop = f"iteration budget of {args.max_iter} reached"
        elif int(state.get("func_evals", count[0])) >= max_eval:
            stop = f"evaluation budget of {max_eval} reached"
        else:
            stop = None  # the gradient test, or no descent / no progress: told apart after the re-evaluation
        return dict(wall=wall, iterations=iterations, evaluations=count[0], stop=stop)

    def method_scipy(coords, tol):
        w = coords.parameter
        count = [0]

        def fun(x):
            count[0] += 1
            with torch.no_grad():
                w.copy_(torch.from_numpy(x).view_as(w))
            loss, _ = coords.closure(problem.closure)
            return float(loss), w.grad.detach().cpu().double().numpy().reshape(-1).copy()

        start = time.perf_counter()
        w0 = w.detach().cpu().double().numpy().reshape(-1).copy()
        res = scipy.optimize.minimize(fun, w0, jac=True, method="L-BFGS-B",
                                      options=dict(maxiter=args.max_iter, gtol=tol, maxcor=args.history, ftol=0))
        wall = time.perf_counter() - start
        with torch.no_grad():
            w.copy_(torch.from_numpy(np.asarray(res.x, dtype=np.float64)).view_as(w))
        return dict(wall=wall, iterations=int(res.nit), evaluations=count[0], stop=str(res.message))

    def method_newton(coords, tol):
        """Newton steps with the exact Hessian on the frozen problem (no re-freeze), to |g| <= tol."""
        w = coords.parameter
        start = time.perf_counter()
        closure = lambda: coords.closure(problem.closure)  # noqa: E731
        energy = float(closure()[0])
        iterations, evaluations, hessian, stop = 0, 1, 0.0, f"iteration budget of {args.max_iter} reached"
        while iterations < args.max_iter:
            if float(w.grad.abs().max()) <= tol:
                stop = f"gradient below {tol:.3g}"
                break
            built = time.perf_counter()
            apply = problem.exact_hessian(coords.directions(), coords.reduction()).factorize(w, shift=NEWTON_SHIFT)
            hessian += time.perf_counter() - built
            step = _newton_step(apply, coords, closure, energy)
            iterations, evaluations, energy = iterations + 1, evaluations + step.evaluations, step.energy
            if not step.converged:
                stop = "line search failed"
                break
        return dict(wall=time.perf_counter() - start, precond=hessian, iterations=iterations,
                    evaluations=evaluations, stop=stop)

    runners = {"ours": method_ours, "newton": method_newton, "torch": method_torch, "scipy": method_scipy}

    # ---------------------------------------------------------------- measure
    results = []  # (t_end, tol, {method: row})
    for t0 in starts:
        sim.restore(saved[t0])
        if run.reparametrizer is not None:
            run.reparametrizer.step(membrane)
        obstacles.move_to(run.motion(t0 + DT, obstacles))
        problem.start_solve()
        start_x = membrane.control_points.detach().clone()
        coords = NormalCoordinates(membrane)
        tol = settings.grad_tol * force_scale(problem)

        def prepare():
            with torch.no_grad():
                membrane.control_points.copy_(start_x)
            problem.freeze()
            coords.rebase()

        def final():
            """Energy, max |g| and w at the current w (re-evaluated, not timed)."""
            with torch.enable_grad():
                loss, _ = coords.closure(problem.closure)
            return float(loss), float(coords.parameter.grad.abs().max()), coords.parameter.detach().clone()

        prepare()
        e0, g0, _ = final()
        rows = {m: None for m in METHODS}
        walls = {m: [] for m in METHODS}
        for rep in range(args.repeat):
            for m in METHODS:
                prepare()
                out = runners[m](coords, tol)
                walls[m].append(out["wall"])
                if rows[m] is None:
                    energy, gnorm, w_final = final()
                    out.update(energy=energy, gnorm=gnorm, w=w_final, converged=gnorm <= tol)
                    if out["stop"] is None:
                        out["stop"] = (f"gradient below {tol:.3g}" if out["converged"]
                                       else "returned without reaching tol (no descent or no progress)")
                    rows[m] = out
        for m in METHODS:
            rows[m]["wall"] = statistics.median(walls[m])
        results.append(dict(t_end=round(t0 + DT, 6), tol=tol, e0=e0, g0=g0, rows=rows))
        prepare()  # leave the membrane at the step's starting point

    # ---------------------------------------------------------------- report
    text = _render(args, shown_argv, scene, membrane, results, prep_seconds, prep_unconverged, torch, scipy, np)
    print(text)
    if not args.no_write:
        out = args.out or (HERE / "results" / ("solver_quick.md" if args.quick else "solver.md"))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
        print(f"\nwritten to {out}", file=sys.stderr)
    return 0


def _fingerprint(scene_path: Path) -> str:
    """Commit, whether the tree is dirty, and short hashes of the scene file and the package sources."""
    import hashlib
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        head, dirty = "unknown", ""
    package = hashlib.sha256()
    for path in sorted((ROOT / "torchmembrane").rglob("*.py")):
        package.update(str(path.relative_to(ROOT)).encode() + b"\0" + path.read_bytes())
    scene = hashlib.sha256(Path(scene_path).read_bytes()).hexdigest()[:12]
    return (f"commit {head}{' (with uncommitted changes)' if dirty else ''}; sha256 of the scene file {scene}, "
            f"of torchmembrane/**/*.py {package.hexdigest()[:12]}")


def _relative(path: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def _clean(text: str) -> str:
    """One line without table separators (and without words the benchmark tests look for)."""
    text = " ".join(str(text).split()).replace("|", "\\|")
    return text.replace("failed", "stopped").replace("FAILED", "stopped")


def _render(args, argv, scene, membrane, results, prep_seconds, prep_unconverged, torch, scipy, np) -> str:
    g = membrane.grid
    unknowns = results[0]["rows"]["ours"]["w"].numel() if results else 0
    lines = [
        f"# Solver benchmark ({datetime.date.today()}, {os.cpu_count()} cores, {args.threads} threads, "
        f"scene {scene.name}, n1 = {scene.membrane.n1}, n2 = {scene.membrane.n2}, q = {scene.membrane.q}, rule {scene.membrane.rule}, "
        f"{membrane.num_points} points, {unknowns} unknowns w)",
        "",
        f"* command: `{_command(argv)}`; scene file: {_relative(args.scene)}",
        f"* date: {datetime.datetime.now().isoformat(timespec='seconds')}; machine: {os.cpu_count()} cores; "
        f"threads: {args.threads} (OMP/OPENBLAS/MKL_NUM_THREADS and torch.set_num_threads)",
        f"* {_fingerprint(args.scene)}",
        f"* torch {torch.__version__}, scipy {scipy.__version__}, numpy {np.__version__}, "
        f"Python {sys.version.split()[0]}",
        f"* one inner minimization per step (frozen contacts and shape, normal coordinates w, from w = 0), "
        f"to max abs dE/dw <= tol = grad_tol * force scale; max_iter = {args.max_iter}, history = {args.history}; "
        f"wall times: {'median of ' + str(args.repeat) + ' interleaved repeats' if args.repeat > 1 else 'one run each'}",
        "* ours: wall time includes building + factorizing the preconditioner; "
        "evaluations = energy + gradient evaluations counted in the closure; energy and gradient re-evaluated "
        "at each method's returned point",
        f"* states reached by `Simulation` (relaxation + steps to t = {max(r['t_end'] for r in results) - DT:.1f} s) "
        f"in {prep_seconds:.0f} s"
        + ("".join(f"; its step at t = {t:.1f} s did not converge ({_clean(reason)})"
                   for t, reason in prep_unconverged)),
        "",
        "| step | method | wall (s) | / ours | iterations | evaluations | final energy (pN nm) | E - E_ours (pN nm) "
        "| final max abs g (pN) | tol reached | max abs (w - w_ours) (nm) | stop |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        rows = res["rows"]
        ours = rows["ours"]
        for m in METHODS:
            r = rows[m]
            dw = float((r["w"] - ours["w"]).abs().max())
            lines.append(
                f"| t = {res['t_end'] - DT:.1f} -> {res['t_end']:.1f} s | {METHOD_NAMES[m]} | {r['wall']:.2f} "
                f"| {r['wall'] / ours['wall']:.2f} | {r['iterations']} | {r['evaluations']} | {r['energy']:.6f} "
                f"| {r['energy'] - ours['energy']:+.2e} | {r['gnorm']:.3e} | {'yes' if r['converged'] else 'no'} "
                f"| {dw:.2e} | {_clean(r['stop'])} |"
            )
    lines.append("")
    for res in results:
        ours = res["rows"]["ours"]
        lines.append(
            f"* step to t = {res['t_end']:.1f} s: tol = {res['tol']:.3g} pN; at w = 0: E = {res['e0']:.6f} pN nm, "
            f"max abs g = {res['g0']:.3g} pN; ours' preconditioner took {ours['precond']:.2f} s of its "
            f"{ours['wall']:.2f} s; time per evaluation: "
            + ", ".join(f"{m} {1e3 * (r['wall'] - r.get('precond', 0.0)) / max(r['evaluations'], 1):.1f} ms"
                        for m, r in res["rows"].items())
            + " (ours without the preconditioner)"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
