"""Area terms: the paper's penalties, section 3.1 (Penalty 2) and 3.2 (local area), and a surface tension.

The tension term is not in the paper: sigma int d sigma is the tension part of the
Helfrich energy, a membrane that exchanges area with a lipid reservoir at tension sigma
(Derenyi, Julicher and Prost, PRL 88, 238101 (2002)).  It is what a tube pulled from a
sheet needs: the tube's area is drawn from the reservoir, not from the sheet's edges.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from ..geometry.surface import Geometry
from .base import EnergyInputs, geometry_of, integrate


def area_global_penalty(area: torch.Tensor, target: float, mu: float) -> torch.Tensor:
    """mu (A - A0)^2 (pN nm for mu in pN/nm^3 and areas in nm^2)."""
    return mu * (area - target) ** 2


class AreaGlobal(nn.Module):
    """P_area = mu_area (int d sigma - A0)^2.

    Args:
        mu_area: penalty weight in pN/nm^3 (Table 1: 1e-3).
        target_area: A0 in nm^2.
    """

    def __init__(self, mu_area: float, target_area: float):
        super().__init__()
        self.mu_area = _checks.positive("mu_area", mu_area)
        self.target_area = _checks.positive("target_area", target_area)

    requires = frozenset()

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        return area_global_penalty(geometry.weights.sum(), self.target_area, self.mu_area)

    def extra_repr(self) -> str:
        return f"mu_area={self.mu_area:g}, target_area={self.target_area:.8g}"


def tension_energy(area: torch.Tensor, sigma: float) -> torch.Tensor:
    """sigma A (pN nm for sigma in pN/nm and A in nm^2)."""
    return sigma * area


class Tension(nn.Module):
    """E_tension = sigma int d sigma: a constant surface tension (see the module docstring).

    Its force is -sigma 2 H n per area (the Laplace pressure) plus the pull sigma a_n per
    length at the free edges, so the edges have to be held ([effects.edges], or the rear
    pull with mu_pull = sigma; normal unknowns hold them only to first order, since the
    edges still move along their tilted normals).

    Args:
        sigma: surface tension in pN/nm (cell membranes: about 0.003-0.3 pN/nm).
    """

    requires = frozenset()

    def __init__(self, sigma: float):
        super().__init__()
        self.sigma = _checks.positive("sigma", sigma)

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        return tension_energy(geometry_of(inputs).weights.sum(), self.sigma)

    def extra_repr(self) -> str:
        return f"sigma={self.sigma}"


def local_area_density(area_element: torch.Tensor, reference: torch.Tensor, alpha: float, beta: float) -> torch.Tensor:
    """((sqrt(a) - alpha sqrt(a0))_-)^2 + ((sqrt(a) - beta sqrt(a0))_+)^2 (dimensionless)."""
    low = torch.clamp(area_element - alpha * reference, max=0.0)
    high = torch.clamp(area_element - beta * reference, min=0.0)
    return low**2 + high**2


class AreaLocal(nn.Module):
    """P_area,l,1 + P_area,l,2: keep the area element within [alpha, beta] sqrt(a0).

    The integrand is zero while alpha sqrt(a0) <= sqrt(a) <= beta sqrt(a0), so the
    term only acts on strongly stretched or compressed elements.

    Args:
        mu_area_local: weight in pN/nm (the integrand is dimensionless, d sigma in nm^2).
        reference: sqrt(a0), a number or an (N,) tensor per quadrature point (may vary with s).
        alpha: lower bound factor, 0 < alpha < 1.
        beta: upper bound factor, beta > 1.
    """

    def __init__(self, mu_area_local: float, reference: float | torch.Tensor = 1.0, alpha: float = 0.5, beta: float = 2.0):
        super().__init__()
        self.mu_area_local = _checks.positive("mu_area_local", mu_area_local)
        alpha = _checks.positive("alpha", alpha)
        beta = _checks.positive("beta", beta)
        if not alpha < 1 < beta:
            raise ValueError(f"need alpha < 1 < beta, got alpha={alpha}, beta={beta}")
        self.alpha, self.beta = alpha, beta
        if isinstance(reference, torch.Tensor):
            _checks.finite_tensor("reference", reference, (-1,))
            if (reference <= 0).any():
                raise ValueError("reference (sqrt(a0)) must be positive everywhere")
            self.register_buffer("reference", reference.detach().clone())
        else:
            self.register_buffer("reference", torch.tensor(_checks.positive("reference", reference), dtype=torch.float64))

    @classmethod
    def from_geometry(cls, geometry: Geometry, mu_area_local: float, alpha: float = 0.5, beta: float = 2.0) -> "AreaLocal":
        """Take sqrt(a0) pointwise from a reference geometry (usually the initial shape)."""
        return cls(mu_area_local, geometry.area_element.detach(), alpha, beta)

    requires = frozenset()

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        ref = self.reference.to(geometry.area_element.dtype)
        if ref.dim() == 1 and ref.shape != geometry.area_element.shape:
            raise ValueError(
                f"reference has {ref.shape[0]} entries but the geometry has {geometry.area_element.shape[0]} points"
            )
        density = local_area_density(geometry.area_element, ref, self.alpha, self.beta)
        return self.mu_area_local * integrate(density, geometry.weights)

    def area_element_derivatives(self, jac: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g'(J) and g''(J) (N,) of the density g(J) w, g(J) = mu density(J) J: its Hessian in closed form."""
        from ..optim.closed_form import scalar_derivatives

        ref = self.reference.to(jac.dtype)
        return scalar_derivatives(
            lambda j: self.mu_area_local * local_area_density(j, ref, self.alpha, self.beta) * j, jac)

    def extra_repr(self) -> str:
        return f"mu_area_local={self.mu_area_local}, alpha={self.alpha}, beta={self.beta}"
