"""The residual of the fixed point at an equilibrium, with its graph kept for the adjoint's products.

At an equilibrium X* of a quasistatic solve the unknowns u (X = X* + V u + M u_M, V the solver's
directions held at X*: e_x, e_y, e_z per control point, or its normal; M the rigid modes' fields at X*
with ``[solver] translate``, (K, C, 3), else none) satisfy

    R(u; theta, X_prev) = [V^T; M^T] dE/dX_cur (X_cur; M*(X), s*(X), ref(X_prev), theta) = 0   at u = 0,

with X_cur = X = X* + V u: the energy is differentiated in the current shape alone, and then the
frozen shape M* (Pull, Volume), the contact points s* (contacts.contact_shift) and the solve's
references (Effect.solve_references, from the shape X_prev at the start of the solve) are all
evaluated differentiably, so the derivative of R in u is the fixed point's Jacobian

    J = V^T (H_frozen + dG/dM* dM*/dX + dG/ds* ds*/dX) V,

generally not symmetric (the frozen forces are not conservative).  :class:`Linearization` builds R
once with ``create_graph`` and then gives J^T v, (dR/dtheta)^T v and (dR/dX_prev)^T v by
reverse-mode products on that graph (double backward through the energy), never forming J.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.func import functional_call

from .. import distance as _distance
from .contacts import contact_shift, shifted_basis


class _Host(nn.Module):
    """Holds the problem so that functional_call can swap its control points and buffers for one call."""

    def __init__(self, problem):
        super().__init__()
        self.problem = problem

    def forward(self, fn):
        return fn()


def evaluate_with(problem, x: torch.Tensor, fn, buffers: dict | None = None):
    """``fn()`` with the membrane's control points replaced by ``x`` (C1, C2, 3) and the named energy buffers
    (``"<term>.<buffer>"``) by ``buffers``, differentiably."""
    swap = {"problem.membrane.control_points": x}
    for key, value in (buffers or {}).items():
        swap[f"problem.energy.terms.{key}"] = value
    return functional_call(_Host(problem), swap, (fn,), strict=False)


class Linearization:
    """R(u) at u = 0 and its reverse-mode products (see the module docstring).

    Args:
        problem: the QuasistaticProblem at X* with its frozen state and contact points frozen there
            (``problem.freeze()`` after the solve) and the references of the solve set.
        directions: (C, m, 3) V, the unknowns' directions at X* (coordinates.directions()).
        binding: the parameters (parameters.Binding).
        values: their values at the solve (tensors, detached here).
        x_prev: (C1, C2, 3) the shape at the start of the solve, or None to hold the references.
        modes: (K, C, 3) the rigid modes' fields M at X* (chart.mode_fields), or None; their K unknowns
            come last in u.
    """

    def __init__(self, problem, directions: torch.Tensor, binding, values, x_prev: torch.Tensor | None = None,
                 modes: torch.Tensor | None = None):
        self.problem = problem
        x_star = problem.membrane.control_points.detach()
        c, m = directions.shape[:2]
        self.directions = directions.detach()
        self.modes = None if modes is None else modes.detach()
        k = 0 if modes is None else modes.shape[0]
        self.u = torch.zeros(c * m + k, dtype=x_star.dtype, device=x_star.device, requires_grad=True)
        x = chart_point(x_star, self.u, self.directions, self.modes)
        x_cur, x_frz = x.clone(), x.clone()  # two nodes: R differentiates the energy in x_cur alone
        self.theta = [v.detach().clone().requires_grad_(True) for v in values]
        self.x_prev = None if x_prev is None else x_prev.detach().clone().requires_grad_(True)
        with binding.bound(self.theta):
            refs = {}
            if self.x_prev is not None:
                refs = start_references(problem, self.x_prev)
            if not refs:
                self.x_prev = None  # nothing of the start shape enters the equilibrium
            grad = frozen_state_gradient(problem, x_cur, x_frz, refs)
        self.residual = project(grad, self.directions, self.modes)  # (n,)

    @property
    def size(self) -> int:
        return self.u.numel()

    def transpose_product(self, v: torch.Tensor) -> torch.Tensor:
        """J^T v (n,) for v (n,)."""
        (out,) = torch.autograd.grad(self.residual, self.u, v, retain_graph=True)
        return out

    def parameter_products(self, v: torch.Tensor) -> tuple[list, torch.Tensor | None]:
        """((dR/dtheta)^T v for every parameter, (dR/dX_prev)^T v or None); None for a parameter R does not read."""
        inputs = self.theta + ([self.x_prev] if self.x_prev is not None else [])
        grads = torch.autograd.grad(self.residual, inputs, v, retain_graph=True, allow_unused=True)
        theta = list(grads[:len(self.theta)])
        return theta, (grads[-1] if self.x_prev is not None else None)


def chart_point(x_star: torch.Tensor, u: torch.Tensor, directions: torch.Tensor,
                modes: torch.Tensor | None = None) -> torch.Tensor:
    """X = X* + V u_w + M u_M (C1, C2, 3) for u (C m + K,): the chart at X* that :func:`project` is the adjoint of."""
    per_point = directions.shape[0] * directions.shape[1]
    x = x_star + torch.einsum("jk,jkc->jc", u[:per_point].view(directions.shape[:2]), directions).view_as(x_star)
    if modes is not None:
        x = x + torch.einsum("k,kjc->jc", u[per_point:], modes).view_as(x_star)
    return x


def project(grad: torch.Tensor, directions: torch.Tensor, modes: torch.Tensor | None = None) -> torch.Tensor:
    """(C m + K,) the components of a gradient in X (C1, C2, 3) along the unknowns: V^T g, then M^T g."""
    g = grad.reshape(-1, 3)
    out = torch.einsum("jc,jkc->jk", g, directions).reshape(-1)
    if modes is None:
        return out
    return torch.cat([out, torch.einsum("jc,kjc->k", g, modes)])


def start_references(problem, x_prev: torch.Tensor) -> dict:
    """The references a solve sets at its start (Effect.solve_references), as functions of its start shape."""
    start = evaluate_with(problem, x_prev, lambda: problem.membrane(second_order=False))
    refs = {}
    for effect in problem.effects:
        refs.update(effect.solve_references(start))
    return refs


def frozen_state_gradient(problem, x_cur: torch.Tensor, x_frz: torch.Tensor, refs: dict | None = None) -> torch.Tensor:
    """G = dE/dX_cur (C1, C2, 3) with the frozen state evaluated at x_frz, differentiable in both (create_graph).

    The frozen shape M*(x_frz), the contact points s*(x_frz) (one Newton correction at the frozen
    projection, contacts.contact_shift) and the references ``refs`` replace the problem's frozen ones.
    """
    frozen, shift, images = evaluate_with(problem, x_frz, lambda: _frozen_state(problem))
    total = evaluate_with(problem, x_cur, lambda: _energy(problem, frozen, shift, images), refs)
    (grad,) = torch.autograd.grad(total, x_cur, create_graph=True)
    return grad


def _frozen_state(problem):
    """(frozen geometry, frozen boundary), the contact shift delta (M, 2) and the images (M, 3) at the current X."""
    mem, req = problem.membrane, problem.requires
    geometry = mem(second_order=False) if "frozen_geometry" in req else None
    boundary = mem.boundary(problem.points_per_cell) if "frozen_boundary" in req else None
    shift = images = None
    contact = problem.contact
    if "distances" in req and contact is not None and contact.params.shape[0]:
        points = problem.obstacles.points  # (M, 3), the parameter itself where theta holds them
        images = points - (points.detach() - contact.images)
        shift = contact_shift(mem.evaluate_points(contact.basis), images, contact.params, mem.grid.L2)
    return (geometry, boundary), shift, images


def _energy(problem, frozen, shift, images) -> torch.Tensor:
    """The total energy at the current X with the given frozen state and contact shift."""
    mem = problem.membrane
    geometry = mem(second_order=problem.second_order)
    distances = None
    if shift is not None:
        at = mem.evaluate_points(shifted_basis(problem.contact.basis, shift))
        distances = _distance.normal_plane_distance(at.points, at.normals, images)
    total, _ = problem.energy(problem.inputs(geometry, distances=distances, frozen=frozen))
    return total
