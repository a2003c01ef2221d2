"""Central finite differences of full solves, the reference the implicit gradient is checked against, and the
solver-independent local root of the fixed point's residual (:func:`local_root`) for differences no solver path enters."""
from __future__ import annotations

from typing import Callable

import torch

from ..simulation.solver import make_coordinates
from .chart import mode_fields
from .equilibrium import _restore, _snapshot  # the backward pass's own snapshot of the problem
from .errors import EquilibriumError
from .residual import chart_point, frozen_state_gradient, project


def directional_difference(loss: Callable[[list], float], values: list, direction: list, step: float) -> float:
    """(L(theta + h e) - L(theta - h e)) / 2h for the parameters ``values`` along ``direction`` (same shapes).

    ``loss(values)`` must run the full solve (from the same start every time) and return a float.
    """
    plus = [v.detach() + step * d for v, d in zip(values, direction)]
    minus = [v.detach() - step * d for v, d in zip(values, direction)]
    return (float(loss(plus)) - float(loss(minus))) / (2 * step)


def relative_error(implicit: float, reference: float) -> float:
    """|implicit - reference| / |reference| (inf for a zero reference with a non-zero implicit value)."""
    if reference == 0.0:
        return 0.0 if implicit == 0.0 else float("inf")
    return abs(implicit - reference) / abs(reference)


def local_root(equilibrium, values, x_star: torch.Tensor, tol: float = 1e-10, max_steps: int = 20) -> torch.Tensor:
    """X (C1, C2, 3) where the fixed point's residual vanishes at ``values``, nearest ``x_star``, in its chart.

    The chart is the implicit gradient's at X* = ``x_star`` (X = X* + V u + M u_M, the normals and any
    rigid modes' fields held at X*).  Newton's method on the exact residual

        R(u) = [V^T; M^T] dE/dX_cur (X(u); M*(X(u)), s*(X(u)), theta),

    the frozen shape and the contact points re-frozen (``problem.freeze()``) at every iterate, the
    Jacobian dense, one backward pass per unknown: for checks on small problems.  Unlike a full solve
    (whose fixed-point iteration may leave an unstable fixed point, or land elsewhere along a chart it
    re-bases), it follows no solver path, so central differences of it measure dX*/dtheta itself.  The
    solve's references (the friction's) are those the problem holds; its state is restored afterwards.
    EquilibriumError ("not_converged") if |R|_inf stays above ``tol`` (pN) after ``max_steps``.
    """
    problem, binding = equilibrium.problem, equilibrium.binding
    saved = _snapshot(problem, binding)
    try:
        binding.assign(values)
        x_star = x_star.detach()
        with torch.no_grad():
            problem.membrane.control_points.copy_(x_star)
        coords = make_coordinates(problem, equilibrium.settings)  # V and M at X*
        directions, modes = coords.directions().detach(), mode_fields(coords)
        size = directions.shape[0] * directions.shape[1] + (0 if modes is None else modes.shape[0])
        u = torch.zeros(size, dtype=x_star.dtype, device=x_star.device)
        for _ in range(max_steps + 1):
            with torch.no_grad():
                problem.membrane.control_points.copy_(chart_point(x_star, u, directions, modes))
            problem.freeze()  # M* and s* at X(u): the residual is exact there
            with torch.enable_grad():
                w = u.clone().requires_grad_(True)
                x = chart_point(x_star, w, directions, modes)
                r = project(frozen_state_gradient(problem, x.clone(), x.clone(), {}), directions, modes)
                if float(r.detach().abs().max()) <= tol:
                    return x.detach()
                jac = torch.stack([torch.autograd.grad(r[i], w, retain_graph=True)[0] for i in range(r.numel())])
            u = u - torch.linalg.solve(jac, r.detach())
        raise EquilibriumError(f"Newton's method on the residual did not reach |R| <= {tol:.1e} pN in {max_steps} "
                               f"steps (|R| = {float(r.detach().abs().max()):.2e})", "not_converged")
    finally:
        _restore(problem, binding, saved)
