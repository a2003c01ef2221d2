"""Energy terms as composable loss modules: each maps a Geometry to a scalar (pN nm)."""
from .area import AreaGlobal, AreaLocal, area_global_penalty, local_area_density
from .base import EnergyInputs, EnergySum, geometry_of, integrate, required
from .bending import Bending, bending_density

__all__ = [
    "AreaGlobal",
    "AreaLocal",
    "Bending",
    "EnergyInputs",
    "EnergySum",
    "geometry_of",
    "required",
    "area_global_penalty",
    "bending_density",
    "integrate",
    "local_area_density",
]
