"""Tangential friction, a solver regularization: the tangential move since the last accepted shape costs."""
from __future__ import annotations

import torch

from pydantic import Field

from ..config import Config, Positive
from ..energies.regularization import TangentialFriction
from .base import Effect, register_effect


class TangentialConfig(Config):
    """[effects.tangential]: mu_tan in pN/nm^3; the term is named "friction"."""

    mu_tan: Positive = Field(description="weight of the friction mu_tan/2 int |P (r - r_ref)|^2 d sigma on the "
                                         "tangential move since the start of the solve, pN/nm^3")


@register_effect
class TangentialEffect(Effect):
    """mu_tan/2 int |P_ref (r - r_ref)|^2 d sigma_ref, the reference reset at the start of every solve."""

    name = "tangential"
    Config = TangentialConfig
    local = True

    def build(self, context):
        return {"friction": TangentialFriction(self.config.mu_tan)}

    def start_solve(self, problem) -> None:
        with torch.no_grad():
            self.term.set_reference(problem.membrane(second_order=False))

    def solve_references(self, geometry) -> dict[str, torch.Tensor]:
        """r_ref, n_ref and the weights d sigma_ref of the shape at the start of the solve."""
        return {"friction.ref_points": geometry.points, "friction.ref_normals": geometry.normals,
                "friction.ref_weights": geometry.weights}
