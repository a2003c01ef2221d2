"""torchmembrane: cell membranes pushed and held by the cytoskeleton, in PyTorch.

Public API (everything else is private machinery):

    Membrane, Geometry, LineSamples, ControlGrid, Obstacles, make_rule, energies, surfaces
"""
from . import energies, surfaces
from .geometry.basis import ControlGrid
from .geometry.quadrature import make_rule
from .geometry.surface import Geometry
from .membrane import LineSamples, Membrane
from .obstacles import Obstacles

__all__ = ["ControlGrid", "Geometry", "LineSamples", "Membrane", "Obstacles", "energies", "make_rule", "surfaces"]
__version__ = "0.1.0"
