"""The rear tension of eq. (3), a non-conservative force evaluated on the frozen shape M*."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies import Pull
from .base import Effect, register_effect


class PullConfig(Config):
    """[effects.pull]: mu_pull in pN/nm, the line tension at the rear boundary."""

    mu_pull: Positive = Field(description="line tension pulling both rear lines (s2 = 0 and s2 = L2) away from "
                                          "the membrane, pN/nm (2 mu_pull x_max in all)")


@register_effect
class PullEffect(Effect):
    """mu_pull int r . a_n* ds*; the two rear lines pull with 2 mu_pull L1 in all."""

    name = "pull"
    Config = PullConfig

    def build(self, context):
        return {"pull": Pull(self.config.mu_pull)}

    def force_scale(self, grid) -> float:
        return self.config.mu_pull * 2 * grid.L1
