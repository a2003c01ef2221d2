"""Energy terms as composable loss modules: each maps a Geometry to a scalar (pN nm)."""
from .area import AreaGlobal, AreaLocal, Tension, area_global_penalty, local_area_density, tension_energy
from .base import EnergyInputs, EnergySum, geometry_of, integrate, required
from .bending import Bending, bending_density
from .boundary import EdgeHold, RearBoundary, edge_hold_penalty, rear_boundary_penalty
from .contact import Push, Tether, push_penalty, tether_energy, tether_force
from .forces import Pull, Volume, frozen_work

__all__ = [
    "AreaGlobal",
    "AreaLocal",
    "Bending",
    "EdgeHold",
    "EnergyInputs",
    "EnergySum",
    "Pull",
    "Push",
    "RearBoundary",
    "Tension",
    "Tether",
    "Volume",
    "geometry_of",
    "required",
    "area_global_penalty",
    "bending_density",
    "edge_hold_penalty",
    "frozen_work",
    "integrate",
    "local_area_density",
    "push_penalty",
    "rear_boundary_penalty",
    "tension_energy",
    "tether_energy",
    "tether_force",
]
