"""Actin filaments (paper section 5.2): tensor buffers and their stochastic step.

    Filaments          the buffers (ends, directions, status, ids, parents, birth)
    TETHERED, UNTETHERED, CAPPED   the status values
    ActinConfig        rates, forces and rules, with their sources
    filament_step      one step of polymerization, untethering, tethering, capping, branching
    StepCounts         what a step did
    rate laws          polymerization_rate, branching_rate, tethered_density, event_probability,
                       substeps_needed, branch_directions
    angles             mean_azimuth (paper eq. 9), orientation_angles

The choices and defaults are recorded in docs/filaments.md.
"""
from .config import ActinConfig
from .rates import (branch_directions, branching_rate, event_probability, polymerization_rate, substeps_needed,
                    tethered_density)
from .state import CAPPED, TETHERED, UNTETHERED, Filaments, mean_azimuth, orientation_angles
from .step import StepCounts, filament_step

__all__ = [
    "ActinConfig", "CAPPED", "Filaments", "StepCounts", "TETHERED", "UNTETHERED", "branch_directions",
    "branching_rate", "event_probability", "filament_step", "mean_azimuth", "orientation_angles",
    "polymerization_rate", "substeps_needed", "tethered_density",
]
