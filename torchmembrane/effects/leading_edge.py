"""The lamellipodium's leading edge (paper section 5.1, Penalty 4): the IRSp53 band's four penalties."""
from __future__ import annotations

from typing import Optional

from pydantic import Field

from ..config import Config, Positive, field_error
from ..energies.leading_edge import EdgeBending, EdgeCurvature, EdgeSymmetry, Inextensibility
from .base import Effect, register_effect

#: k_B T at 300 K, pN nm (lamellipodium-sources.md)
KBT = 4.11


class LeadingEdgeConfig(Config):
    """[effects.leading_edge]: the band S_L = T^1 x [c - L/2, c + L/2] and the weights of Table 2.

    Units: width and centre nm, kappa_bar 1/nm, mu_inex pN/nm, mu_le_bend and mu_curv pN nm,
    mu_sym pN nm^2.  The weights' defaults are Table 2's; docs/model.md says how its garbled
    units were read.
    """

    width: Positive = Field(description="L, the width of the IRSp53 band in s2, nm (no published value; "
                                        "lamellipodium-sources.md estimates half the tip's circumference, "
                                        "pi/kappa_bar)")
    kappa_bar: Positive = Field(description="the IRSp53 curvature, 1/nm (I-BAR: 0.011-0.05, "
                                            "lamellipodium-sources.md)")
    centre: Optional[Positive] = Field(None, description="c, the band's middle line s2 = c, nm; default L2/2 "
                                                         "(the hairpin's tip)")
    mu_inex: Positive = Field(20 * KBT * 3.5**-4, description="weight of P_inex, pN/nm (Table 2: "
                                                               "3.5^-4 * 20 kBT per nm^2 = 0.548)")
    mu_le_bend: Positive = Field(1e5, description="weight of P_le,bend, pN nm (Table 2)")
    mu_curv: Positive = Field(1e3, description="weight of P_curv, pN nm (Table 2)")
    mu_sym: Positive = Field(1.0, description="weight of P_sym, pN nm^2 (Table 2 prints 10^0 pN/nm^2; the "
                                              "integral of |r_11|^2 ds1 is in 1/nm)")

    def band_centre(self, L2: float) -> float:
        """c (nm): ``centre`` or L2/2."""
        return L2 / 2 if self.centre is None else self.centre


@register_effect
class LeadingEdgeEffect(Effect):
    """P_inex + P_le,bend + P_curv over the band and P_sym along its middle line.

    The three band terms are per-point densities of D (the solver's Hessian takes their
    exact blocks); P_sym lives on the line s2 = c and is left out of the Hessian: at
    Table 2's weight its curvature is about 1e-9 of the bending term's (docs/model.md).
    """

    name = "leading_edge"
    Config = LeadingEdgeConfig

    @classmethod
    def check_scene(cls, config: LeadingEdgeConfig, scene) -> None:
        """The band must lie inside the parameter domain [0, L2] of the scene's membrane."""
        L2 = scene.membrane.L2
        c = config.band_centre(L2)
        if config.width >= L2:
            raise field_error("effects.leading_edge.width",
                              f"must be smaller than the membrane's L2 = {L2:g} nm, got {config.width:g}")
        if not config.width / 2 <= c <= L2 - config.width / 2:
            raise field_error("effects.leading_edge.centre",
                              f"puts the band [{c - config.width / 2:g}, {c + config.width / 2:g}] nm outside "
                              f"[0, L2 = {L2:g}] nm")

    def build(self, context):
        c = self.config
        L2 = context.membrane.grid.L2
        centre = c.band_centre(L2)
        if not c.width / 2 <= centre <= L2 - c.width / 2:
            raise ValueError(f"the leading-edge band [{centre - c.width / 2:g}, {centre + c.width / 2:g}] nm lies "
                             f"outside [0, L2 = {L2:g}] nm")
        return {
            "le_inex": Inextensibility(c.mu_inex, centre, c.width),
            "le_bend": EdgeBending(c.mu_le_bend, centre, c.width, c.kappa_bar),
            "le_curv": EdgeCurvature(c.mu_curv, centre, c.width, c.kappa_bar),
            "le_sym": EdgeSymmetry(c.mu_sym, centre),
        }

    def local_terms(self):
        """The band terms (their exact blocks enter the Hessian); P_sym is left out (the class docstring)."""
        return [self.terms[name] for name in ("le_inex", "le_bend", "le_curv")]
