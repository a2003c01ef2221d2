"""Boundary penalties: the rear boundary in a plane (section 3.1, Penalty 3; general direction
section 5.1), and edges held where they started (not in the paper).

The rear boundary Gamma_r (s2 = 0 and s2 = L2 together) should lie in one plane
r . d = c; the penalty is the spread of the heights r . d about their mean,

    P_rear = mu_rear int_{Gamma_r} (r . d - mean)^2 ds,   mean = int r . d ds / int ds,

with the current length element ds (both the mean and ds are differentiated).
d = e_y gives the paper's Penalty 3; d = (0, cos w, sin w) the lamellipodium form.
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from .base import EnergyInputs, integrate, required


def rear_boundary_penalty(heights: torch.Tensor, weights: torch.Tensor, mu_rear: float) -> torch.Tensor:
    """mu int (h - mean h)^2 ds for heights h (B,) and length weights (B,), pN nm for mu in pN/nm^2."""
    mean = integrate(heights, weights) / weights.sum()
    return mu_rear * integrate((heights - mean) ** 2, weights)


def _unit(direction) -> torch.Tensor:
    d = torch.as_tensor(direction, dtype=torch.float64).detach().clone()
    _checks.finite_tensor("direction", d, (3,))
    norm = torch.linalg.vector_norm(d)
    if norm == 0:
        raise ValueError("direction must be a non-zero 3-vector")
    return d / norm


class RearBoundary(nn.Module):
    """P_rear = mu_rear int_{Gamma_r} (r . d - mean)^2 ds (see the module docstring).

    Reads ``EnergyInputs.boundary`` from ``membrane.boundary()``.

    Args:
        mu_rear: weight in pN/nm^2 (Table 2: 1e2).
        direction: d (3,), normalised here; default e_y.  A buffer, so it follows the
            module's device and dtype; change it with :meth:`set_direction`.
    """

    requires = frozenset({"boundary"})

    def __init__(self, mu_rear: float, direction=(0.0, 1.0, 0.0)):
        super().__init__()
        self.mu_rear = _checks.positive("mu_rear", mu_rear)
        self.register_buffer("direction", _unit(direction))

    def set_direction(self, direction) -> None:
        """Replace d (3,), e.g. by (0, cos w, sin w) with the mean filament angle w."""
        self.direction.copy_(_unit(direction).to(self.direction))

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        boundary = required(inputs, "boundary", "RearBoundary")
        heights = boundary.points @ self.direction.to(boundary.points)  # (B,)
        return rear_boundary_penalty(heights, boundary.weights, self.mu_rear)

    def extra_repr(self) -> str:
        return f"mu_rear={self.mu_rear}, direction={self.direction.tolist()}"


def edge_hold_penalty(points: torch.Tensor, reference: torch.Tensor, weights: torch.Tensor,
                      mu_edge: float) -> torch.Tensor:
    """mu int |r - r0|^2 ds0 for boundary points r (B, 3), r0 (B, 3) and length weights ds0 (B,), in pN nm."""
    return mu_edge * integrate(((points - reference) ** 2).sum(-1), weights)


class EdgeHold(nn.Module):
    """P_edge = mu_edge int_{Gamma_r} |r(s) - r0(s)|^2 ds0: the free edges pinned to their start.

    A boundary condition the paper does not use: the edge curves s2 = 0 and s2 = L2 held
    at the positions r0 they had in the initial shape (a frame holding the sheet), their
    slope left free.  With it a sheet has one equilibrium per obstacle position, the edges
    carry the reaction of the tension, and together with a mesh regularity the
    parametrization has no free translation.  r0 and ds0 are buffers taken at
    construction from the boundary samples of the initial shape.

    Args:
        mu_edge: weight in pN/nm^2 (a stiff spring: 1e2 holds the edges to 1e-4 nm against
            a tension of 0.01 pN/nm).
        boundary: the initial shape's ``membrane.boundary()`` (same points per cell as
            the problem's).
    """

    requires = frozenset({"boundary"})

    def __init__(self, mu_edge: float, boundary):
        super().__init__()
        self.mu_edge = _checks.positive("mu_edge", mu_edge)
        self.register_buffer("ref_points", boundary.points.detach().clone())
        self.register_buffer("ref_weights", boundary.weights.detach().clone())

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        boundary = required(inputs, "boundary", "EdgeHold")
        if boundary.points.shape != self.ref_points.shape:
            raise ValueError(f"EdgeHold holds {self.ref_points.shape[0]} boundary points but got "
                             f"{boundary.points.shape[0]}; sample both with the same points per cell")
        return edge_hold_penalty(boundary.points, self.ref_points, self.ref_weights, self.mu_edge)

    def extra_repr(self) -> str:
        return f"mu_edge={self.mu_edge}, points={self.ref_points.shape[0]}"
