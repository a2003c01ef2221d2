"""Helfrich bending energy without spontaneous curvature (paper eq. 1)."""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from ..geometry.surface import Geometry
from .base import EnergyInputs, geometry_of, integrate


def bending_density(mean_curvature: torch.Tensor, mu_bend: float) -> torch.Tensor:
    """2 mu_bend H^2 (pN/nm for mu_bend in pN nm and H in 1/nm)."""
    return 2.0 * mu_bend * mean_curvature**2


class Bending(nn.Module):
    """E_bend = 2 mu_bend int H^2 d sigma.

    Args:
        mu_bend: bending modulus in pN nm (about 20 kBT = 82 pN nm for a lipid bilayer).
    """

    def __init__(self, mu_bend: float = 82.0):
        super().__init__()
        self.mu_bend = _checks.positive("mu_bend", mu_bend)

    requires = frozenset()
    needs_second_derivatives = True

    def forward(self, inputs: Geometry | EnergyInputs) -> torch.Tensor:
        geometry = geometry_of(inputs)
        if geometry.mean_curvature is None:
            raise ValueError("Bending needs the curvature: evaluate the membrane with second_order=True")
        return integrate(bending_density(geometry.mean_curvature, self.mu_bend), geometry.weights)

    @property
    def bending_modulus(self) -> float:
        """mu_bend: the Newton solver's Hessian of this term is then in closed form (optim.closed_form)."""
        return self.mu_bend

    def extra_repr(self) -> str:
        return f"mu_bend={self.mu_bend}"
