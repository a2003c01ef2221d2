"""Energy terms as composable loss modules: each maps a Geometry to a scalar (pN nm)."""
from .area import AreaGlobal, AreaLocal, area_global_penalty, local_area_density
from .base import EnergyInputs, EnergySum, geometry_of, integrate, required
from .bending import Bending, bending_density
from .boundary import RearBoundary, rear_boundary_penalty
from .contact import Push, Tether, push_penalty, tether_energy, tether_force
from .forces import Pull, Volume, frozen_work

__all__ = [
    "AreaGlobal",
    "AreaLocal",
    "Bending",
    "EnergyInputs",
    "EnergySum",
    "Pull",
    "Push",
    "RearBoundary",
    "Tether",
    "Volume",
    "geometry_of",
    "required",
    "area_global_penalty",
    "bending_density",
    "frozen_work",
    "integrate",
    "local_area_density",
    "push_penalty",
    "rear_boundary_penalty",
    "tether_energy",
    "tether_force",
]
