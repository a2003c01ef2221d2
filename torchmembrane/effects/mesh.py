"""Mesh regularity, a solver regularization: the parametrization held near the initial metric."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies.regularization import MeshRegularity
from .base import Effect, register_effect


class MeshConfig(Config):
    """[effects.mesh]: mu_mesh in pN/nm (small against the physical tension, see docs/model.md)."""

    mu_mesh: Positive = Field(description="weight of the regularity term that holds the metric of the "
                                          "parametrization near the initial one, pN/nm")


@register_effect
class MeshEffect(Effect):
    """mu_mesh/2 int [tr(g0^-1 g) + tr(g^-1 g0) - 4] d sigma_0.

    Its term is a per-point density of D (``local``).
    """

    name = "mesh"
    Config = MeshConfig
    local = True

    def build(self, context):
        return {"mesh": MeshRegularity(self.config.mu_mesh, context.geometry)}
