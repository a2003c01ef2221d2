"""Pushing barbed ends (paper section 3.1, Penalty 1): mu_push sum (d_-)^2 over all obstacles."""
from __future__ import annotations

import torch

from pydantic import Field

from ..config import Config, Positive
from ..energies import Push
from .base import Effect, HessianShare, register_effect
from .contacts import contact_gram


class PushConfig(Config):
    """[effects.push]: mu_push in pN/nm (Table 1: 1e3)."""

    mu_push: Positive = Field(description="an obstacle outside the cell (signed distance d < 0) costs mu_push d^2, "
                                          "pN/nm (Table 1: 1e3)")


@register_effect
class PushEffect(Effect):
    """An obstacle outside the cell (d < 0) costs mu_push d^2 and pushes with 2 mu_push |d|."""

    name = "push"
    Config = PushConfig
    contact_local = True

    def build(self, context):
        return {"push": Push(self.config.mu_push)}

    def hessian(self, problem) -> HessianShare:
        """Gauss-Newton blocks 2 mu_push (phi phi^T) kron (n n^T) at the contacts with d < 0."""
        d, normals = problem.contact_distances()
        weight = torch.where(d < 0, 2 * self.config.mu_push, 0.0)
        return contact_gram(problem, weight, normals)

    def obstacle_forces(self, problem, distances):
        return 2 * self.config.mu_push * torch.clamp(-distances, min=0.0)
