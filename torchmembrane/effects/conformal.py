"""Conformal regularity, a solver regularization: the parametrization held near a conformal map of the initial one."""
from __future__ import annotations

from pydantic import Field

from ..config import Config, Positive
from ..energies.regularization import ConformalRegularity
from .base import Effect, register_effect


class ConformalConfig(Config):
    """[effects.conformal]: mu_conformal in pN/nm (it does not resist a change of area, see docs/model.md)."""

    mu_conformal: Positive = Field(description="weight of the term that holds the parametrization near a "
                                               "conformal map of the initial one: shear costs, a change of "
                                               "area alone does not, pN/nm")


@register_effect
class ConformalEffect(Effect):
    """mu_conformal/2 int [tr(g0^-1 g) / J - 2] d sigma_0, J = sqrt(det g / det g0).

    With free xyz control points it holds the tangential modes (their equilibrium is then a
    stationary point of the energy in the control points, which the implicit gradient needs)
    while a tent or a tube draws area from the tension's reservoir at no cost of its own.
    Its term is a per-point density of D (``local``).
    """

    name = "conformal"
    Config = ConformalConfig
    local = True

    def build(self, context):
        return {"conformal": ConformalRegularity(self.config.mu_conformal, context.geometry)}
