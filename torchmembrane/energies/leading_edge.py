"""The leading-edge penalties of a lamellipodium (paper section 5.1, Penalty 4).

The IRSp53 band S_L = T^1 x [c - L/2, c + L/2], c = L2/2, is a band of the parameter
space around the hairpin's tip.  In it the membrane is asked to be inextensible in s2,
bent in s2 with the IRSp53 curvature kappa_bar, and to have kappa_bar as its larger
principal curvature; along the middle line s2 = c the edge is asked to bend only in the
direction of the normal:

    P_inex    = mu_inex    int_L (|r_2|^2 - 1)^2 d sigma
    P_le,bend = mu_le,bend int_L (kappa_2 - kappa_bar)^2 d sigma,  kappa_2 = -(r_22 . n) / |r_2|^2
    P_curv    = mu_curv    int_L (k_max - kappa_bar)^2 d sigma,    k_max = max(k1, k2) = k2
    P_sym     = mu_sym     int_0^x_max (|r_11|^2 - (r_11 . n)^2) ds1   at s2 = c

Signs (docs/model.md, "the leading edge"): the package's normal points out of the cell
and curvatures are positive where the surface bends away from it, so the tip of a hairpin
has kappa_2 = k2 = +1/R.  The paper writes r_22 . n with the normal pointing in; and it
prints the integrand of P_sym as (r_11 . n)^2 - |r_11|^2, which is never positive, so that
minimizing it would tilt r_11 away from n.  We penalize the tangential part
|r_11|^2 - (r_11 . n)^2 >= 0, which vanishes exactly when r_11 is parallel to n, as the
text asks.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from ..geometry.fused import _safe_sqrt
from ..geometry.surface import Geometry
from .base import EnergyInputs, geometry_of, integrate


def inextensibility_density(r2: torch.Tensor) -> torch.Tensor:
    """(|r_2|^2 - 1)^2 (N,) for tangents r_2 (N, 3); zero where s2 is arc length."""
    return ((r2 * r2).sum(-1) - 1.0) ** 2


def normal_curvature_s2(r2: torch.Tensor, r22: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """kappa_2 = -(r_22 . n) / |r_2|^2 (N,), 1/nm: the normal curvature along s2, > 0 at a convex tip."""
    return -(r22 * normals).sum(-1) / (r2 * r2).sum(-1)


def curvature_deviation_density(curvature: torch.Tensor, kappa_bar: float) -> torch.Tensor:
    """(kappa - kappa_bar)^2 (N,), 1/nm^2."""
    return (curvature - kappa_bar) ** 2


def _jacobian_and_second_form(q: torch.Tensor):
    """J (N,) and b_11, b_12, b_22 (each (N,)) from the invariants q = (E, F, G, T_11, T_12, T_22) (N, 6)."""
    jac = torch.sqrt(q[:, 0] * q[:, 2] - q[:, 1] ** 2)
    return jac, q[:, 3] / jac, q[:, 4] / jac, q[:, 5] / jac


def larger_principal_curvature(q: torch.Tensor) -> torch.Tensor:
    """k2 = H + sqrt(H^2 - K) (N,) from the invariants q (N, 6), as geometry_from_derivatives computes it.

    H = -(G b_11 - 2 F b_12 + E b_22) / (2 J^2), K = (b_11 b_22 - b_12^2) / J^2, b_v = T_v / J.
    """
    jac, b11, b12, b22 = _jacobian_and_second_form(q)
    mean = -(q[:, 2] * b11 - 2 * q[:, 1] * b12 + q[:, 0] * b22) / (2 * jac**2)
    gauss = (b11 * b22 - b12**2) / jac**2
    return mean + _safe_sqrt(mean**2 - gauss)


def symmetry_density(r11: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """|r_11|^2 - (r_11 . n)^2 (N,), 1/nm^2: the squared part of r_11 (N, 3) tangent to the surface."""
    return (r11 * r11).sum(-1) - (r11 * normals).sum(-1) ** 2


class _Band(nn.Module):
    """Base of the band terms: the weights of the quadrature points whose s2 lies in the band.

    Args:
        mu: the term's weight.
        centre: c (nm), the band's middle line s2 = c (the paper's L2/2).
        width: L (nm), the band's width in s2.
        kappa_bar: the IRSp53 curvature (1/nm), for the terms that read it.
    """

    requires = frozenset()
    needs_second_derivatives = True
    weight_name = "mu"

    def __init__(self, mu: float, centre: float, width: float, kappa_bar: float = 0.0):
        super().__init__()
        self.mu = _checks.positive(self.weight_name, mu)
        self.centre = _checks.finite_real("centre", centre)
        self.width = _checks.positive("width", width)
        self.kappa_bar = _checks.finite_real("kappa_bar", kappa_bar)

    def support(self, params: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the parameter points s (N, 2) inside the band |s2 - c| <= L/2.

        The term's density vanishes outside, so its Hessian blocks there are zero: the
        Newton solver's exact Hessian differentiates it at these points only.
        """
        return (params[:, 1] - self.centre).abs() <= self.width / 2

    def band_weights(self, geometry: Geometry) -> torch.Tensor:
        """(N,) the quadrature weights (nm^2) inside the band, zero outside."""
        return torch.where(self.support(geometry.params), geometry.weights, torch.zeros_like(geometry.weights))

    def density(self, geometry: Geometry) -> torch.Tensor:
        raise NotImplementedError

    # A subclass may add invariant_density(q) (N,): its integrand per unit parameter area, mu f J, as
    # a function of the invariants q = (E, F, G, T_11, T_12, T_22) (N, 6) (optim.closed_form.invariants).
    # The exact Hessian then takes its blocks in closed form (optim.closed_form.invariant_blocks).

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        return self.mu * integrate(self.density(geometry), self.band_weights(geometry))

    def extra_repr(self) -> str:
        bar = f", kappa_bar={self.kappa_bar}" if self.reads_kappa_bar else ""
        return f"{self.weight_name}={self.mu}, centre={self.centre}, width={self.width}{bar}"

    reads_kappa_bar = True


class Inextensibility(_Band):
    """P_inex = mu_inex int_L (|r_2|^2 - 1)^2 d sigma; mu_inex in pN/nm (the integrand is dimensionless)."""

    weight_name = "mu_inex"
    needs_second_derivatives = False
    reads_kappa_bar = False

    def density(self, geometry: Geometry) -> torch.Tensor:
        return inextensibility_density(geometry.r2)

    def invariant_density(self, q: torch.Tensor) -> torch.Tensor:
        return self.mu * (q[:, 2] - 1.0) ** 2 * _jacobian_and_second_form(q)[0]  # |r_2|^2 = G


class EdgeBending(_Band):
    """P_le,bend = mu_le,bend int_L (kappa_2 - kappa_bar)^2 d sigma; mu_le,bend in pN nm."""

    weight_name = "mu_le_bend"

    def density(self, geometry: Geometry) -> torch.Tensor:
        return curvature_deviation_density(normal_curvature_s2(geometry.r2, geometry.r22, geometry.normals),
                                           self.kappa_bar)

    def invariant_density(self, q: torch.Tensor) -> torch.Tensor:
        jac, _, _, b22 = _jacobian_and_second_form(q)
        return self.mu * curvature_deviation_density(-b22 / q[:, 2], self.kappa_bar) * jac  # kappa_2 = -b_22 / G


class EdgeCurvature(_Band):
    """P_curv = mu_curv int_L (k_max - kappa_bar)^2 d sigma, k_max the larger principal curvature; pN nm."""

    weight_name = "mu_curv"

    def density(self, geometry: Geometry) -> torch.Tensor:
        return curvature_deviation_density(geometry.k2, self.kappa_bar)  # k1 <= k2: k2 is the larger

    def invariant_density(self, q: torch.Tensor) -> torch.Tensor:
        jac = _jacobian_and_second_form(q)[0]
        return self.mu * curvature_deviation_density(larger_principal_curvature(q), self.kappa_bar) * jac


def line_key(centre: float) -> str:
    """The name of the input that holds the samples of the parameter line s2 = centre."""
    return f"line@{float(centre)!r}"


class EdgeSymmetry(nn.Module):
    """P_sym = mu_sym int_0^x_max (|r_11|^2 - (r_11 . n)^2) ds1 along s2 = c; mu_sym in pN nm^2.

    It reads the samples of the line s2 = c (``EnergyInputs.extra[line_key(c)]``, a
    LineSamples whose weights are w(s1) |r_1|); the integral is in the parameter s1.
    """

    needs_second_derivatives = True

    def __init__(self, mu_sym: float, centre: float):
        super().__init__()
        self.mu_sym = _checks.positive("mu_sym", mu_sym)
        self.centre = _checks.finite_real("centre", centre)
        self.key = line_key(centre)
        self.requires = frozenset({self.key})

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        line = inputs.extra.get(self.key) if isinstance(inputs, EnergyInputs) else None
        if line is None:
            raise ValueError(f"EdgeSymmetry needs EnergyInputs.extra[{self.key!r}] (the line s2 = {self.centre})")
        geo = line.geometry
        ds1 = geo.weights / torch.linalg.vector_norm(geo.r1, dim=-1)  # w(s1) |r_1| / |r_1|
        return self.mu_sym * integrate(symmetry_density(geo.r11, geo.normals), ds1)

    def extra_repr(self) -> str:
        return f"mu_sym={self.mu_sym}, centre={self.centre}"
