"""The actin parameters of the filament step (paper section 5.2), with their sources.

Units: nm, pN, s; kT in pN nm; angles in degrees.  Every default names its source in
``../shared/lamellipodium-sources.md`` or says "(estimate)"; docs/filaments.md gives the
reasons.
"""
from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field, Strict

from ..config import Config, Direction, NonNegative, Positive, choice

OpenAngle = Annotated[float, Strict(), Field(gt=0, lt=180)]
HalfAngle = Annotated[float, Strict(), Field(ge=0, le=90)]


class ActinConfig(Config):
    """[filaments]: the rates, forces and rules of the actin step (frozen; unknown keys refused).

    gamma is derived: ``gamma = stall_exponent kT / (f_stall l)``, so that
    gamma F_stall l / kT = stall_exponent (7: k_p is 97 % of k_p,max at F = 0 and 3 % at
    F_stall for a filament along the normal).
    """

    monomer_length: Positive = Field(2.7, description="monomer length l, the growth per added monomer, nm "
                                                      "(Schaus & Borisy, Biophys. J. 95:1393, 2008, Table 2)")
    k_p_max: NonNegative = Field(120.0, description="maximal polymerization rate k_p,max, monomers/s (derived: "
                                                    "12 uM^-1 s^-1 x 10 uM - 1.4 s^-1 from Schaus & Borisy 2008 "
                                                    "Table 2; a free growth of 0.32 um/s)")
    f_stall: Positive = Field(1.7, description="stall force F_stall of one filament, pN (measured 1.7 +- 0.8 pN, "
                                               "Heinemann et al. 2011; Footer et al., PNAS 2007)")
    stall_exponent: Positive = Field(7.0, description="gamma F_stall l / kT, which sets gamma (derived from the "
                                                      "paper's rule: k_p is 97 % of k_p,max at F = 0 and 3 % at "
                                                      "F_stall)")
    kT: Positive = Field(4.11, description="thermal energy k_B T, pN nm (300 K)")
    k_br_max: NonNegative = Field(1.2, description="maximal branching rate k_br,max per untethered filament, s^-1 "
                                                   "(estimate: twice p_cap, so that branching balances capping "
                                                   "where rho L = n_ref; the rate there, 0.6 s^-1, is near the "
                                                   "0.43 s^-1 per barbed end of Schaus et al. 2007)")
    n_ref: Positive = Field(30.0, description="reference number of tethered ends in the density window, at which "
                                              "branching is halved (estimate: 100 tethered ends per um, Prass et "
                                              "al., JCB 2006, over a band of about 300 nm)")
    density_window: Positive | None = Field(None, description="width in x of the window over which rho_i counts "
                                                              "tethered ends, nm; None: the band width L (estimate)")
    p_cap: NonNegative = Field(0.6, description="capping rate p_cap of untethered filaments, s^-1 (the Vavylonis "
                                                "parameter files; their uncapping is not modelled)")
    k_tether: NonNegative = Field(10.0, description="rate at which an untethered end in the band within "
                                                    "capture_distance of the membrane becomes tethered, s^-1 "
                                                    "(estimate: no source; fast against p_cap)")
    capture_distance: NonNegative = Field(2.7, description="largest |d| at which an end can tether, nm (estimate: "
                                                           "one monomer length l)")
    branch_distance: NonNegative | None = Field(None, description="only untethered ends within this distance of "
                                                                  "the membrane, |d| <= branch_distance, branch, nm; "
                                                                  "None: at any distance (estimate: Arp2/3 is "
                                                                  "activated by WAVE at the membrane)")
    branch_angle: OpenAngle = Field(70.0, description="angle between mother and daughter, degrees in (0, 180) "
                                                      "(Arp2/3: Schaus et al., PNAS 2007; Mueller et al., Cell 2017)")
    branch_plane: Direction | None = Field(None, description="normal of a plane the branches keep to (e.g. [0, 0, 1] "
                                                           "for the lamellipodium's x-y plane); None: uniform "
                                                           "azimuth (estimate)")
    branch_spread: HalfAngle = Field(90.0, description="with branch_plane: the azimuth's half-width about the "
                                                       "plane, degrees in [0, 90], 90: uniform (estimate)")
    f_max: Positive = Field(2.0, description="tether rupture force F_max, pN (estimate, 2-10 pN; 2 pN is the "
                                             "Arp2/3 activator's tether in Schaus & Borisy 2008)")
    growth: choice("explicit", "implicit", "coupled") = Field("explicit", description=(
        "the polymerization step: \"explicit\", the paper's Euler step at the force of the step's start; "
        '"implicit", backward Euler in the end\'s own force on the frozen membrane (it stalls at the membrane); '
        '"coupled", the growth solved with the membrane, backward Euler at the force of the grown end '
        "(filaments.growth) (derived from the paper's rate law, docs/filaments.md; the same without obstacle "
        "forces)"))
    substep_limit: Positive = Field(0.1, description="largest rate x sub-step for any event, dimensionless "
                                                     "(the sources' rate x dt <= 0.1)")

    @property
    def gamma(self) -> float:
        """gamma = stall_exponent kT / (F_stall l), dimensionless (6.27 by default)."""
        return self.stall_exponent * self.kT / (self.f_stall * self.monomer_length)

    @property
    def max_event_rate(self) -> float:
        """The largest rate of a random event (tethering, capping, branching), s^-1: it sets the sub-steps."""
        return max(self.k_tether, self.p_cap, self.k_br_max)

    @property
    def branch_angle_rad(self) -> float:
        return math.radians(self.branch_angle)

    @property
    def branch_spread_rad(self) -> float:
        return math.radians(self.branch_spread)
