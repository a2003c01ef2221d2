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
