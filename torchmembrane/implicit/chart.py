"""The chart of the implicit gradient: normal displacements from a base held for a whole solve.

The solver re-bases its normal coordinates at every outer iteration (simulation.coordinates), so it
lands on a point where V(X)^T dE/dX = 0 with the normals V of the point itself; which point of that
set it reaches depends on its path, wherever dE/dX keeps a tangential part.  The implicit gradient
differentiates the equilibrium in the chart X = X* + V* u with V* held at X*, a smooth function of
theta.  :class:`HeldNormalCoordinates` solves in such a chart (its base is the shape at construction),
so that central finite differences of full solves warm-started at X* measure the same derivative.
"""
from __future__ import annotations

from ..simulation.coordinates import ControlPointCoordinates, NormalCoordinates


class HeldNormalCoordinates(NormalCoordinates):
    """NormalCoordinates whose base and normals are those of the shape at construction, never re-based."""

    def __init__(self, membrane):
        super().__init__(membrane)
        self._held = True

    def rebase(self) -> None:
        """Only at construction: afterwards the chart is held (w is kept)."""
        if not getattr(self, "_held", False):
            super().rebase()


def held_coordinates(problem, settings):
    """The solver's unknowns over ``problem``'s current shape, in a chart held there."""
    if settings.coordinates == "normal":
        return HeldNormalCoordinates(problem.membrane)
    return ControlPointCoordinates(problem.membrane)
