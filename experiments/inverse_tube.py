"""Recover the bending modulus and the tension from a measured tube, with implicit gradients.

    python experiments/inverse_tube.py --out DIR [--n 9] [--heights 10 20 30 40] [--noise 0]
                                       [--max-iter 20] [--seed 0] [--unknowns control_points]
                                       [--profiles every] [--force-sigma 0.1] [--force-noise 0]
                                       [--errors-only]

The "measurement": the tube scene with free xyz control points (experiments/tube_probe.py,
``tube_scene(..., unknowns="control_points")``: a 500 x 500 nm sheet under tension, 24 tethered
anchors, both edges held, the conformal regularity; an obstacle pushed up from the centre), run by
the ordinary time loop (torchmembrane.simulation.simulate: the relaxation, then one step of 1 s per
height, the obstacle's prescribed motion raising it to each of ``--heights`` in turn; Newton solves
to 5e-9 of the force scale) at a hidden kappa = 82 pN nm and sigma = 0.02 pN/nm, gives

* the force-height curve F(z_k): the obstacle's force on the membrane in the record of each step, pN;
* the radius profile R_kj at every height z_k (``--profiles every``, the default; ``last``: at the last
  height only): the mean distance from the axis of the membrane at the levels z_kj = f_j z_k
  (f_j = 0.3 .. 0.8), each a surface integral with a Gaussian window of 3 nm,
      R_kj = int rho K(z - z_kj) dA / int K(z - z_kj) dA,
  plus, with ``--noise``, Gaussian noise of that many nm on every R_kj.  A pulling experiment films
  the tube as it rises; the profiles of the lower heights are what pins sigma under noise (the last
  profile alone leaves it 10 % off at 1 nm of noise, docs/model.md), and more heights are more frames
  (``--heights`` 10 to 40 every 2.5 nm: sigma's standard error 2.3 % at 1 nm, against 4.0 % for four);
* with ``--force-noise``, Gaussian noise of that many pN on every F_k.

The fit starts 30 % off (kappa 1.3 kappa_true, sigma 0.7 sigma_true) and minimizes

    L = sum_k (F_k - F_k^m)^2 / s_F^2 + sum_kj (R_kj - R_kj^m)^2 / (1 nm)^2

each observation weighted by its uncertainty: s_F = ``--force-sigma`` (default 0.1 pN, the force
resolution of an optical trap pulling a tether, Neuman & Block, Rev. Sci. Instrum. 75:2787, 2004;
1 pN let the fit give up half a pN of force to fit the radii' noise), 1 nm for the radii

over u = 5 (ln kappa, ln sigma) with torch.optim.LBFGS (strong Wolfe), every evaluation a full
trajectory of solves of the same scene with the same solver and settings (torchmembrane.implicit.
Equilibrium, each step from the last, the obstacles where the step's record puts them) whose
gradient comes from the implicit function theorem (one adjoint solve per step).  With control-point
unknowns the equilibrium is a stationary point of the energy in X, one point whatever the path
(docs/implicit.md, "What is held"), so the fit's solves land where the time loop's did:
``loss_at_truth``, the fit's loss at the hidden values against the noiseless measurement, says by
how much they differ.  At the default n = 9 (62 nm cells) the obstacle pulls a tent, not yet a tube
of radius R0.

``--unknowns normal`` is the former mode: the tube probe's normal displacements (no
re-parametrization), whose re-based solver lands on a path-dependent point, so every step of the
fit and of the measurement is solved in a chart held at a reference (the scene's own trajectory at
the starting guess, torchmembrane.implicit.chart), and the measurement is not one the time loop makes.

Writes DIR/summary.json (kappa_true, sigma_true, kappa_fit, sigma_fit in pN nm and pN/nm; fd_rel_error,
the largest relative difference between the implicit gradient and central differences of full
trajectories at the start; gradient_cost, one gradient's wall time over one forward trajectory's;
loss_at_truth; rel_std_per_nm, the relative standard errors of kappa and sigma that 1 nm of noise on the
radii and s_F of noise on the forces give the fit, from the implicit Jacobian at the fit;
rel_std_per_nm_windowed, the same fit's if the radii's noise were shared as their windows overlap
(standard_errors: levels 1 nm apart under 3 nm windows are one measurement, not two); wall_time in s;
the loss history, the measured and fitted curves) and DIR/inverse_tube.png.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import scipy.linalg
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tube_probe import KAPPA, L, SIGMA, UNKNOWNS, tube_scene  # noqa: E402

from torchmembrane.implicit import Equilibrium, directional_difference  # noqa: E402
from torchmembrane.implicit.finite_difference import relative_error  # noqa: E402
from torchmembrane.implicit.residual import evaluate_with  # noqa: E402
from torchmembrane.simulation.build import build  # noqa: E402
from torchmembrane.simulation.loop import simulate  # noqa: E402
from torchmembrane.simulation.scene import Scene  # noqa: E402

LEVELS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8)  # radius levels, fractions of each profiled height
FORCE_SIGMA = 0.1  # pN, the forces' uncertainty in the loss (module docstring)
WINDOW = 3.0  # nm, the Gaussian window of a level
SCALE = 5.0  # the unknowns are u = SCALE ln theta: LBFGS's first step, of unit length in u, moves ln theta by 0.2
START_OFF = (1.3, 0.7)  # the fit starts at kappa 1.3 kappa_true, sigma 0.7 sigma_true
# Newton's method with the exact Hessian, to the round-off floor: the finite differences need it
SOLVER = dict(method="newton", newton_shift=1e-12, grad_tol=5e-9, fixed_point_tol=1e-8, max_outer=300,
              reparametrize=False)


def scene_of(n: int, heights, unknowns: str) -> Scene:
    """The tube scene whose obstacle rises from z = -2 nm to heights[k] at t = k + 1 s, steps of 1 s, tight solves."""
    data = tube_scene(n, 10.0, float(heights[-1]), unknowns=unknowns).to_dict()
    z = [data["obstacles"][0]["position"][2]] + [float(h) for h in heights]
    data["obstacles"][0]["motion"] = {"kind": "piecewise_velocity", "times": [float(k) for k in range(len(heights))],
                                      "velocities": [[0.0, 0.0, b - a] for a, b in zip(z, z[1:])]}
    data["time"] = {"dt": 1.0, "t_end": float(len(heights)), "refine_events": False}
    data["solver"].update(SOLVER)
    return Scene.from_dict(data)


def measure(scene: Scene) -> tuple[torch.Tensor, list, list]:
    """The ordinary time loop on ``scene`` (at its own kappa and sigma): (forces (K,) pN from the records of the
    steps after the relaxation, the obstacle positions of each step [(M, 3)], the control points of each step)."""
    run = build(scene)
    records, shapes = [], []
    for rec in simulate(run):
        records.append(rec)
        shapes.append(run.membrane.control_points.detach().clone())
    records, shapes = records[1:], shapes[1:]  # the first record is the relaxation at t = 0
    for rec in records:
        if not rec.converged or rec.events:
            raise RuntimeError(f"the measurement's step {rec.step} did not converge or had events: {rec.reason}")
    forces = torch.tensor([rec.obstacle_forces[0] for rec in records], dtype=torch.float64)
    positions = [torch.tensor(rec.obstacle_positions, dtype=torch.float64) for rec in records]
    return forces, positions, shapes


class TubeModel:
    """The trajectory of ``scene`` through the obstacle positions as a differentiable function of (kappa, sigma).

    Args:
        scene: the scene (scene_of), its solver settings those of every solve.
        heights: (K,) obstacle heights in nm, in order.
        hold_chart: every step in a chart held at a reference (normal unknowns; :meth:`set_references`
            first), else every step from the last.
        profiles: "every" (a radius profile at every height) or "last" (at the last height only).
        force_sigma: pN, the forces' uncertainty, their weight in the loss (loss_of).
    """

    def __init__(self, scene: Scene, heights, hold_chart: bool = False, profiles: str = "every",
                 force_sigma: float = FORCE_SIGMA):
        self.run = build(scene)
        self.problem = self.run.problem
        self.heights = list(heights)
        self.held = hold_chart
        self.profiled = list(range(len(self.heights))) if profiles == "every" else [len(self.heights) - 1]
        self.force_sigma = force_sigma
        names = ["bending.mu_bend", "tension.sigma", "obstacles.points"]
        self.equilibrium = Equilibrium(self.problem, self.run.settings, names, hold_chart=self.held)
        self.flat = self.run.membrane.control_points.detach().clone()
        start = self.run.obstacles.points.clone()
        self.positions = []  # the obstacles at each step, (M, 3) each
        for z in self.heights:
            points = start.clone()
            points[0, 2] = z
            self.positions.append(points)
        self.references = None  # the held charts' base shapes, one per height

    def trajectory(self, kappa: torch.Tensor, sigma: torch.Tensor, equilibrium: Equilibrium | None = None) -> list:
        """[(X_k, contact points of X_k)] for every step: each in its held chart (``hold_chart``), else from the
        last; ``equilibrium``: another solver of the problem instead, each step from the last (set_references).

        Nothing is carried back through the start of a step: with control points the equilibrium does not
        depend on it, and a held chart's base is a constant."""
        solve = self.equilibrium if equilibrium is None else equilibrium
        out, x = [], self.flat
        for k, points in enumerate(self.positions):
            theta = {"bending.mu_bend": kappa, "tension.sigma": sigma, "obstacles.points": points}
            held = self.held and equilibrium is None
            x = solve(theta, self.references[k] if held else x.detach())
            out.append((x, self.problem.contact))
        return out

    def set_references(self, kappa: float, sigma: float) -> None:
        """The held charts (normal unknowns): the scene's own trajectory (re-based solves) at (kappa, sigma)."""
        rebased = Equilibrium(self.problem, self.run.settings, self.equilibrium.names)
        with torch.no_grad():
            states = self.trajectory(torch.tensor(kappa, dtype=torch.float64),
                                     torch.tensor(sigma, dtype=torch.float64), rebased)
        self.references = [x.detach().clone() for x, _ in states]

    def forces(self, states) -> torch.Tensor:
        """(K,) the obstacle's push at each state, pN, differentiable in the states."""
        problem, mem = self.problem, self.run.membrane
        mu_push = problem.energy.terms["push"].mu_push
        forces = []
        for x, contact in states:
            at = evaluate_with(problem, x, lambda: mem.evaluate_points(contact.basis))
            d = ((at.points[0] - contact.images[0]) * at.normals[0]).sum()  # the obstacle's distance at s*
            forces.append(2 * mu_push * torch.clamp(-d, min=0.0))
        return torch.stack(forces)

    def radii(self, x: torch.Tensor, height: float) -> torch.Tensor:
        """(J,) the radius profile of the shape ``x`` (control points) at the levels f_j height, nm,
        differentiable in x."""
        geo = evaluate_with(self.problem, x, lambda: self.run.membrane(second_order=False))
        rho = torch.linalg.vector_norm(geo.points[:, :2] - L / 2, dim=1)
        radii = []
        for f in LEVELS:
            window = torch.exp(-0.5 * ((geo.points[:, 2] - f * height) / WINDOW) ** 2) * geo.weights
            radii.append((window * rho).sum() / window.sum())
        return torch.stack(radii)

    def profiles(self, shapes) -> torch.Tensor:
        """(len(profiled) * J,) the radius profiles of the profiled steps' shapes (control points), nm."""
        return torch.cat([self.radii(shapes[k], self.heights[k]) for k in self.profiled])

    def observe(self, states) -> tuple[torch.Tensor, torch.Tensor]:
        """(forces (K,) pN, radii (len(profiled) * J,) nm of the profiled states), differentiable in the states."""
        return self.forces(states), self.profiles([x for x, _ in states])


def loss_of(forces, radii, measured, force_sigma: float = FORCE_SIGMA) -> torch.Tensor:
    """sum ((F - F^m) / s_F)^2 + sum (R - R^m)^2 / (1 nm)^2."""
    f_m, r_m = measured
    return (((forces - f_m) / force_sigma) ** 2).sum() + ((radii - r_m) ** 2).sum()


def fit(model: TubeModel, measured, start, max_iter: int, echo=print) -> dict:
    """LBFGS over (ln kappa, ln sigma) from ``start``; the fitted values, the history and the gradient costs."""
    log_theta = torch.tensor([SCALE * math.log(start[0]), SCALE * math.log(start[1])], dtype=torch.float64,
                             requires_grad=True)
    optimizer = torch.optim.LBFGS([log_theta], lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-12, tolerance_change=1e-14, history_size=10)
    history, costs = [], []

    def closure():
        optimizer.zero_grad()
        begin = time.perf_counter()
        theta = torch.exp(log_theta / SCALE)
        states = model.trajectory(theta[0], theta[1])
        forward = time.perf_counter() - begin
        loss = loss_of(*model.observe(states), measured, model.force_sigma)
        begin = time.perf_counter()
        loss.backward()
        costs.append((time.perf_counter() - begin) / forward)
        history.append({"loss": float(loss.detach()), "kappa": float(theta[0].detach()), "sigma": float(theta[1].detach())})
        echo(f"evaluation {len(history):3d}: loss {history[-1]['loss']:.4e}  kappa {history[-1]['kappa']:.4f} pN nm  "
             f"sigma {history[-1]['sigma']:.6f} pN/nm")
        return loss

    optimizer.step(closure)
    kappa, sigma = (float(v) for v in torch.exp(log_theta.detach() / SCALE))
    return {"kappa": kappa, "sigma": sigma, "history": history, "costs": costs}


def check_gradient(model: TubeModel, measured, start, step: float = 1e-3) -> tuple[float, float]:
    """(largest relative error of the implicit gradient against central differences of full trajectories,
    one gradient's wall time over one forward trajectory's), at ``start``."""
    values = [torch.tensor(v, dtype=torch.float64) for v in start]
    theta = [v.clone().requires_grad_(True) for v in values]
    begin = time.perf_counter()
    states = model.trajectory(theta[0], theta[1])
    forward = time.perf_counter() - begin
    loss = loss_of(*model.observe(states), measured, model.force_sigma)
    begin = time.perf_counter()
    grads = torch.autograd.grad(loss, theta)
    cost = (time.perf_counter() - begin) / forward

    def full(v):
        with torch.no_grad():
            return float(loss_of(*model.observe(model.trajectory(v[0], v[1])), measured, model.force_sigma))

    worst = 0.0
    for i in range(2):
        direction = [torch.zeros_like(v) for v in values]
        direction[i] = torch.ones_like(values[i])
        fd = directional_difference(full, values, direction, step * float(values[i]))
        worst = max(worst, relative_error(float(grads[i]), fd))
    return worst, cost


def observation_jacobian(model: TubeModel, kappa: float, sigma: float) -> tuple[np.ndarray, int]:
    """(J (K + J_r, 2), K): the implicit Jacobian of the observations (forces, then radii) in (ln kappa, ln sigma)
    at (kappa, sigma), one backward pass per observation; K the number of forces."""
    theta = [torch.tensor(v, dtype=torch.float64, requires_grad=True) for v in (kappa, sigma)]
    forces, radii = model.observe(model.trajectory(*theta))
    rows = []
    for value in torch.cat([forces, radii]):
        grads = torch.autograd.grad(value, theta, retain_graph=True)
        rows.append([float(g * t.detach()) for g, t in zip(grads, theta)])  # d/d ln theta = theta d/d theta
    return np.asarray(rows), len(forces)


def window_correlation(model: TubeModel) -> np.ndarray:
    """(J_r, J_r) the correlation of the radii's noise if it came from white noise along z averaged by the
    levels' windows: exp(-(z_i - z_j)^2 / (4 w^2)) within one height's profile (the same image), 0 across
    heights (different frames)."""
    blocks = []
    for k in model.profiled:
        z = np.asarray(LEVELS) * model.heights[k]
        blocks.append(np.exp(-((z[:, None] - z[None, :]) ** 2) / (4 * WINDOW ** 2)))
    return scipy.linalg.block_diag(*blocks)


def standard_errors(model: TubeModel, kappa: float, sigma: float, force_sigma: float = FORCE_SIGMA,
                    jacobian=None) -> dict:
    """The relative standard errors (std of ln kappa, std of ln sigma) of the fit, linearized at (kappa, sigma),
    with W = diag(1 / s_i^2) the loss's weights (1 nm for a radius, ``force_sigma`` for a force):

    * ``"independent"``: noise of s_i on every observation, independent (the example's noise):
      cov = (J^T W J)^-1;
    * ``"windowed"``: the same fit if the radii's noise (1 nm each) were correlated as their windows overlap
      (window_correlation, C): the sandwich cov = A^-1 J^T W C W J A^-1, A = J^T W J.  Levels closer than
      the windows' width share their noise, so counting them as independent overstates what they say.
    """
    jac, k = observation_jacobian(model, kappa, sigma) if jacobian is None else jacobian
    weights = np.r_[np.full(k, force_sigma ** -2.0), np.ones(len(jac) - k)]
    wj = weights[:, None] * jac
    a_inv = np.linalg.inv(jac.T @ wj)
    noise = scipy.linalg.block_diag(np.eye(k) * force_sigma ** 2, window_correlation(model))
    sandwich = a_inv @ (wj.T @ noise @ wj) @ a_inv
    return {"independent": tuple(float(v) for v in np.sqrt(np.diag(a_inv))),
            "windowed": tuple(float(v) for v in np.sqrt(np.diag(sandwich)))}


def figure(path: Path, model: TubeModel, measured, fitted, start_curves, history, unknowns: str) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13.0, 4.0))
    ax = fig.add_subplot(1, 3, 1)
    ax.plot(model.heights, measured[0].numpy(), "ko", label="measured")
    ax.plot(model.heights, start_curves[0].numpy(), "C1--", label="start")
    ax.plot(model.heights, fitted[0].numpy(), "C0-", label="fit")
    ax.set(xlabel="obstacle height z (nm)", ylabel="force F (pN)", title="force-height curve")
    ax.legend()
    ax = fig.add_subplot(1, 3, 2)
    j = len(LEVELS)
    for i, k in enumerate(model.profiled):
        levels, part = np.asarray(LEVELS) * model.heights[k], slice(i * j, (i + 1) * j)
        first = i == 0
        ax.plot(levels, measured[1][part].numpy(), "ko", label="measured" if first else None)
        ax.plot(levels, start_curves[1][part].numpy(), "C1--", label="start" if first else None)
        ax.plot(levels, fitted[1][part].numpy(), "C0-", label="fit" if first else None)
    profiled = [model.heights[k] for k in model.profiled]
    heights = (", ".join(f"{h:g}" for h in profiled) if len(profiled) <= 5  # a longer list overruns the title
               else f"{len(profiled)} heights, {profiled[0]:g}-{profiled[-1]:g}")
    ax.set(xlabel="level z (nm)", ylabel="radius R (nm)", title=f"radius profiles at z = {heights} nm")
    ax.legend()
    ax = fig.add_subplot(1, 3, 3)
    ax.semilogy([h["loss"] for h in history], "o-", ms=3)
    ax.set(xlabel="evaluation", ylabel="loss", title=f"loss history (LBFGS), {unknowns} unknowns")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--n", type=int, default=9, help="grid points per side")
    parser.add_argument("--heights", type=float, nargs="+", default=[10.0, 20.0, 30.0, 40.0], help="nm")
    parser.add_argument("--noise", type=float, default=0.0, help="nm of Gaussian noise on the measured radii")
    parser.add_argument("--force-noise", type=float, default=0.0, help="pN of Gaussian noise on the measured forces")
    parser.add_argument("--force-sigma", type=float, default=FORCE_SIGMA,
                        help="pN, the forces' uncertainty: their weight in the loss against 1 nm for a radius")
    parser.add_argument("--max-iter", type=int, default=20, help="LBFGS iterations")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--unknowns", choices=UNKNOWNS, default="control_points",
                        help="control_points: the measurement by the ordinary time loop; normal: the former mode, "
                             "measurement and fit in held charts")
    parser.add_argument("--profiles", choices=("every", "last"), default="every",
                        help="the radius profile at every height, or at the last only")
    parser.add_argument("--errors-only", action="store_true",
                        help="no fit: the standard errors of this design at the hidden values (DIR/errors.json)")
    args = parser.parse_args(argv)
    if args.n < 5:
        parser.error(f"--n must be at least 5, got {args.n}")
    if not all(b > a for a, b in zip(args.heights, args.heights[1:])) or args.heights[0] <= 0:
        parser.error(f"--heights must be positive and increasing, got {args.heights}")
    if args.noise < 0:
        parser.error(f"--noise must be >= 0, got {args.noise}")
    if args.force_noise < 0:
        parser.error(f"--force-noise must be >= 0, got {args.force_noise}")
    if not args.force_sigma > 0:
        parser.error(f"--force-sigma must be > 0, got {args.force_sigma}")
    torch.set_num_threads(1)
    begin = time.perf_counter()
    scene = scene_of(args.n, args.heights, args.unknowns)  # at the hidden kappa and sigma of the tube scene
    model = TubeModel(scene, args.heights, hold_chart=args.unknowns == "normal", profiles=args.profiles,
                      force_sigma=args.force_sigma)
    start = (START_OFF[0] * KAPPA, START_OFF[1] * SIGMA)
    hidden = (torch.tensor(KAPPA, dtype=torch.float64), torch.tensor(SIGMA, dtype=torch.float64))
    if args.unknowns == "control_points":  # the measurement: the ordinary time loop at the hidden values
        forces, model.positions, shapes = measure(scene)
        with torch.no_grad():
            radii = model.profiles(shapes)
    else:  # the equilibria at the hidden values, in the charts of the scene's own trajectory at the starting guess
        model.set_references(*start)
        with torch.no_grad():
            forces, radii = model.observe(model.trajectory(*hidden))
    if args.errors_only:  # a design's standard errors, independent and windowed, without fitting
        errors = standard_errors(model, KAPPA, SIGMA, args.force_sigma)
        report = {"heights": args.heights, "n": args.n, "force_sigma": args.force_sigma,
                  "rel_std_per_nm": dict(zip(("kappa", "sigma"), errors["independent"])),
                  "rel_std_per_nm_windowed": dict(zip(("kappa", "sigma"), errors["windowed"])),
                  "wall_time": time.perf_counter() - begin}
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "errors.json").write_text(json.dumps(report, indent=1))
        print(f"at the hidden values, {len(args.heights)} heights: standard errors {errors['independent'][0]:.4f} "
              f"(kappa), {errors['independent'][1]:.4f} (sigma); windowed {errors['windowed'][0]:.4f}, "
              f"{errors['windowed'][1]:.4f}; wrote {args.out / 'errors.json'}")
        return report
    generator = torch.Generator().manual_seed(args.seed)
    noise = torch.randn(radii.shape, generator=generator, dtype=torch.float64)
    force_noise = torch.randn(forces.shape, generator=generator, dtype=torch.float64)
    measured = ((forces + args.force_noise * force_noise).detach(), (radii + args.noise * noise).detach())
    print(f"measured: forces {[round(float(f), 4) for f in forces]} pN, radii {[round(float(r), 2) for r in radii]} nm")
    with torch.no_grad():  # the fit's model at the hidden values against the noiseless measurement
        loss_at_truth = float(loss_of(*model.observe(model.trajectory(*hidden)), (forces, radii), model.force_sigma))
    print(f"the fit's loss at the hidden values against the noiseless measurement: {loss_at_truth:.2e}")
    fd_error, cost = check_gradient(model, measured, start)
    print(f"implicit gradient against central differences of full trajectories: {fd_error:.2e}; "
          f"one gradient costs {cost:.3f} forward trajectories")
    with torch.no_grad():
        start_curves = model.observe(model.trajectory(*(torch.tensor(v, dtype=torch.float64) for v in start)))
    result = fit(model, measured, start, args.max_iter)
    with torch.no_grad():
        fitted = model.observe(model.trajectory(torch.tensor(result["kappa"], dtype=torch.float64),
                                                torch.tensor(result["sigma"], dtype=torch.float64)))
    errors = standard_errors(model, result["kappa"], result["sigma"], args.force_sigma)
    spread, windowed = errors["independent"], errors["windowed"]
    print(f"1 nm of noise on the radii and {args.force_sigma:g} pN on the forces give the fit a relative standard "
          f"error of {spread[0]:.3f} in kappa and {spread[1]:.3f} in sigma; {windowed[0]:.3f} and {windowed[1]:.3f} "
          "if the radii's noise were correlated through their windows")
    summary = {
        "kappa_true": KAPPA, "sigma_true": SIGMA, "kappa_fit": result["kappa"], "sigma_fit": result["sigma"],
        "kappa_rel_error": abs(result["kappa"] / KAPPA - 1), "sigma_rel_error": abs(result["sigma"] / SIGMA - 1),
        "fd_rel_error": fd_error, "gradient_cost": cost,
        "gradient_cost_fit": float(np.median(result["costs"])), "loss_at_truth": loss_at_truth,
        "rel_std_per_nm": {"kappa": spread[0], "sigma": spread[1]},
        "rel_std_per_nm_windowed": {"kappa": windowed[0], "sigma": windowed[1]},
        "n": args.n, "heights": args.heights, "noise": args.noise, "force_noise": args.force_noise,
        "force_sigma": args.force_sigma, "seed": args.seed, "unknowns": args.unknowns,
        "profiles": args.profiles, "start": {"kappa": start[0], "sigma": start[1]},
        "measured": {"forces": measured[0].tolist(), "radii": measured[1].tolist()},
        "fitted": {"forces": fitted[0].tolist(), "radii": fitted[1].tolist()},
        "loss_history": result["history"],
    }
    args.out.mkdir(parents=True, exist_ok=True)
    figure(args.out / "inverse_tube.png", model, measured, fitted, start_curves, result["history"], args.unknowns)
    summary["wall_time"] = time.perf_counter() - begin
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"kappa {result['kappa']:.4f} (true {KAPPA}), sigma {result['sigma']:.6f} (true {SIGMA}); "
          f"{summary['wall_time']:.0f} s; wrote {args.out / 'summary.json'} and inverse_tube.png")
    return summary


if __name__ == "__main__":
    main()
