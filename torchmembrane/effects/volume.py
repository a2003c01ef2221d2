"""The pressure of eq. (4), a non-conservative force evaluated on the frozen shape M*."""
from __future__ import annotations

from ..config import Config, Positive
from ..energies import Volume
from .base import Effect, register_effect


class VolumeConfig(Config):
    """[effects.volume]: mu_vol in pN/nm^2 (> 0 pushes the membrane inward)."""

    mu_vol: Positive


@register_effect
class VolumeEffect(Effect):
    """mu_vol int r . n* d sigma*, linear in r: a per-point density of D; the force on the sheet is mu_vol L1 L2."""

    name = "volume"
    Config = VolumeConfig
    local = True

    def build(self, context):
        return {"volume": Volume(self.config.mu_vol)}

    def force_scale(self, grid) -> float:
        return self.config.mu_vol * grid.L1 * grid.L2
