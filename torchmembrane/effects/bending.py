"""Bending (paper eq. 1): E_bend = 2 mu_bend int H^2 d sigma."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies import Bending
from .base import Effect, register_effect


class BendingConfig(Config):
    """[effects.bending]: mu_bend in pN nm (about 20 kBT = 82 pN nm for a lipid bilayer)."""

    mu_bend: Positive = Field(description="bending modulus in E = 2 mu_bend int H^2 d sigma, pN nm "
                                          "(20 kBT = 82 pN nm for a lipid bilayer)")


@register_effect
class BendingEffect(Effect):
    """The Helfrich bending energy without spontaneous curvature.

    Its term is a per-point density of D (``local``).
    """

    name = "bending"
    Config = BendingConfig
    local = True

    def build(self, context):
        return {"bending": Bending(self.config.mu_bend)}
