"""The rear boundary in a plane normal to d (section 3.1, Penalty 3; d = (0, cos w, sin w) in section 5.1)."""
from __future__ import annotations

import torch
from pydantic import Field, field_validator

from ..config import Config, Positive, Vector3
from ..energies import RearBoundary
from ..optim.preconditioner import point_gram
from .base import Effect, HessianShare, register_effect


class RearConfig(Config):
    """[effects.rear]: mu_rear in pN/nm^2 (Table 1: 1e2); direction d, non-zero, stored as given."""

    mu_rear: Positive = Field(description="weight of the penalty mu_rear int (r . d - mean)^2 ds holding both "
                                          "rear lines (s2 = 0 and s2 = L2) in one plane normal to d, pN/nm^2 "
                                          "(Table 1: 1e2)")
    direction: Vector3 = Field((0.0, 1.0, 0.0), description="the normal d of that plane, non-zero (normalised "
                                                              "when used)")

    @field_validator("direction")
    @classmethod
    def _non_zero(cls, value):
        if not any(value):
            raise ValueError("must be a non-zero vector, got [0, 0, 0]")
        return value


@register_effect
class RearEffect(Effect):
    """mu_rear int (r . d - mean)^2 ds over both rear lines."""

    name = "rear"
    Config = RearConfig

    def build(self, context):
        return {"rear": RearBoundary(self.config.mu_rear, self.config.direction)}

    def hessian(self, problem) -> HessianShare:
        """The local part 2 mu_rear sum_k w_k (phi_k phi_k^T) kron (d d^T) of the penalty."""
        with torch.no_grad():
            line = problem.membrane.boundary(problem.points_per_cell)
        params = line.geometry.params.cpu().double().numpy()
        weights = 2 * self.config.mu_rear * line.weights.cpu().double().numpy()
        direction = self.term.direction.cpu().double().numpy()
        return HessianShare(matrices=[point_gram(problem.membrane.grid, params, weights, direction)])
