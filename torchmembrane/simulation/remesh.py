"""Tangential re-parametrization between time steps: keep the shape, make the elements regular again.

With normal-displacement unknowns (simulation.coordinates) the parametrization follows
the shape: where a bulge grows, the elements near its tip stretch and those on its
flanks shear.  Before each time step :class:`Reparametrizer` moves the control points
so that the metric g of the parametrization comes closer to the initial one g0, while
the surface stays where it is.  It minimizes over the control points X

    R(X) = int [tr(g0^-1 g) + tr(g^-1 g0) - 4] d sigma_0                     (regularity)
         + W/2 int e^2 d sigma_old                                             (shape kept)
         + W_b/2 int_{Gamma_r} |r - r_old|^2 ds_old                          (boundary kept)

where e is the distance of the moved point r(s) from the old surface to second order.
With d = r(s) - r_old(s), its parameter offset delta = a_old^-1 (r_1 . d, r_2 . d) and
the old second fundamental form b_old (b_ij = r_ij . n),

    e = d . n_old - 1/2 delta^T b_old delta,

so sliding along a curved surface costs nothing up to O(|d|^3) (the first-order
distance d . n_old would charge kappa |d|^2 / 2 and pin the parametrization in curved
regions, the tip of a bulge).  W = fidelity / h^2 and W_b = fidelity / h (h the
smaller grid spacing), so a move off the surface costs ``fidelity`` times the
regularity scale.  The next quasistatic solve corrects what remains; the boundary
line is held so that the membrane's extent and area do not change.  The minimization is the preconditioned L-BFGS with the exact
projected Hessian blocks of the two local terms, run for a few iterations only: it
only has to keep up with the slow drift of the parametrization.

``target="area"`` replaces the regularity density by :func:`area_shear_density`,

    (ln J - ln(A/A0))^2 + shear (tr(g0^-1 g)/J - 2),   J = sqrt(a)/sqrt(a0),

which spreads the area evenly instead of keeping every element's shape: a tube pulled
out of a sheet needs material to flow up it, and an element that follows the flow is
sheared (squeezed round the tube, stretched along it), which the metric target resists
so much that it leaves the tip to a few elements stretched 20-40 fold
(docs/hard-cases.md).  A uniformly grown membrane costs nothing under it.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import nn

from ..energies.base import integrate
from ..energies.boundary import edge_hold_penalty
from ..energies.regularization import (MeshRegularity, area_shear_density, symmetric_dirichlet_density,
                                      symmetric_dirichlet_derivatives)
from ..geometry import two_by_two
from ..geometry.basis import PointBasis
from ..geometry.surface import Geometry
from ..geometry.vectors import dot
from ..membrane import Membrane
from ..optim import PreconditionedLBFGS, native
from ..optim.closure import DeferredClosure
from ..optim.closed_form import metric_blocks, metric_derivatives
from ..optim.hessian import assemble, element_index, element_points, identity_element_matrices
from ..optim.preconditioner import HessianApproximation, isotropic_point_gram, local_hessian_preconditioner


TARGETS = ("metric", "area")  # what the re-parametrization keeps regular (see the module docstring)


def surface_offset(points: torch.Tensor, old: Geometry) -> torch.Tensor:
    """Signed distance e (N,) of points (N, 3) from the old surface near r_old(s), to second order.

    e = d . n - 1/2 delta^T b delta with d = points - r_old(s) and delta = a^-1 (r_1 . d, r_2 . d).
    """
    d = points - old.points
    delta = two_by_two.solve(old.metric, dot(d, old.r1), dot(d, old.r2))  # (N, 2)
    curved = two_by_two.quadratic_form(old.second_form, delta)  # delta^T b delta
    return dot(d, old.normals) - 0.5 * curved


def line_move(points: PointBasis, y: torch.Tensor, y_old: torch.Tensor) -> torch.Tensor:
    """r(s_k) - r_old(s_k) (M, 3) at the M samples of ``points`` when the periodic coefficients go from
    y_old to y (C, 3): sum_j phi_j(s_k) (y - y_old)_j, linear in y (the affine part cancels)."""
    change = (y - y_old)[points.index]  # (M, 12, 3)
    return torch.einsum("mk,mkc->mc", points.phi[0], change)


def offset_matrix(old: Geometry) -> torch.Tensor:
    """M (N, 3, 3) = T a^-1 b a^-1 T^T of the old surface (T = (r_1, r_2)): d^T M d = delta^T b delta in
    :func:`surface_offset`, so e = d . n - 1/2 d^T M d and grad e = n - M d."""
    tangents = torch.stack([old.r1, old.r2], dim=-1)  # (N, 3, 2)
    inv = torch.linalg.inv(old.metric)
    return tangents @ inv @ old.second_form @ inv @ tangents.transpose(1, 2)


def first_form(metric: torch.Tensor) -> torch.Tensor:
    """(N, 3) the numbers (E, F, G) of metrics (N, 2, 2), the layout the kernels take."""
    return torch.stack([metric[:, 0, 0], metric[:, 0, 1], metric[:, 1, 1]], -1)


def kernel_inputs(reparametrizer: "Reparametrizer", membrane: Membrane, old: Geometry, w_shape: float,
                  offset: torch.Tensor | None = None):
    """The frozen inputs of the compiled objective (optim.native.reparametrize_objective), or None where it
    does not serve: the area target, ``TORCHMEMBRANE_NATIVE=off``, no compiler, or not CPU float64.
    ``offset``: M (N, 3, 3) of the old surface when the caller has it (:func:`offset_matrix`)."""
    if reparametrizer.target != "metric" or not native.enabled():
        return None
    inputs = (membrane.basis.params[:, 0], first_form(reparametrizer.mesh.ref_metric),
              reparametrizer.mesh.ref_weights, old.points, old.normals,
              offset_matrix(old) if offset is None else offset, old.weights)
    inputs = tuple(t.detach().contiguous() for t in inputs)
    if not native.applies(*inputs) or native.library() is None:
        return None
    return inputs + (float(w_shape),)


class _LocalObjective(torch.autograd.Function):
    """R_local(D) by the kernel, its gradient in D (computed with the value) given to autograd for the basis."""

    @staticmethod
    def forward(ctx, derivs, inputs):
        value, grad = native.reparametrize_objective(derivs.detach(), *inputs)
        ctx.save_for_backward(grad)
        return value

    @staticmethod
    def backward(ctx, grad_output):
        (grad,) = ctx.saved_tensors
        return grad_output * grad, None


def local_objective(derivs: torch.Tensor, inputs) -> torch.Tensor:
    """The regularity (metric target) plus the shape term of R at D (3, N, 3), the periodic part of r, r_1,
    r_2, by the compiled kernel, differentiable in D: what ``regularity(geo) + shape_term(geo)`` gives in
    :meth:`Reparametrizer.step`, to round-off (tests/test_native.py), in one pass over the points."""
    return _LocalObjective.apply(derivs, inputs)


@dataclasses.dataclass(frozen=True)
class ReparametrizeResult:
    """What one :meth:`Reparametrizer.step` did: iterations, the regularity before and after,
    and the largest distance (nm) the surface moved along the old normals."""

    iterations: int
    regularity_start: float
    regularity: float
    normal_change: float


class Reparametrizer(nn.Module):
    """Moves the parametrization towards the initial metric g0 without changing the shape.

    Args:
        reference: the Geometry of the initial shape (its metric is g0, its weights d sigma_0).
        fidelity: weight of the shape and boundary terms relative to the regularity (dimensionless).
        max_iter: L-BFGS iterations per step.
        points_per_cell: samples of the boundary line per cell.
        target: "metric" (the symmetric Dirichlet density towards g0) or "area"
            (:func:`area_shear_density`: even area, little shear).
        shear: the weight of the conformal distortion for ``target="area"`` (> 0).
        hessian: the L-BFGS preconditioner: "projected" (autograd blocks projected onto the
            PSD cone, as the "lbfgs" solver's) or "exact" (closed-form blocks, shifted until
            definite: :meth:`exact_preconditioner`, with the "newton" solver).
    """

    def __init__(self, reference: Geometry, fidelity: float = 1e4, max_iter: int = 10, points_per_cell: int = 4,
                 target: str = "metric", shear: float = 1e-2, hessian: str = "projected"):
        super().__init__()
        if not (fidelity > 0 and np.isfinite(fidelity)):
            raise ValueError(f"fidelity must be a positive finite number, got {fidelity!r}")
        if not isinstance(max_iter, int) or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        if target not in TARGETS:
            raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
        if not (shear > 0 and np.isfinite(shear)):
            raise ValueError(f"shear must be a positive finite number, got {shear!r}")
        if hessian not in ("projected", "exact"):
            raise ValueError(f"hessian must be 'projected' or 'exact', got {hessian!r}")
        self.hessian = hessian
        self.fidelity = float(fidelity)
        self.max_iter = max_iter
        self.points_per_cell = points_per_cell
        self.target = target
        self.shear = float(shear)
        self.mesh = MeshRegularity(2.0, reference)  # mu_mesh / 2 = 1: the integral itself

    def log_area_ratio(self, geometry: Geometry) -> float:
        """ln(A/A0): the log of the area of ``geometry`` over that of the reference (not differentiated)."""
        return float(torch.log(geometry.weights.detach().sum() / self.mesh.ref_weights.sum()))

    def regularity(self, geometry: Geometry, log_mean: float | None = None) -> torch.Tensor:
        """The regularity integral (nm^2) over d sigma_0: zero for the initial parametrization.

        ``target="metric"``: int [tr(g0^-1 g) + tr(g^-1 g0) - 4] d sigma_0.  ``target="area"``:
        int area_shear_density d sigma_0 with ln J_mean = ``log_mean``, by default ln(A/A0) of
        ``geometry`` (held fixed, not differentiated).
        """
        if self.target == "metric":
            return self.mesh(geometry)
        if log_mean is None:
            log_mean = self.log_area_ratio(geometry)
        density = area_shear_density(geometry.metric, self.mesh.ref_metric, log_mean, self.shear)
        return integrate(density, self.mesh.ref_weights)

    def metric_density(self, log_mean: float):
        """h(E, F, G) (N,): the regularity density as a function of the first fundamental form."""
        g0 = self.mesh.ref_metric

        def density(e, f, g):
            metric = torch.stack([torch.stack([e, f], -1), torch.stack([f, g], -1)], -2)
            if self.target == "metric":
                return symmetric_dirichlet_density(metric, g0)
            return area_shear_density(metric, g0, log_mean, self.shear)

        return density

    @torch.no_grad()
    def exact_preconditioner(self, membrane: Membrane, old: Geometry, log_mean: float, w_shape: float, gram,
                             offset: torch.Tensor | None = None):
        """``apply(v) = H^-1 v`` with H the exact Hessian of R in the control points (shifted until definite).

        The regularity is a density of the first fundamental form (optim.closed_form.metric_blocks);
        the shape term W/2 e^2 d sigma_old depends on r alone, with
        grad e = n_old - M d and grad^2 e = -M, M = T a^-1 b a^-1 T^T (T = (r_1, r_2) of the old
        surface), so its block is W w_old (grad e grad e^T - e M); the boundary term is ``gram``; ``offset``
        is M when the caller has it (:func:`offset_matrix`).

        With the metric target on the CPU in float64 the compiled kernel builds the element matrices in one
        pass (optim.native.reparametrize_element_matrices; equal to round-off), else the torch code below.
        """
        basis = membrane.basis
        full = membrane._with_affine(membrane.derivatives(second_order=False), basis.params[:, 0])
        order, phi, index = element_points(basis)
        p = basis.points_per_triangle
        m = offset_matrix(old) if offset is None else offset  # (N, 3, 3)
        mats = None
        if self.target == "metric":
            mats = native.reparametrize_element_matrices(
                phi, full[:, order], first_form(self.mesh.ref_metric[order]), self.mesh.ref_weights[order], old.points[order], old.normals[order], m[order], old.weights[order],
                w_shape, p)
        if mats is None:
            if self.target == "metric":  # closed form; autograd on (E, F, G) for the area target
                a, b = full[1], full[2]
                first, second = symmetric_dirichlet_derivatives(
                    torch.stack([dot(a, a), dot(a, b), dot(b, b)], -1), self.mesh.ref_metric)
            else:
                first, second = metric_derivatives(self.metric_density(log_mean), full)
            d = full[0] - old.points
            e = dot(d, old.normals) - 0.5 * (d[:, None, :] @ m @ d[:, :, None])[:, 0, 0]
            grad_e = old.normals - (m @ d[:, :, None])[..., 0]
            shape = w_shape * old.weights[:, None, None] * (grad_e[:, :, None] * grad_e[:, None, :]
                                                            - e[:, None, None] * m)
            blocks = metric_blocks(full[:, order], self.mesh.ref_weights[order], first[order], second[order],
                                   quantities=3)  # (N, 9, 9): R reads r, r_1 and r_2 alone
            blocks[:, :3, :3] += shape[order]
            mats = identity_element_matrices(blocks, phi, p, quantities=3)
        x = membrane.control_points
        mat = assemble(element_index(index, p), mats, 3, 3 * x.shape[0] * x.shape[1], keep=True) + gram
        return HessianApproximation(mat.tocsc(), None, definite=False).factorize(x)

    def step(self, membrane: Membrane) -> ReparametrizeResult:
        """Move ``membrane``'s control points in place (see the module docstring)."""
        grid = membrane.grid
        h = min(grid.h1, grid.h2)
        w_shape, w_line = self.fidelity / h**2, self.fidelity / h
        with torch.no_grad():
            old = membrane()
            line = membrane.boundary(self.points_per_cell)
            old_line, line_basis = line.geometry, line.basis  # the samples stay at their s
            old_y = membrane.periodic_part()
            log_mean = self.log_area_ratio(old)
            start = float(self.regularity(old, log_mean))

        def shape_term(geo: Geometry) -> torch.Tensor:
            return 0.5 * w_shape * integrate(surface_offset(geo.points, old) ** 2, old.weights)

        with torch.no_grad():
            offset = offset_matrix(old)  # M of the old surface, for the kernels and the exact Hessian
            kernel = kernel_inputs(self, membrane, old, w_shape, offset)  # None: the torch terms

        def objective() -> torch.Tensor:
            moved = line_move(line_basis, membrane.periodic_part(), old_y)  # (B, 3)
            boundary = edge_hold_penalty(moved, torch.zeros_like(moved), old_line.weights, 0.5 * w_line)
            if kernel is not None:
                return local_objective(membrane.derivatives(second_order=False), kernel) + boundary
            geo = membrane(second_order=False)
            return self.regularity(geo, log_mean) + shape_term(geo) + boundary

        def forward():
            membrane.zero_grad(set_to_none=True)
            return objective()

        closure = DeferredClosure(forward, lambda value: value.backward())  # rejected trials skip the backward

        def local_energy(derivs):
            geo = membrane.geometry_from_periodic(derivs)
            return self.regularity(geo, log_mean) + shape_term(geo)

        params = old_line.params.cpu().double().numpy()
        weights = w_line * old_line.weights.cpu().double().numpy()
        gram = isotropic_point_gram(grid, params, weights)
        optimizer = PreconditionedLBFGS([membrane.control_points], max_iter=self.max_iter, grad_tol=1e-6)
        if self.hessian == "exact":  # built anew each call: one kept for 5 calls let the regularity grow
            apply = self.exact_preconditioner(membrane, old, log_mean, w_shape, gram, offset)  # 25 % faster
        else:
            apply = local_hessian_preconditioner(membrane, local_energy, extra=[gram])
        optimizer.set_preconditioner(apply)
        optimizer.step(closure)
        result = optimizer.last_result
        with torch.no_grad():
            new = membrane(second_order=False)
            moved = float(surface_offset(new.points, old).abs().max())
            end = float(self.regularity(new, log_mean))
        return ReparametrizeResult(result.iterations, start, end, moved)
