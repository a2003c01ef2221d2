"""The quasistatic time loop: one fixed-point solve per step, then tether rupture.

Per time step (paper section 2-3.1):

1. the obstacles move to their prescribed positions;
2. :func:`solve` finds the local minimum near the previous shape.  Its outer loop is
   the fixed point M* -> argmin E(M*)[.]: every outer iteration freezes M* (for Pull
   and Volume) and re-projects the contact points, then runs the preconditioned
   L-BFGS from there.  The tangential friction's reference is the shape at the start
   of the solve (the previous step's), so each step minimises a well-posed energy.
   It stops when the energy gradient is below ``grad_tol`` times the scene's force
   scale and no contact point moved more than ``contact_tol``;
3. tethers whose tension exceeds F_max break (all of them at once), the optimizer
   forgets its memory and the membrane flows on to the next local minimum; this
   repeats until no tether breaks.

Every step yields a :class:`StepRecord`.  With ``refine_events`` the step is cut into
``refine_substeps`` while a tether is above ``refine_fraction`` of F_max, so the
rupture time is resolved more finely than dt.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator

import torch

from .. import _checks
from ..optim import PreconditionedLBFGS
from .problem import QuasistaticProblem


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """Tolerances and budgets of one quasistatic solve.

    Attributes:
        grad_tol: |dE/dX|_inf <= grad_tol * force_scale at convergence (dimensionless).
        contact_tol: largest move of a contact point (nm, parameter space) at convergence.
        max_outer: outer (fixed-point) iterations.
        max_inner: L-BFGS iterations per outer iteration.
        history: L-BFGS memory.
    """

    grad_tol: float = 1e-4
    contact_tol: float = 1e-3
    max_outer: int = 30
    max_inner: int = 40
    history: int = 10

    def __post_init__(self):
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
    """The largest external force of the scene in pN (at least 1 pN): F_max, the pull, the pressure."""
    scale = 1.0
    grid = problem.membrane.grid
    for term in problem.energy.terms.values():
        for attr, factor in (("f_max", 1.0), ("mu_pull", 2 * grid.L1), ("mu_vol", grid.L1 * grid.L2)):
            if hasattr(term, attr):
                scale = max(scale, getattr(term, attr) * factor)
    return scale


def solve(problem: QuasistaticProblem, optimizer: PreconditionedLBFGS, settings: SolverSettings) -> SolveSummary:
    """Fixed-point iteration with inner preconditioned L-BFGS solves (see the module docstring)."""
    out = SolveSummary()
    tol = settings.grad_tol * force_scale(problem)
    params = problem.membrane.control_points
    problem.set_friction_reference()
    for outer in range(settings.max_outer + 1):
        moved = problem.freeze()
        problem.closure()
        out.evaluations += 1
        grad = params.grad.abs().max().item()
        out.grad_norm = grad
        if not math.isfinite(grad):
            raise FloatingPointError("the energy gradient is not finite at an accepted shape")
        if grad <= tol and moved <= settings.contact_tol:
            out.converged, out.reason = True, f"|g| = {grad:.2e} <= {tol:.2e} pN, contacts moved {moved:.1e} nm"
            return out
        if outer == settings.max_outer:
            break
        optimizer.set_preconditioner(problem.preconditioner())
        res = optimizer.step(problem.closure)
        out.outer_iterations += 1
        out.iterations += res.iterations
        out.evaluations += res.evaluations
        out.line_search_steps += res.line_search_steps
    out.converged = False
    out.reason = f"no convergence in {settings.max_outer} outer iterations (|g| = {out.grad_norm:.2e} > {tol:.2e} pN)"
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
             reference_area_element: torch.Tensor | None = None) -> Iterator[StepRecord]:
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
    """
    _checks.positive("t_end", t_end)
    _checks.positive("dt", dt)
    optimizer = PreconditionedLBFGS([problem.membrane.control_points], history=settings.history,
                                    max_iter=settings.max_inner, grad_tol=1e-8)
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
                tension = tether.force(problem.distances(), problem.obstacles.tethered).max().item()
            if tension > refine_fraction * tether.f_max:
                h = dt / refine_substeps
        t_new = min(t + h, t_end)
        start = time.perf_counter()
        if motion is not None:
            problem.obstacles.move_to(motion(t_new))
        summary, ruptures = advance(problem, optimizer, settings)
        t, step = t_new, step + 1
        yield _record(problem, step, t, summary, ruptures, reference, time.perf_counter() - start)
