"""The translation predictor: start each solve where the last step's drift would put the membrane.

A protruding lamellipodium advances as a whole, about 9 nm a step at 87 nm/s and dt = 0.1 s
(docs/model.md).  The solve finds that advance through the translation unknown
(``[solver] translate``, simulation.coordinates.TranslatingNormalCoordinates), but from the
last step's shape the barbed ends that grew in the filament step sit 9 nm inside the
membrane, and the fixed point needed five outer iterations to get there.  Before the solve
this process moves the control points rigidly by

    Delta = v dt t,        v = (c_n - c_(n-1)) / dt_(n-1),        c = int_Gamma_r (r . t) ds / int_Gamma_r ds,

t the translation direction and c the mean position of the rear boundary along it (the
offset of the rear plane r . d = c, which the rear penalty leaves free; the re-parametrization
holds the boundary, so c moves only with the surface).  A rigid translation changes no
term of the energy but the contacts and the frozen forces' work: the solve has the same
equilibria and reaches one from closer, in two or three outer iterations.  Where a soft mode
has more than one minimum (the rotation about the front on a coarse grid) the two starts may
end in different ones (tests/test_predictor.py).
The first step, and a step after a checkpoint without this process's state, predict nothing.
"""
from __future__ import annotations

import math

import torch

from ..process import Event, Process, StepContext


class TranslationPredictor(Process):
    """Before the solve: translate the membrane by the last step's velocity times dt (see the module docstring).

    Args:
        direction: (3,) the translation direction t (normalized here), the solver's ``translate``.
        points_per_cell: samples of the rear boundary per cell.
    """

    name = "translation_predictor"
    phase = "before"
    order = 45  # last before the solve: after the filament step (40), whose ends it is to reach

    def __init__(self, direction, points_per_cell: int = 4):
        super().__init__()
        t = torch.as_tensor(direction, dtype=torch.float64)
        self.register_buffer("direction", t / torch.linalg.vector_norm(t))
        self.points_per_cell = points_per_cell
        # the rear offset c and the step length dt at the last prediction (NaN: none yet)
        self.register_buffer("last", torch.tensor([math.nan, math.nan], dtype=torch.float64))

    def offset(self, membrane) -> float:
        """c (nm): the mean of r . t over the rear boundary Gamma_r."""
        with torch.no_grad():
            line = membrane.boundary(self.points_per_cell)
            t = self.direction.to(line.geometry.points)
            return float((line.weights * (line.geometry.points @ t)).sum() / line.weights.sum())

    def step(self, ctx: StepContext) -> list[Event]:
        membrane = ctx.problem.membrane
        c = self.offset(membrane)
        c_last, dt_last = (float(v) for v in self.last)
        self.last.copy_(torch.tensor([c, ctx.dt], dtype=torch.float64))
        if not (math.isfinite(c_last) and dt_last > 0):
            return []
        shift = (c - c_last) / dt_last * ctx.dt
        with torch.no_grad():
            membrane.control_points.add_(shift * self.direction.to(membrane.control_points))
        return []
