"""The local area penalty (paper section 3.2): sqrt(a) kept within [alpha, beta] sqrt(a0)."""
from __future__ import annotations

from pydantic import Field, model_validator

from ..config import Config, Positive, field_error
from ..energies import AreaLocal
from .base import Effect, register_effect


class AreaLocalConfig(Config):
    """[effects.area_local]: mu_area_local in pN/nm, 0 < alpha < 1 < beta (sqrt(a0) of the initial shape)."""

    mu_area_local: Positive = Field(description="weight of the penalty on the area element sqrt(a) outside "
                                                "[alpha, beta] sqrt(a0), pN/nm (a0 of the initial shape)")
    alpha: Positive = Field(description="lower bound of sqrt(a)/sqrt(a0), dimensionless, < 1")
    beta: Positive = Field(description="upper bound of sqrt(a)/sqrt(a0), dimensionless, > 1")

    @model_validator(mode="after")
    def _bounds(self):
        if self.alpha >= 1:
            raise field_error("alpha", f"must be < 1, got {self.alpha:g}")
        if self.beta <= 1:
            raise field_error("beta", f"must be > 1, got {self.beta:g}")
        return self


@register_effect
class AreaLocalEffect(Effect):
    """Acts only on strongly stretched or compressed elements.

    Its term is a per-point density of D (``local``).
    """

    name = "area_local"
    Config = AreaLocalConfig
    local = True

    def build(self, context):
        c = self.config
        return {"area_local": AreaLocal.from_geometry(context.geometry, c.mu_area_local, c.alpha, c.beta)}
