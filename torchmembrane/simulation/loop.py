"""The quasistatic time loop: one fixed-point solve per step, then tether rupture.

Per time step (paper section 2-3.1):

1. the obstacles move to their prescribed positions;
2. :func:`solve` finds the local minimum near the previous shape.  Its outer loop is
   the fixed point M* -> argmin E(M*)[.]: every outer iteration freezes M* (for Pull
   and Volume) and re-projects the contact points, then runs the preconditioned
   L-BFGS from there.  The unknowns (``settings.coordinates``, see
   simulation.coordinates) are re-based at every outer iteration, so their directions
   follow the shape; the preconditioner is built at the first outer iteration and
   again only after an inner solve that ran out of iterations, otherwise it is mapped
   to the re-based unknowns (a cheap sparse product and LU); the quasi-Newton memory
   starts afresh with it.  A tangential
   friction's reference is the shape at the start of the solve.  The solve stops when
   the largest gradient component is below ``grad_tol`` times the scene's force scale
   (the inner L-BFGS stops at half of it) and no contact point moved more than
   ``contact_tol``;
3. tethers whose tension exceeds F_max break (all of them at once), the optimizer
   forgets its memory and the membrane flows on to the next local minimum; this
   repeats until no tether breaks.

Every step yields a :class:`StepRecord`.  With ``refine_events`` the step is cut into
``refine_substeps`` while a tether is above ``refine_fraction`` of F_max, so the
rupture time is resolved more finely than dt, and into as many as it takes for the
obstacle of an engaged tether (0 < d < d_c = F_max / k) to move at most d_c / 2 per
step: a longer move can carry the descent past the cap, where the tether exerts no
force, and break it although its equilibrium tension is below F_max.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import torch

from .. import _checks
from ..optim import PreconditionedLBFGS
from .coordinates import ControlPointCoordinates, NormalCoordinates
from .problem import QuasistaticProblem

COORDINATES = {"normal": NormalCoordinates, "control_points": ControlPointCoordinates}


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Tolerances and budgets of one quasistatic solve.

    Attributes:
        grad_tol: |dE/dX|_inf <= grad_tol * force_scale at convergence (dimensionless).
        contact_tol: largest move of a contact point (nm, parameter space) at convergence.
        max_outer: outer (fixed-point) iterations.
        max_inner: L-BFGS iterations per outer iteration.
        history: L-BFGS memory.
        coordinates: the unknowns, ``"control_points"`` (free xyz control points, the
            paper's formulation) or ``"normal"`` (normal displacements of the control
            points, re-based every outer iteration; see simulation.coordinates).
        predictor: before each step, move the membrane at every engaged tether (0 < d < d_c)
            with its obstacle (``QuasistaticProblem.follow_engaged_tethers``).  Without it a
            tether pulled 10 nm in one step starts the solve past its cap d_c = F_max / k,
            where it exerts no force, and breaks at once although its equilibrium tension
            is below F_max.  (A secant predictor for the whole shape was tried and dropped:
            it extrapolated the soft modes of the free edges and broke pins at the reversal.)
    """

    grad_tol: float = 1e-4
    contact_tol: float = 1e-2
    max_outer: int = 30
    max_inner: int = 40
    history: int = 10
    coordinates: str = "control_points"
    predictor: bool = True

    def __post_init__(self):
        if self.coordinates not in COORDINATES:
            raise ValueError(f"coordinates must be one of {sorted(COORDINATES)}, got {self.coordinates!r}")
        _checks.positive("grad_tol", self.grad_tol)
        _checks.positive("contact_tol", self.contact_tol)
        for name in ("max_outer", "max_inner", "history"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


@dataclasses.dataclass
class SolveSummary:
    """Work and outcome of :func:`solve` (and its rupture re-solves)."""

    converged: bool = False
    reason: str = ""
    outer_iterations: int = 0
    iterations: int = 0
    evaluations: int = 0
    line_search_steps: int = 0
    grad_norm: float = math.nan

    def add(self, other: "SolveSummary") -> None:
        self.converged, self.reason, self.grad_norm = other.converged, other.reason, other.grad_norm
        for name in ("outer_iterations", "iterations", "evaluations", "line_search_steps"):
            setattr(self, name, getattr(self, name) + getattr(other, name))


@dataclasses.dataclass
class StepRecord:
    """What happened in one time step (all plain Python values, for JSON and TensorBoard)."""

    step: int
    time: float
    energy: float
    parts: dict
    converged: bool
    reason: str
    outer_iterations: int
    iterations: int
    evaluations: int
    line_search_steps: int
    grad_norm: float
    ruptures: list
    tethered: int
    area: float
    min_area_ratio: float
    max_area_ratio: float
    obstacle_positions: list
    obstacle_forces: list
    wall_time: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def force_scale(problem: QuasistaticProblem) -> float:
    """The largest external force of the scene in pN (at least 1 pN): F_max, the pull, the tension, the pressure."""
    scale = 1.0
    grid = problem.membrane.grid
    for term in problem.energy.terms.values():
        for attr, factor in (("f_max", 1.0), ("mu_pull", 2 * grid.L1), ("sigma", 2 * grid.L1),
                             ("mu_vol", grid.L1 * grid.L2)):
            if hasattr(term, attr):
                scale = max(scale, getattr(term, attr) * factor)
    return scale


def make_optimizer(problem: QuasistaticProblem, settings: SolverSettings):
    """The unknowns of ``settings.coordinates`` and a PreconditionedLBFGS over them."""
    coords = COORDINATES[settings.coordinates](problem.membrane)
    optimizer = PreconditionedLBFGS([coords.parameter], history=settings.history,
                                    max_iter=settings.max_inner, grad_tol=1e-8)
    optimizer.coordinates = coords
    return optimizer


def solve(problem: QuasistaticProblem, optimizer: PreconditionedLBFGS, settings: SolverSettings) -> SolveSummary:
    """Fixed-point iteration with inner preconditioned L-BFGS solves (see the module docstring).

    ``optimizer`` comes from :func:`make_optimizer` (its ``coordinates`` are the unknowns).
    """
    out = SolveSummary()
    tol = settings.grad_tol * force_scale(problem)
    coords = getattr(optimizer, "coordinates", None) or ControlPointCoordinates(problem.membrane)
    params = coords.parameter
    problem.set_friction_reference()

    def closure():
        return coords.closure(problem.closure)

    group = optimizer.param_groups[0]
    # the inner solve stops at half the outer tolerance, so that the re-freeze of the next outer
    # iteration (which moves the gradient a little) still passes the outer test
    group["grad_tol_abs"] = 0.5 * tol
    hessian, res = None, None
    for outer in range(settings.max_outer + 1):
        moved = problem.freeze()
        coords.rebase()
        total, parts = closure()
        out.evaluations += 1
        grad = params.grad.abs().max().item()
        out.grad_norm = grad
        if not (math.isfinite(grad) and math.isfinite(float(total))):
            bad = [name for name, value in parts.items() if not math.isfinite(float(value))]
            raise FloatingPointError("the energy or its gradient is not finite at the start of an outer iteration"
                                     + (f" (terms: {', '.join(bad)})" if bad else ""))
        if grad <= tol and moved <= settings.contact_tol:
            out.converged, out.reason = True, f"|g| = {grad:.2e} <= {tol:.2e} pN, contacts moved {moved:.1e} nm"
            return out
        if outer == settings.max_outer:
            break
        if hessian is None or not res.converged:  # rebuilt only when the last inner solve ran out of
            hessian = problem.hessian()             # iterations; else re-mapped to the re-based unknowns
        optimizer.set_preconditioner(hessian.factorize(params, reduction=coords.reduction()))
        res = optimizer.step(closure)
        out.outer_iterations += 1
        out.iterations += res.iterations
        out.evaluations += res.evaluations
        out.line_search_steps += res.line_search_steps
    out.converged = False
    out.reason = (f"no convergence in {settings.max_outer} outer iterations (|g| = {out.grad_norm:.2e} pN against "
                  f"{tol:.2e}, contacts moved {moved:.1e} nm against {settings.contact_tol:.1e})")
    return out


def advance(problem: QuasistaticProblem, optimizer: PreconditionedLBFGS, settings: SolverSettings):
    """Solve, then break over-stretched tethers and solve again until none breaks.

    Returns (SolveSummary, list of the indices of the obstacles whose tether broke).
    """
    summary = solve(problem, optimizer, settings)
    tether = problem.tether_term()
    broken_all = []
    while tether is not None:
        with torch.no_grad():
            broken = tether.ruptured(problem.distances(), problem.obstacles.tethered)
        if not bool(broken.any()):
            break
        broken_all += torch.nonzero(broken).flatten().tolist()
        problem.obstacles.untether(broken)
        optimizer.reset()
        summary.add(solve(problem, optimizer, settings))
    return summary, broken_all


def _record(problem, step, t, summary, ruptures, reference_area_element, wall) -> StepRecord:
    with torch.no_grad():
        total, parts = problem()
        geo = problem.membrane()
        ratio = geo.area_element / reference_area_element
        obstacles = problem.obstacles
        forces = problem.obstacle_forces() if "distances" in problem.requires else None
    return StepRecord(
        step=step,
        time=t,
        energy=float(total),
        parts={k: float(v) for k, v in parts.items()},
        converged=summary.converged,
        reason=summary.reason,
        outer_iterations=summary.outer_iterations,
        iterations=summary.iterations,
        evaluations=summary.evaluations,
        line_search_steps=summary.line_search_steps,
        grad_norm=summary.grad_norm,
        ruptures=ruptures,
        tethered=int(obstacles.tethered.sum()) if obstacles is not None else 0,
        area=float(geo.area),
        min_area_ratio=float(ratio.min()),
        max_area_ratio=float(ratio.max()),
        obstacle_positions=obstacles.points.tolist() if obstacles is not None else [],
        obstacle_forces=(forces["push"] - forces["tether"]).tolist() if forces is not None else [],
        wall_time=wall,
    )


def simulate(problem: QuasistaticProblem, motion: Callable[[float], torch.Tensor] | None, *, t_end: float,
             dt: float, settings: SolverSettings = SolverSettings(), refine_events: bool = True,
             refine_fraction: float = 0.8, refine_substeps: int = 4, start_step: int = 0,
             start_time: float = 0.0, relax: bool = True,
             reference_area_element: torch.Tensor | None = None,
             reparametrizer=None) -> Iterator[StepRecord]:
    """Run the quasistatic time loop, yielding a StepRecord per step.

    Args:
        problem: the energy and its frozen state.
        motion: ``motion(t) -> (M, 3)`` obstacle positions at time t (None: fixed obstacles).
        t_end, dt: end time and step (s).
        settings: solver tolerances.
        refine_events: cut steps into ``refine_substeps`` while a tether is above
            ``refine_fraction`` F_max.
        start_step, start_time: where to continue (resume); ``relax`` solves at the start
            time first and yields it as step ``start_step`` (the initial relaxation).
        reference_area_element: (N,) sqrt(a0) of the records' area ratios; default the
            shape at the start (pass the initial shape's when resuming).
        reparametrizer: a :class:`~.remesh.Reparametrizer` run before every time step
            (after the relaxation), or None.
    """
    _checks.positive("t_end", t_end)
    _checks.positive("dt", dt)
    optimizer = make_optimizer(problem, settings)
    if reference_area_element is None:
        with torch.no_grad():
            reference_area_element = problem.membrane().area_element.clone()
    reference = reference_area_element
    t, step = start_time, start_step
    if relax:
        start = time.perf_counter()
        summary, ruptures = advance(problem, optimizer, settings)
        yield _record(problem, step, t, summary, ruptures, reference, time.perf_counter() - start)
    tether = problem.tether_term()
    while t < t_end - 1e-9 * dt:
        h = dt
        if refine_events and tether is not None and problem.obstacles.tethered.any():
            with torch.no_grad():
                d = problem.distances()
                tethered = problem.obstacles.tethered
                load = (tether.force(d, tethered) / tether.f_max_of(d)).max().item()  # tension / F_max
                d_c = tether.breaking_distances(d)
                engaged = tethered & (d > 0) & (d < d_c)
                move = 0.0  # the largest coming move of an engaged tether's obstacle, in units of d_c
                if motion is not None and bool(engaged.any()):
                    step_move = torch.linalg.vector_norm(motion(min(t + dt, t_end)) - problem.obstacles.points, dim=-1)
                    move = float((step_move / d_c)[engaged].max())
            substeps = refine_substeps if load > refine_fraction else 1
            # an engaged tether's obstacle moves at most half the cap length d_c per step
            substeps = max(substeps, math.ceil(move / 0.5))
            h = dt / substeps
        t_new = min(t + h, t_end)
        start = time.perf_counter()
        if reparametrizer is not None:
            reparametrizer.step(problem.membrane)
        if motion is not None:
            new = motion(t_new)
            if settings.predictor:
                problem.follow_engaged_tethers(new)
            problem.obstacles.move_to(new)
        summary, ruptures = advance(problem, optimizer, settings)
        t, step = t_new, step + 1
        yield _record(problem, step, t, summary, ruptures, reference, time.perf_counter() - start)
