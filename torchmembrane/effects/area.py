"""The global area penalty (paper section 3.1, Penalty 2): mu_area (A - A0)^2, A0 the initial area."""
from __future__ import annotations

import torch

from typing import Optional

from pydantic import Field

from ..config import Config, Positive
from ..energies import AreaGlobal
from .base import Effect, HessianShare, register_effect


class AreaConfig(Config):
    """[effects.area]: mu_area in pN/nm^3 (Table 1: 1e-3); the target A0 (nm^2) defaults to the initial area."""

    mu_area: Positive = Field(description="weight of the penalty mu_area (A - A0)^2 on the total area A, pN/nm^3 "
                                          "(Table 1: 1e-3)")
    target: Optional[Positive] = Field(None, description="the target area A0, nm^2; unset: the area of the "
                                                         "initial shape")


@register_effect
class AreaEffect(Effect):
    """Keeps the total area near the initial one."""

    name = "area"
    Config = AreaConfig

    def build(self, context):
        target = self.config.target if self.config.target is not None else float(context.geometry.area)
        return {"area": AreaGlobal(self.config.mu_area, target)}

    def _area_and_gradient(self, problem) -> tuple[float, torch.Tensor]:
        """A (nm^2) and dA/dX (3C,) at the current shape."""
        x = problem.membrane.control_points
        with torch.enable_grad():
            area = problem.membrane(second_order=False).area
            (grad,) = torch.autograd.grad(area, x)
        return float(area.detach()), grad.reshape(-1)

    def hessian(self, problem) -> HessianShare:
        """The rank-one Gauss-Newton part 2 mu_area (dA/dX)(dA/dX)^T."""
        _, grad = self._area_and_gradient(problem)
        return HessianShare(low_rank=[(2 * self.config.mu_area) ** 0.5 * grad])

    def exact_hessian(self, problem) -> HessianShare:
        """d2/dX2 mu (A - A0)^2 = 2 mu (dA/dX)(dA/dX)^T + 2 mu (A - A0) d2A/dX2 (the second a local density)."""
        area, grad = self._area_and_gradient(problem)
        slope = 2 * self.config.mu_area * (area - self.term.target_area)
        return HessianShare(low_rank=[(2 * self.config.mu_area) ** 0.5 * grad], densities=[AreaCurvature(slope)])


class AreaCurvature:
    """c A as a sum of per-point densities c J w: its Hessian is the curvature part c d2A/dX2 (c = dP/dA)."""

    def __init__(self, slope: float):
        self.slope = slope

    def __call__(self, geometry) -> torch.Tensor:
        return self.slope * geometry.weights.sum()

    def area_element_derivatives(self, jac: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """g'(J) = c and g''(J) = 0 for g(J) = c J."""
        return torch.full_like(jac, self.slope), torch.zeros_like(jac)
