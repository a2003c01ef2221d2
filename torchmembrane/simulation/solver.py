"""One quasistatic solve: the fixed point of the frozen shape with inner L-BFGS minimizations.

:func:`solve` finds the local minimum near the current shape (paper sections 2-3.1).
Its outer loop is the fixed point M* -> argmin E(M*)[.]: every outer iteration freezes
M* (for Pull and Volume) and re-projects the contact points, then runs the inner
optimizer from there.  The unknowns (``config.coordinates``, see
simulation.coordinates) are re-based at every outer iteration, so their directions
follow the shape; with :class:`~torchmembrane.optim.PreconditionedLBFGS` the
preconditioner is built at the first outer iteration and again only after an inner
solve that ran out of iterations, otherwise it is mapped to the re-based unknowns (a
cheap sparse product and LU); the quasi-Newton memory starts afresh with it.  Every
effect resets what it keeps per solve at its start (a friction's reference).  The
solve stops when the largest gradient component is below ``grad_tol`` times the
scene's force scale (the inner solve stops at half of it) and no contact point that
carries a force moved more than :func:`fixed_point_tolerance` (``fixed_point_tol`` nm, or
``fixed_point_rel`` of the grid spacing; QuasistaticProblem.freeze).

``config.fixed_point_test = "gradient"`` drops the second condition.  Right after a freeze the
contacts are the closest points of the current shape and M* is the current shape, so the
gradient there is the residual of the fixed point itself: the energy reads a contact only
through its distance d_i, which is stationary in the contact point s_i (the closest point), so
by the envelope theorem the gradient at the frozen s_i is that of the energy with the true
distances (tested in tests/test_fixed_point.py).  A contact that still moves, but whose move
no longer changes the forces beyond the tolerance, then does not hold the solve back.

``config.stop_on_cycle`` ends a solve, unconverged, whose contacts cycle (:func:`contact_cycle`, at two
freezes in a row) while |g| is above its tolerance:
an end whose closest point jumps between two places on the surface, each pushed away by the
force put on it, so that the other becomes the closer one.  The frozen-contact fixed point
has no solution there, and the remaining outer iterations would only repeat the cycle
(docs/model.md, "Why steps miss their tolerance").

The optimizer is any closure-based torch optimizer over the unknowns' parameter:
``torch.optim.LBFGS`` works through the same calls (without a preconditioner).

With ``config.method = "newton"`` every outer iteration takes one Newton step instead of an
inner minimization: freeze, re-base, d = -H^-1 g with H the exact sparse Hessian in the
unknowns (QuasistaticProblem.exact_hessian, shifted by at least ``NEWTON_SHIFT`` of its mean
diagonal until definite), then backtracking from t = 1.  The stopping test is the same.
"""
from __future__ import annotations

import dataclasses
import math

import torch

from .. import distance as _distance
from ..optim import PreconditionedLBFGS
from ..optim.closure import DeferredClosure
from ..optim.linesearch import backtracking
from .coordinates import ControlPointCoordinates, NormalCoordinates, TranslatingNormalCoordinates
from .problem import QuasistaticProblem, parameter_moves
from .sections import SolverConfig


# Newton's Levenberg shift, relative to the Hessian's mean diagonal (raised until definite): the soft modes
# of the section 4 scene (eigenvalues ~0.002 pN/nm against a mean diagonal ~3) turned float32's gradient
# noise (~0.1 pN) into nm-sized moves, and 6.1 nm of drift by t = 2 s with 1e-6; 1e-3 gives 2.7 nm in
# float32 and leaves float64 where it was (Hausdorff t0-t2 2.152 against 2.158 nm; docs/hard-cases.md)
NEWTON_SHIFT = 1e-3

# a cycle: the contacts came back within this fraction of their last move to where they were CYCLE_PERIODS
# freezes before.  A converging oscillation with contraction r comes back within |1 + 1/r| of its move, so
# this stops only one with |r| > 0.91, which 20 outer iterations would shrink by no more than 0.91^20 = 0.15
CYCLE_RATIO = 0.1
CYCLE_PERIODS = (2, 3, 4)

# ulps of the energy below which a Newton step's predicted decrease -g . d is round-off: the energy cannot
# judge such a step.  Armijo then accepts tiny steps by chance and the solve stalls where |g| ~ sqrt(ulp(E) k)
# (minimal scene with a translation unknown at grad_tol 1e-9: 1.5e-7 pN for 200 outer iterations, the
# decrease 0.02 ulp of E = -8e3 pN nm).  There, once the contacts have settled, |g| judges the step instead
# (_newton_step).  While they still move, the damping that chance gives is kept: on the inverse tube at
# 40 nm the contact points' fixed point is unstable (moves grew 1.2-fold an outer iteration under whole
# steps) and converges only so
ROUNDOFF_ULPS = 16.0

COORDINATES = {"normal": NormalCoordinates, "control_points": ControlPointCoordinates}


@dataclasses.dataclass
class SolveSummary:
    """Work and outcome of :func:`solve` (and of the re-solves after events)."""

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


def force_scale(problem: QuasistaticProblem) -> float:
    """The largest force of the scene in pN, at least 1 pN: the largest of the effects' force scales."""
    grid = problem.membrane.grid
    return max([1.0] + [effect.force_scale(grid) for effect in problem.effects])


def fixed_point_tolerance(problem: QuasistaticProblem, config: SolverConfig) -> float:
    """The largest contact move (nm) at convergence: fixed_point_rel * min(h1, h2), else fixed_point_tol."""
    if config.fixed_point_rel is not None:
        grid = problem.membrane.grid
        return config.fixed_point_rel * min(grid.h1, grid.h2)
    return config.fixed_point_tol


def cycle_floor(problem: QuasistaticProblem, fixed_tol: float) -> float:
    """Contact moves up to this (nm) are converged for the cycle test: the fixed point's tolerance, but no less than
    the closest points' own precision (distance.PROJECTION_TOL cells), below which a move is the projection's stop."""
    grid = problem.membrane.grid
    return max(fixed_tol, _distance.PROJECTION_TOL * min(grid.h1, grid.h2))


def make_coordinates(problem: QuasistaticProblem, config: SolverConfig):
    """The unknowns of ``config.coordinates`` over the problem's membrane."""
    if config.translate is not None:
        return TranslatingNormalCoordinates(problem.membrane, config.translate, config.rotate, config.rotate_about)
    return COORDINATES[config.coordinates](problem.membrane)


def make_optimizer(coordinates, config: SolverConfig) -> PreconditionedLBFGS:
    """A PreconditionedLBFGS over ``coordinates.parameter`` with the config's memory and budget."""
    return PreconditionedLBFGS([coordinates.parameter], history=config.history, max_iter=config.max_iter,
                               grad_tol=1e-8)


@dataclasses.dataclass
class _Inner:
    converged: bool
    iterations: int
    evaluations: int
    line_search_steps: int
    energy: float = math.nan  # the objective where it stopped (Newton steps)


def _inner_step(optimizer, closure, tol: float) -> _Inner:
    """One inner minimization to |g|_inf <= tol with either optimizer; its work."""
    group = optimizer.param_groups[0]
    if isinstance(optimizer, PreconditionedLBFGS):
        group["grad_tol_abs"] = tol
        optimizer.step(closure)
        res = optimizer.last_result
        return _Inner(res.converged, res.iterations, res.evaluations, res.line_search_steps)
    group["tolerance_grad"] = tol  # torch.optim.LBFGS: a closure that returns the loss alone
    state = optimizer.state[group["params"][0]]
    iters, evals = state.get("n_iter", 0), state.get("func_evals", 0)
    optimizer.step(lambda: closure()[0])
    state = optimizer.state[group["params"][0]]
    done = state["n_iter"] - iters
    return _Inner(done < group["max_iter"], done, state["func_evals"] - evals, 0)


def _newton_step(apply, coords, closure, energy: float, settled: bool = False) -> _Inner:
    """One Newton step from the current point (w = 0 after a rebase): d = -H^-1 g, then backtracking.

    ``apply(g) = H^-1 g`` with H the exact Hessian in the unknowns (QuasistaticProblem.exact_hessian),
    shifted until positive definite; the step starts at t = 1, where the quadratic model has its minimum.
    With ``settled`` (the contacts moved no more than the fixed-point tolerance at the last freeze), a step
    whose predicted decrease is round-off (ROUNDOFF_ULPS) is taken whole if the energy rises by no more and
    |g| at least halves; otherwise, and always while the contacts move, backtracking judges it.

    With an optim.closure.DeferredClosure the trials run their forward pass alone; the settled test
    backpropagates its trial, and a step accepted by backtracking returns with ``params.grad`` None (the
    solve re-freezes and evaluates before it reads a gradient).
    """
    params = coords.parameter
    g = params.grad.detach().reshape(-1).clone()
    d = -apply(g)
    slope = float(torch.dot(g, d))
    if not slope < 0:  # the shifted Hessian is definite, so only round-off gets here
        d, slope = -g, -float(torch.dot(g, g))
    start = params.detach().clone()

    deferred = isinstance(closure, DeferredClosure)  # a trial backpropagates only once accepted
    pending = []

    def phi(t: float) -> float:
        with torch.no_grad():
            params.copy_(start + t * d.view_as(params))
        if not deferred:
            return float(closure()[0])
        pending[:] = [closure.evaluate()]  # (total, parts), the solve's objective
        return float(pending[0][0].detach())

    def accept() -> None:  # the gradient at the last trial, the accepted one
        if pending:
            closure.gradient(pending.pop())

    extra, noise = 0, ROUNDOFF_ULPS * math.ulp(abs(energy))
    if settled and -slope <= noise:  # the decrease is round-off: the gradient judges the step
        value, extra = phi(1.0), 1
        accept()
        grad = params.grad
        if (math.isfinite(value) and value <= energy + noise and grad is not None
                and float(grad.abs().max()) <= 0.5 * float(g.abs().max())):
            return _Inner(True, 1, 1, 1, value)
    ls = backtracking(phi, energy, slope, step=1.0)
    if ls.ok:  # the solve freezes and evaluates anew before it reads a gradient: none is computed here
        if deferred:
            pending.clear()
            params.grad = None
    else:
        with torch.no_grad():
            params.copy_(start)
        closure()
    return _Inner(ls.ok, 1, ls.evaluations + extra + (0 if ls.ok else 1), ls.evaluations + extra, ls.value)


def contact_cycle(history: list[torch.Tensor], loaded: torch.Tensor, x_max: float, floor: float,
                  ratio: float = CYCLE_RATIO, periods=CYCLE_PERIODS) -> tuple[int, float, float] | None:
    """Whether the fixed point's contacts cycle: (period, came back within nm, last move nm) or None.

    Args:
        history: the (M, 2) contact parameters of this solve's freezes, the newest last.
        loaded: (M,) bool, the contacts that carry a force at one of these freezes (only they are compared).
        x_max: the period in s1.
        floor: moves up to this (nm) are converged, not cycling.

    With m_p = max_i |s_i^k - s_i^(k-p)| over the loaded contacts, a cycle is m_1 > floor and
    m_p <= ratio * m_1 for some p in ``periods``.
    """
    if len(history) < 3 or not bool(loaded.any()):
        return None
    newest = history[-1][loaded]
    last = float(parameter_moves(newest, history[-2][loaded], x_max).max())
    if last <= floor:
        return None
    for p in periods:
        if len(history) > p:
            back = float(parameter_moves(newest, history[-1 - p][loaded], x_max).max())
            if back <= ratio * last:
                return p, back, last
    return None


def solve(problem: QuasistaticProblem, optimizer, config: SolverConfig, coordinates=None) -> SolveSummary:
    """Fixed-point iteration with inner minimizations (see the module docstring).

    Args:
        problem: the energy and its frozen state.
        optimizer: a closure-based optimizer over ``coordinates.parameter``.
        config: tolerances and budgets.
        coordinates: the unknowns (:func:`make_coordinates`); default the control points.
    """
    out = SolveSummary()
    tol = config.grad_tol * force_scale(problem)
    fixed_tol = fixed_point_tolerance(problem, config)
    cycle_tol = cycle_floor(problem, fixed_tol)  # the cycle test's floor: no less than the projection's precision
    coords = coordinates if coordinates is not None else ControlPointCoordinates(problem.membrane)
    params = coords.parameter
    problem.start_solve()

    closure = problem.objective(coords)  # coords.closure(problem.closure), its backward deferrable

    preconditioned = hasattr(optimizer, "set_preconditioner")
    hessian, inner, moved = None, None, math.inf
    history, cycling = [], 0  # the contacts at each freeze, for contact_cycle; freezes in a row found cycling
    for outer in range(config.max_outer + 1):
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
        if grad <= tol and (moved <= fixed_tol or config.fixed_point_test == "gradient"):
            out.converged, out.reason = True, f"|g| = {grad:.2e} <= {tol:.2e} pN, contacts moved {moved:.1e} nm"
            return out
        if outer == config.max_outer:
            break
        if config.stop_on_cycle and problem.contact is not None and problem.loaded is not None:
            history = [h for h in history[-max(CYCLE_PERIODS):] if h[0].shape == problem.contact.params.shape]
            history.append((problem.contact.params.clone(), problem.loaded.clone()))  # every freeze, in order
            loaded = torch.stack([h[1] for h in history]).any(dim=0)  # loaded at any of the freezes compared
            # only while |g| is above its tolerance: contacts that jitter at round-off (1e-7 nm) under a
            # converged gradient are the move test's to judge, as before
            cycle = (contact_cycle([h[0] for h in history], loaded, float(problem.membrane.grid.x_max), cycle_tol)
                     if grad > tol else None)
            cycling = cycling + 1 if cycle is not None else 0
            if cycling == 2:  # twice in a row: a single near-return is not yet a cycle
                period, back, last = cycle
                out.converged = False
                out.reason = (f"the contacts cycle with period {period} after {outer} outer iterations: they moved "
                              f"{last:.1e} nm and came back within {back:.1e} nm of where they were {period} freezes "
                              f"before (|g| = {grad:.2e} pN against {tol:.2e})")
                return out
        if config.method == "newton":
            # a new Hessian every step: keeping one while |g| fell (a chord step) took more steps than it
            # saved, on the section 4 scene (docs/model.md)
            shift = NEWTON_SHIFT if config.newton_shift is None else config.newton_shift
            if hasattr(coords, "newton_inverse"):  # unknowns beyond the per-point ones (a translation)
                hessian = coords.newton_inverse(problem, shift)
            else:
                hessian = problem.exact_hessian(coords.directions(), coords.reduction()).factorize(params, shift=shift)
            step = _newton_step(hessian, coords, closure, float(total), settled=moved <= fixed_tol)
            out.outer_iterations += 1
            out.iterations += step.iterations
            out.evaluations += step.evaluations
            out.line_search_steps += step.line_search_steps
            if not step.converged:  # no decrease along the Newton direction: the next iteration would repeat it
                out.converged = False
                out.reason = f"the Newton step's line search failed (|g| = {grad:.2e} pN against {tol:.2e})"
                return out
            continue
        if preconditioned:
            if hessian is None or not inner.converged:  # rebuilt only when the last inner solve ran out of
                hessian = problem.hessian()             # iterations; else re-mapped to the re-based unknowns
            optimizer.set_preconditioner(hessian.factorize(params, reduction=coords.reduction()))
        # the inner solve stops at half the outer tolerance, so that the re-freeze of the next outer
        # iteration (which moves the gradient a little) still passes the outer test
        inner = _inner_step(optimizer, closure, 0.5 * tol)
        out.outer_iterations += 1
        out.iterations += inner.iterations
        out.evaluations += inner.evaluations
        out.line_search_steps += inner.line_search_steps
    out.converged = False
    moves = f" against {fixed_tol:.1e}" if config.fixed_point_test == "moves" else ", not tested"
    out.reason = (f"no convergence in {config.max_outer} outer iterations (|g| = {out.grad_norm:.2e} pN against "
                  f"{tol:.2e}, contacts moved {moved:.1e} nm{moves})")
    return out
