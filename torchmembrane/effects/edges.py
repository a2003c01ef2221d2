"""The free edges held where they start (not in the paper: a frame that holds the sheet)."""
from __future__ import annotations

import torch

from pydantic import Field

from ..config import Config, Positive
from ..energies import EdgeHold
from ..optim.preconditioner import isotropic_point_gram
from .base import Effect, HessianShare, register_effect


class EdgesConfig(Config):
    """[effects.edges]: mu_edge in pN/nm^2 (1e2 holds the edges to 1e-4 nm against 0.01 pN/nm)."""

    mu_edge: Positive = Field(description="weight of mu_edge int |r - r0|^2 ds0 holding both free edges "
                                          "(s2 = 0 and s2 = L2) where they start, pN/nm^2")


@register_effect
class EdgesEffect(Effect):
    """mu_edge int |r - r0|^2 ds0 over both edge lines, r0 and ds0 of the initial shape."""

    name = "edges"
    Config = EdgesConfig

    def build(self, context):
        return {"edges": EdgeHold(self.config.mu_edge, context.boundary)}

    def hessian(self, problem) -> HessianShare:
        """The exact Hessian 2 mu_edge sum_k w0_k (phi_k phi_k^T) kron I."""
        with torch.no_grad():
            line = problem.membrane.boundary(problem.points_per_cell)
        params = line.geometry.params.cpu().double().numpy()
        weights = 2 * self.config.mu_edge * self.term.ref_weights.cpu().double().numpy()
        return HessianShare(matrices=[isotropic_point_gram(problem.membrane.grid, params, weights)])
