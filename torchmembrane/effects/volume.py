"""The pressure of eq. (4), a non-conservative force evaluated on the frozen shape M*."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies import Volume
from .base import Effect, register_effect


class VolumeConfig(Config):
    """[effects.volume]: mu_vol in pN/nm^2 (> 0 pushes the membrane inward)."""

    mu_vol: Positive = Field(description="pressure pushing the membrane inward, pN/nm^2 (1e-5 pN/nm^2 = 10 Pa)")


@register_effect
class VolumeEffect(Effect):
    """mu_vol int r . n* d sigma*; the force on the sheet is mu_vol L1 L2.

    Linear in r, so its term is a per-point density of D (``local``).
    """

    name = "volume"
    Config = VolumeConfig
    local = True

    def build(self, context):
        return {"volume": Volume(self.config.mu_vol)}

    def force_scale(self, grid) -> float:
        return self.config.mu_vol * grid.L1 * grid.L2
