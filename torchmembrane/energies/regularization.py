"""Tangential friction: a gauge fixing for the parametrization, not a physical force.

The bending energy and the area depend on the shape only, not on how the control
points parametrize it, so moving the parametrization within the surface costs
(almost) nothing and an optimizer uses that freedom to dodge point loads (elements
slide away from an obstacle and collapse).  A lipid membrane is a 2D fluid, so an
in-plane viscosity is the physical picture: we penalize the tangential part of the
displacement since the last accepted shape M_ref,

    E_tan = mu_tan/2 int |P_ref (r - r_ref)|^2 d sigma_ref,   P_ref = I - n_ref n_ref^T,

with r_ref, n_ref and d sigma_ref frozen at the start of each quasistatic step.  Its
force vanishes for normal motion, so the shape is not biased to first order (the
shape energy is invariant under reparametrization); it only picks, among the
parametrizations of the optimal shape, the one closest to the previous step.
Units: mu_tan in pN/nm^3 (force per area per displacement).
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from ..geometry.surface import Geometry
from ..geometry.two_by_two import adjugate_trace, determinant
from .base import EnergyInputs, geometry_of, integrate


def tangential_density(points: torch.Tensor, reference: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """|P (r - r_ref)|^2 (N,) in nm^2 with P the projector onto the reference tangent plane."""
    disp = points - reference
    normal = (disp * normals).sum(-1, keepdim=True) * normals
    return ((disp - normal) ** 2).sum(-1)


class TangentialFriction(nn.Module):
    """E_tan = mu_tan/2 int |P_ref (r - r_ref)|^2 d sigma_ref (see the module docstring).

    Args:
        mu_tan: friction weight in pN/nm^3.
    """

    requires = frozenset()

    def __init__(self, mu_tan: float):
        super().__init__()
        self.mu_tan = _checks.positive("mu_tan", mu_tan)
        self.register_buffer("ref_points", torch.zeros(0, 3, dtype=torch.float64))
        self.register_buffer("ref_normals", torch.zeros(0, 3, dtype=torch.float64))
        self.register_buffer("ref_weights", torch.zeros(0, dtype=torch.float64))

    def set_reference(self, geometry: Geometry) -> None:
        """Freeze r_ref, n_ref and the weights of a shape (usually the last accepted one)."""
        self.ref_points = geometry.points.detach().clone()
        self.ref_normals = geometry.normals.detach().clone()
        self.ref_weights = geometry.weights.detach().clone()

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        if self.ref_points.shape != geometry.points.shape:
            raise ValueError(
                f"TangentialFriction has a reference of {self.ref_points.shape[0]} points but the geometry has "
                f"{geometry.points.shape[0]}; call set_reference(membrane()) first"
            )
        density = tangential_density(geometry.points, self.ref_points, self.ref_normals)
        return 0.5 * self.mu_tan * integrate(density, self.ref_weights)

    def extra_repr(self) -> str:
        return f"mu_tan={self.mu_tan}"


def symmetric_dirichlet_density(g: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
    """tr(g0^-1 g) + tr(g^-1 g0) - 4 (N,) >= 0, zero iff g = g0; infinite as det g -> 0.

    With G = g0^-1 g (eigenvalues l1, l2 > 0, the squared principal stretches) this is
    l1 + l2 + 1/l1 + 1/l2 - 4, the symmetric Dirichlet energy of the map from the reference
    parametrization: it penalizes stretching, compression and shear alike and has no dead
    zone, unlike the local-area bounds.  For 2 x 2 matrices both traces share one numerator,
    tr(g0^-1 g) = m / det g0 and tr(g^-1 g0) = m / det g with m = tr(adj(g0) g) (:func:`adjugate_trace`).
    """
    m = adjugate_trace(g0, g)
    return m / determinant(g0) + m / determinant(g) - 4.0


def symmetric_dirichlet_derivatives(first_form: torch.Tensor, g0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First (N, 3) and second (N, 3, 3) derivatives of :func:`symmetric_dirichlet_density` in (E, F, G).

    ``first_form`` (N, 3) holds (E, F, G), the metric g = [[E, F], [F, G]]; g0 (N, 2, 2).  With
    m = G0 E - 2 F0 F + E0 G (linear: its gradient a = (G0, -2 F0, E0)), D = det g = E G - F^2
    (its gradient b = (G, -2F, E), its Hessian B = [[0, 0, 1], [0, -2, 0], [1, 0, 0]]) and the
    density h = m / det g0 + m / D - 4:

        grad h = a / det g0 + a / D - m b / D^2,
        grad^2 h = -(a b^T + b a^T) / D^2 - m B / D^2 + 2 m b b^T / D^3.

    The closed form of what optim.closed_form.metric_derivatives gives by autograd, for the
    re-parametrization's Hessian (tested against it).
    """
    e, f, g = first_form.unbind(-1)
    e0, f0, g00 = g0[..., 0, 0], g0[..., 0, 1], g0[..., 1, 1]
    a = torch.stack([g00, -2 * f0, e0], -1)
    b = torch.stack([g, -2 * f, e], -1)
    m = (a * first_form).sum(-1)
    det, det0 = e * g - f**2, e0 * g00 - f0**2
    first = a * (1 / det0 + 1 / det)[:, None] - (m / det**2)[:, None] * b
    big_b = first_form.new_tensor([[0.0, 0.0, 1.0], [0.0, -2.0, 0.0], [1.0, 0.0, 0.0]])
    ab = a[:, :, None] * b[:, None, :]
    second = (-(ab + ab.transpose(1, 2)) / det[:, None, None] ** 2 - (m / det**2)[:, None, None] * big_b
              + (2 * m / det**3)[:, None, None] * b[:, :, None] * b[:, None, :])
    return first, second


def _log_area_ratio_and_trace(g: torch.Tensor, g0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """ln J = ln sqrt(det g / det g0) and tr(g0^-1 g), each (N,), for metrics g, g0 (N, 2, 2)."""
    det0 = determinant(g0)
    log_j = 0.5 * (torch.log(determinant(g)) - torch.log(det0))
    return log_j, adjugate_trace(g0, g) / det0


def conformal_distortion_density(g: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
    """tr(g0^-1 g) / J - 2 (N,) >= 0 with J = sqrt(det g / det g0); zero iff g = c g0 for some c > 0.

    With l1, l2 the eigenvalues of g0^-1 g this is (l1 + l2)/sqrt(l1 l2) - 2, the conformal
    distortion of the map from the reference parametrization (the shear term of
    :func:`area_shear_density`): it penalizes shear and anisotropic stretch, but not a change of
    area alone, and grows without bound as det g -> 0 at a fixed trace.
    """
    log_j, trace = _log_area_ratio_and_trace(g, g0)
    return trace * torch.exp(-log_j) - 2.0


def area_shear_density(g: torch.Tensor, g0: torch.Tensor, log_mean: float | torch.Tensor,
                       shear: float) -> torch.Tensor:
    """(ln J - ln J_mean)^2 + shear (tr(g0^-1 g) / J - 2) (N,) >= 0, with J = sqrt(det g / det g0).

    J is the local area ratio sqrt(a)/sqrt(a0) and ``log_mean`` is ln J_mean, usually
    ln(A/A0) of the whole shape.  With l1, l2 the eigenvalues of g0^-1 g, the second term
    is (l1 + l2)/sqrt(l1 l2) - 2, the conformal distortion (zero iff the map is a
    similarity; :func:`conformal_distortion_density`).  Both terms vanish for a map that scales
    every element by the same J_mean, so the density does not resist the uniform growth of a
    membrane that draws area from a reservoir; the first spreads area evenly, the second (small)
    fixes the shear it leaves free.  Both grow without bound as det g -> 0.
    """
    log_j, trace = _log_area_ratio_and_trace(g, g0)
    return (log_j - log_mean) ** 2 + shear * (trace * torch.exp(-log_j) - 2.0)


class _ReferenceMetricTerm(nn.Module):
    """Base of the gauge terms mu/2 int f(g, g0) d sigma_0 towards the initial metric g0.

    A subclass names its weight (an attribute, so that the implicit gradient can bind it as
    ``term.attribute``), returns it from :attr:`weight` and gives the density f (:meth:`density`).

    Args:
        reference: the Geometry whose metric is g0 (usually the initial shape).
    """

    requires = frozenset()

    def __init__(self, reference: Geometry):
        super().__init__()
        self.register_buffer("ref_metric", reference.metric.detach().clone())
        self.register_buffer("ref_weights", reference.weights.detach().clone())

    @property
    def weight(self):
        raise NotImplementedError

    def density(self, g: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        if self.ref_metric.shape[0] != geometry.points.shape[0]:
            raise ValueError(f"{type(self).__name__} has a reference of {self.ref_metric.shape[0]} points but the "
                             f"geometry has {geometry.points.shape[0]}")
        return 0.5 * self.weight * integrate(self.density(geometry.metric, self.ref_metric), self.ref_weights)


class MeshRegularity(_ReferenceMetricTerm):
    """E_mesh = mu_mesh/2 int [tr(g0^-1 g) + tr(g^-1 g0) - 4] d sigma_0: keeps the parametrization regular.

    A gauge fixing like :class:`TangentialFriction`, but elastic with respect to the
    initial parametrization g0 instead of viscous with respect to the previous step, so
    distortion cannot accumulate over a long run and an element can never collapse
    (the density grows like 1/det g).  Its force has a normal part (a tension of order
    mu_mesh times the distortion), so mu_mesh must be small against the physical
    tension (see docs/model.md).  Units: mu_mesh in pN/nm.

    Args:
        mu_mesh: weight in pN/nm.
        reference: the Geometry whose metric is g0 (usually the initial shape).
    """

    def __init__(self, mu_mesh: float, reference: Geometry):
        super().__init__(reference)
        self.mu_mesh = _checks.positive("mu_mesh", mu_mesh)

    @property
    def weight(self):
        return self.mu_mesh

    def density(self, g: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
        return symmetric_dirichlet_density(g, g0)

    def extra_repr(self) -> str:
        return f"mu_mesh={self.mu_mesh}"


class ConformalRegularity(_ReferenceMetricTerm):
    """E_conf = mu/2 int [tr(g0^-1 g) / J - 2] d sigma_0: the parametrization kept near a conformal map of g0.

    A gauge fixing like :class:`MeshRegularity` (elastic, towards the initial metric g0, so its
    equilibrium is a stationary point of the energy in the control points), but blind to a change
    of area: a shape that draws area from the tension's reservoir (a tent, a tube) stretches its
    parametrization without paying for the stretch, as long as the stretch is isotropic, and the
    term pays only for the shear the shape cannot avoid.  Its force on the shape is therefore
    much smaller than the mesh regularity's at the same weight (docs/model.md, "Differentiating
    through the equilibrium").  Units: mu in pN/nm.

    Args:
        mu_conformal: weight in pN/nm.
        reference: the Geometry whose metric is g0 (usually the initial shape).
    """

    def __init__(self, mu_conformal: float, reference: Geometry):
        super().__init__(reference)
        self.mu_conformal = _checks.positive("mu_conformal", mu_conformal)

    @property
    def weight(self):
        return self.mu_conformal

    def density(self, g: torch.Tensor, g0: torch.Tensor) -> torch.Tensor:
        return conformal_distortion_density(g, g0)

    def extra_repr(self) -> str:
        return f"mu_conformal={self.mu_conformal}"
