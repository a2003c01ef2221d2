"""A surface tension sigma int d sigma (not in the paper: a membrane tied to a lipid reservoir)."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies import Tension
from .base import Effect, register_effect


class TensionConfig(Config):
    """[effects.tension]: sigma in pN/nm (cell membranes: about 0.003-0.3 pN/nm)."""

    sigma: Positive = Field(description="surface tension, the energy sigma times the area, pN/nm (cell membranes: "
                                        "about 0.003-0.3 pN/nm)")


@register_effect
class TensionEffect(Effect):
    """sigma times the area; its pull on the free edges sets the force scale 2 sigma L1."""

    name = "tension"
    Config = TensionConfig
    local = True

    def build(self, context):
        return {"tension": Tension(self.config.sigma)}

    def force_scale(self, grid) -> float:
        return self.config.sigma * 2 * grid.L1
