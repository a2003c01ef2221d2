"""An equilibrium solve that autograd differentiates by the implicit function theorem.

``X = Equilibrium(problem, settings, ["bending.mu_bend", "tension.sigma"])(theta, start)`` runs the
quasistatic solver (simulation.solver.solve: the fixed point of the frozen shape and the contact
points) from ``start`` with the parameters theta, and returns X* (C1, C2, 3).  Its backward pass never
looks at the optimizer's iterations: for a loss L(X*) it solves one adjoint system

    J^T lambda = V^T dL/dX*,           J = dR/du the fixed point's Jacobian (residual.Linearization),

by GMRES preconditioned by the exact sparse Hessian (adjoint.py), and makes one vector-Jacobian
product, dL/dtheta = -lambda^T dR/dtheta (and dL/dX_prev = -lambda^T dR/dX_prev for the start shape,
through the references a solve sets at its start, such as the tangential friction's).

What is held.  The unknowns are the solver's (``settings.coordinates``) at X*: the control points
themselves, or their displacements along the normals at X* (the chart X = X* + V u, V held at X*),
so with normal coordinates dX*/dtheta = V du/dtheta is the derivative in that chart.  With rigid modes
(``[solver] translate``, ``rotate``) the chart is X = X* + V u + M u_M, the modes' fields M held at X*
too, and the Hessian the bordered [[A, B], [B^T, K]] of the Newton solver (adjoint.bordered).  The frozen
shape M* and the contact points s* are not held: the derivative is that of the fixed point.  The
references of the solve (the friction's r_ref, the start shape) depend on ``start``; the mesh and
conformal regularities' reference (the initial shape) and everything a process changes between the steps
(re-parametrization, predictors, ruptures) are held.  A trajectory is a chain of calls, each started
from the last one's X (:func:`trajectory`), and autograd carries the gradient back through it.

Refusals (errors.EquilibriumError): a forward solve that did not converge, a Hessian that is not
positive definite in the free unknowns, an adjoint system GMRES cannot solve, and a contact closer
than ``branch_tol`` to a change of its terms' branch (Effect.branch_distances: a tether at its cap
or at d = 0, a push at d = 0), where the gradient of one branch would be silently wrong for the other.
"""
from __future__ import annotations

import dataclasses
import time

import torch

from ..simulation.loop import _reset
from ..simulation.solver import make_coordinates, make_optimizer, solve
from .chart import held_coordinates, mode_fields
from .adjoint import bordered, check_definite, solve_adjoint
from .errors import EquilibriumError
from .parameters import Binding
from .residual import Linearization, project

PRECONDITIONER_SHIFT = 1e-12  # the least shift of the exact Hessian's LU (relative to its mean diagonal)


@dataclasses.dataclass
class Statistics:
    """Work of the last forward solve and the last backward pass (seconds, counts)."""

    forward_time: float = 0.0
    backward_time: float = 0.0
    adjoint_products: int = 0
    smallest_eigenvalue: float = float("nan")
    largest_eigenvalue: float = float("nan")
    branch_distance: float = float("inf")
    residual: float = float("nan")


@dataclasses.dataclass
class _Step:
    """What the backward pass of one solve restores: its start, its result, obstacles and parameters."""

    x_prev: torch.Tensor
    x_star: torch.Tensor
    obstacles: dict | None
    values: list


class Equilibrium:
    """X*(theta, start), differentiable in theta and start (see the module docstring).

    Args:
        problem: the QuasistaticProblem (the membrane's current shape is replaced by ``start``).
        settings: the SolverConfig of the solve (tight tolerances make the gradient as precise).
        names: the parameters theta (parameters.Binding), in the order :meth:`__call__` takes them.
        optimizer: the inner optimizer over the unknowns (default the scene's PreconditionedLBFGS).
        branch_tol: nm; refuse a contact closer than this to a branch change of its terms.
        definite_tol: refuse a Hessian whose smallest eigenvalue is below this fraction of its largest.
        rtol: the adjoint system's relative residual.
        check: check the Hessian's definiteness (one dense eigensolve) in every backward pass.
        hold_chart: solve in the chart of the start shape, not re-based (chart.HeldNormalCoordinates):
            for finite differences warm-started at X*, which then measure the implicit gradient's derivative.
    """

    def __init__(self, problem, settings, names, optimizer=None, *, branch_tol: float = 1e-6,
                 definite_tol: float = 1e-10, rtol: float = 1e-10, check: bool = True, hold_chart: bool = False):
        self.problem, self.settings = problem, settings
        self.binding = Binding(problem, names)
        self.names = self.binding.names
        self.coordinates = make_coordinates(problem, settings)
        self.optimizer = optimizer if optimizer is not None else make_optimizer(self.coordinates, settings)
        self.branch_tol, self.definite_tol, self.rtol, self.check = branch_tol, definite_tol, rtol, check
        self.hold_chart = hold_chart
        self.stats = Statistics()

    def __call__(self, theta, start: torch.Tensor | None = None) -> torch.Tensor:
        """X* (C1, C2, 3) from ``start`` (default the current shape) at ``theta`` (dict by name, or a sequence)."""
        values = [theta[name] for name in self.names] if isinstance(theta, dict) else list(theta)
        self.binding.check(values)
        if start is None:
            start = self.problem.membrane.control_points.detach().clone()
        return _EquilibriumFunction.apply(self, start, *values)

    # ------------------------------------------------------------ forward
    def forward_solve(self, start: torch.Tensor, values) -> _Step:
        """Solve from ``start`` at ``values``; the membrane is left at X*."""
        begin = time.perf_counter()
        problem = self.problem
        with torch.no_grad():
            problem.membrane.control_points.copy_(start)
        self.binding.assign(values)
        if self.hold_chart:
            self.coordinates = held_coordinates(problem, self.settings)
            self.optimizer = make_optimizer(self.coordinates, self.settings)
        _reset(self.optimizer)
        with torch.enable_grad():  # autograd.Function.forward runs without grad; the solver needs it
            summary = solve(problem, self.optimizer, self.settings, self.coordinates)
        if not summary.converged:
            raise EquilibriumError(f"the forward solve did not converge ({summary.reason}), so X* is no equilibrium "
                                   "and has no implicit gradient", "not_converged")
        self.summary = summary
        self.stats.forward_time = time.perf_counter() - begin
        obstacles = problem.obstacles.state() if problem.obstacles is not None else None
        return _Step(start.detach().clone(), problem.membrane.control_points.detach().clone(), obstacles,
                     [v.detach().clone() for v in values])

    # ------------------------------------------------------------ backward
    def _restore_step(self, step: _Step) -> None:
        """The problem as at the end of ``step``'s solve: its obstacles, parameters, references, frozen state."""
        problem = self.problem
        if step.obstacles is not None:
            problem.obstacles.load_state(step.obstacles)
        self.binding.assign(step.values)
        with torch.no_grad():
            problem.membrane.control_points.copy_(step.x_prev)
            problem.start_solve()  # the references the solve set at its start
            problem.membrane.control_points.copy_(step.x_star)
        problem.freeze()

    def check_branches(self) -> float:
        """The smallest distance (nm) of a contact from a branch change; EquilibriumError below branch_tol."""
        problem = self.problem
        if problem.contact is None or problem.contact.params.shape[0] == 0:
            return float("inf")
        with torch.no_grad():
            d = problem.distances()
            worst, where = float("inf"), None
            for effect in problem.effects:
                gaps = effect.branch_distances(problem, d)
                if gaps is not None and gaps.numel() and float(gaps.min()) < worst:
                    worst, where = float(gaps.min()), (effect.name, int(gaps.argmin()))
        if worst < self.branch_tol:
            name, i = where
            raise EquilibriumError(
                f"obstacle {i} sits {worst:.2e} nm from a branch change of the {name!r} terms (d = {float(d[i]):.6g} "
                f"nm, branch_tol {self.branch_tol:.1e} nm): the gradient of either branch could be wrong for the "
                "other, so none is given", "branch")
        return worst

    @torch.enable_grad()  # a backward pass runs without grad unless it builds a graph; the residual's needs one
    def gradient(self, step: _Step, grad_x: torch.Tensor, carry: bool):
        """(dL/dX_prev or None, [dL/dtheta]) for dL/dX* = ``grad_x`` at the equilibrium of ``step``."""
        begin = time.perf_counter()
        problem = self.problem
        saved = _snapshot(problem, self.binding)
        try:
            self._restore_step(step)
            self.stats.branch_distance = self.check_branches()
            coords = make_coordinates(problem, self.settings)  # the chart at X* (normals and mode fields at X*)
            directions, reduction, modes = coords.directions(), coords.reduction(), mode_fields(coords)
            hessian = bordered(problem.exact_hessian(directions, reduction, modes=modes))
            if self.check:
                self.stats.smallest_eigenvalue, self.stats.largest_eigenvalue = check_definite(hessian, self.definite_tol)
            precondition = hessian.factorize(step.x_star, shift=PRECONDITIONER_SHIFT)
            lin = Linearization(problem, directions, self.binding, step.values, step.x_prev if carry else None,
                                modes=modes)
            self.stats.residual = float(lin.residual.detach().abs().max())
            rhs = project(grad_x, directions, modes)
            lam, self.stats.adjoint_products = solve_adjoint(lin.transpose_product, rhs, precondition, self.rtol)
            theta, prev = lin.parameter_products(lam)
        finally:
            _restore(problem, self.binding, saved)
        self.stats.backward_time = time.perf_counter() - begin
        theta = [None if g is None else -g for g in theta]
        return (None if prev is None else -prev), theta


def _snapshot(problem, binding: Binding) -> tuple:
    """The problem's buffers and frozen state, and the parameters' values, to put back after a backward pass."""
    tensors = dict(problem.state_dict(keep_vars=True))
    points = problem.membrane.control_points.detach().clone()
    return tensors, points, (problem.contact, problem.frozen_geometry, problem.frozen_boundary), binding.current()


def _restore(problem, binding: Binding, saved: tuple) -> None:
    tensors, points, frozen, values = saved
    for key, value in tensors.items():
        owner_name, _, name = key.rpartition(".")
        owner = problem.get_submodule(owner_name) if owner_name else problem
        if name in owner._buffers and owner._buffers[name] is not value:
            owner._buffers[name] = value
    with torch.no_grad():
        problem.membrane.control_points.copy_(points)
    problem.contact, problem.frozen_geometry, problem.frozen_boundary = frozen
    for (owner, attr), value in zip(binding.owners, values):
        setattr(owner, attr, value)


class _EquilibriumFunction(torch.autograd.Function):
    """forward: the solve; backward: the adjoint (Equilibrium.gradient)."""

    @staticmethod
    def forward(ctx, equilibrium: Equilibrium, start: torch.Tensor, *values: torch.Tensor) -> torch.Tensor:
        ctx.equilibrium = equilibrium
        ctx.step = equilibrium.forward_solve(start, values)
        return ctx.step.x_star.clone()

    @staticmethod
    def backward(ctx, grad_x: torch.Tensor):
        prev, theta = ctx.equilibrium.gradient(ctx.step, grad_x, carry=ctx.needs_input_grad[1])
        if not ctx.needs_input_grad[1]:
            prev = None
        return (None, prev, *theta)


def trajectory(equilibrium: Equilibrium, steps, start: torch.Tensor | None = None) -> list[torch.Tensor]:
    """X_1 .. X_K (each (C1, C2, 3)): step k solves at ``steps[k]`` (theta of that step) from X_{k-1}.

    The obstacles move between the steps through theta (``"obstacles.points"`` of each step, a function
    of whatever parameters the motion has); the start of each solve is the last equilibrium, so the
    gradient of a loss on several X_k is carried back through the steps (the solve's references).
    """
    x = start
    out = []
    for theta in steps:
        x = equilibrium(theta, x)
        out.append(x)
    return out
