"""The chart of the implicit gradient: normal displacements (and rigid modes) from a base held for a whole solve.

The solver re-bases its normal coordinates at every outer iteration (simulation.coordinates), so it
lands on a point where V(X)^T dE/dX = 0 with the normals V of the point itself; which point of that
set it reaches depends on its path, wherever dE/dX keeps a tangential part.  The implicit gradient
differentiates the equilibrium in the chart X = X* + V* u (+ M* u_M, the rigid modes' fields M* at
X*, with ``[solver] translate``) with V* and M* held at X*, a smooth function of theta.
:class:`HeldNormalCoordinates` and :class:`HeldTranslatingNormalCoordinates` solve in such a chart
(its base is the shape at construction), so that central finite differences of full solves
warm-started at X* measure the same derivative.
"""
from __future__ import annotations

import torch

from ..simulation.coordinates import ControlPointCoordinates, NormalCoordinates, TranslatingNormalCoordinates


class _Held:
    """Coordinates whose base (normals, mode fields) is the shape at construction: never re-based afterwards."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)  # which bases them once
        self._held = True

    def rebase(self) -> None:
        """Only at construction: afterwards the chart is held (the unknowns are kept)."""
        if not getattr(self, "_held", False):
            super().rebase()


class HeldNormalCoordinates(_Held, NormalCoordinates):
    """NormalCoordinates whose base and normals are those of the shape at construction, never re-based."""


class HeldTranslatingNormalCoordinates(_Held, TranslatingNormalCoordinates):
    """TranslatingNormalCoordinates whose base, normals and mode fields are those at construction."""


def held_coordinates(problem, settings):
    """The solver's unknowns over ``problem``'s current shape, in a chart held there."""
    if settings.translate is not None:
        return HeldTranslatingNormalCoordinates(problem.membrane, settings.translate, settings.rotate,
                                                settings.rotate_about)
    if settings.coordinates == "normal":
        return HeldNormalCoordinates(problem.membrane)
    return ControlPointCoordinates(problem.membrane)


def mode_fields(coordinates) -> torch.Tensor | None:
    """(K, C, 3) the rigid modes' fields M of the unknowns at their base (C-order), or None without modes."""
    if not isinstance(coordinates, TranslatingNormalCoordinates):
        return None
    fields = coordinates.rigid_fields
    return fields.detach().reshape(fields.shape[0], -1, 3)
