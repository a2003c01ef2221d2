"""Non-conservative forces as energies of a frozen shape: tension (eq. 3) and volume (eq. 4).

The starred quantities (conormal a_n*, normal n*, length element ds*, area element
d sigma*) belong to a frozen shape M* and carry no gradient; only the positions r of
the current shape M are differentiated.  Each term is therefore linear in r,

    E_pull(M*)[M] = mu_pull int_{Gamma_r*} r . a_n* ds*,   -dE/dr = -mu_pull a_n* per length,
    E_vol(M*)[M]  = mu_vol  int_{M*}       r . n*  dsigma*, -dE/dr = -mu_vol n*  per area,

a constant force density on M*.  Signs: a_n* points into the membrane (LineSamples'
conormal), so the tension force -mu_pull a_n* pulls the rear edge away from the
membrane, stretching it (paper Fig. 1C); n* points out of the cell, so for mu_vol > 0
the force -mu_vol n* pushes the membrane inward (Fig. 1D).  Units: mu_pull is a line
tension in pN/nm, mu_vol a pressure in pN/nm^2; both energies are in pN nm.

The fixed point.  The shape is a fixed point of the map

    M* -> M = argmin_M  E(M*)[M]        (E = bending + tethers + pull + volume + penalties),

so a solver minimises with M* frozen (``EnergyInputs.frozen_geometry`` /
``frozen_boundary`` from ``membrane()`` / ``membrane.boundary()`` under no_grad),
sets M* to the minimiser and repeats until M* stops changing.  The frozen
quantities are detached here as well, so passing a differentiable shape is harmless, unless
``EnergyInputs.frozen_grad`` asks to keep their gradient (the implicit differentiation of
the fixed point, torchmembrane.implicit).
"""
from __future__ import annotations

import torch
from torch import nn

from .. import _checks
from ..geometry.vectors import dot
from .base import EnergyInputs, integrate, required


def frozen_work(points: torch.Tensor, directions: torch.Tensor, weights: torch.Tensor,
                detach: bool = True) -> torch.Tensor:
    """int r . v* dmu* ~ sum_i (r_i . v_i) w_i with v* and w* detached (nm^3 or nm^2).

    ``detach=False`` keeps the frozen shape's gradient: the implicit differentiation of the
    fixed point (torchmembrane.implicit) needs d/dM* of the frozen force.
    """
    if points.shape != directions.shape:
        raise ValueError(f"points have shape {tuple(points.shape)} but the frozen directions {tuple(directions.shape)}")
    if detach:
        directions, weights = directions.detach(), weights.detach()
    return integrate(dot(points, directions), weights)


def _same_samples(current, frozen, what: str, term: str) -> None:
    """Refuse a frozen shape sampled at other points or held in another dtype than the current one."""
    if current.points.shape != frozen.points.shape:
        raise ValueError(
            f"{term}: the current and frozen {what} have {current.points.shape[0]} and {frozen.points.shape[0]} "
            "points; sample both at the same parameter points"
        )
    if current.points.dtype != frozen.points.dtype:  # torch would promote the energy silently
        raise TypeError(
            f"{term}: the current {what} are {current.points.dtype} but the frozen ones {frozen.points.dtype}; "
            "evaluate both with the same membrane dtype"
        )


class Pull(nn.Module):
    """E_pull = mu_pull int_{Gamma_r*} r . a_n* ds* (eq. 3), the membrane tension at the rear.

    Reads ``EnergyInputs.boundary`` (current, differentiable) and ``frozen_boundary``
    (M*), both from ``membrane.boundary()`` with the same ``points_per_cell``.

    Args:
        mu_pull: line tension in pN/nm.
    """

    requires = frozenset({"boundary", "frozen_boundary"})

    def __init__(self, mu_pull: float):
        super().__init__()
        self.mu_pull = _checks.positive("mu_pull", mu_pull)

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        current = required(inputs, "boundary", "Pull")
        frozen = required(inputs, "frozen_boundary", "Pull")
        _same_samples(current, frozen, "boundaries", "Pull")
        return self.mu_pull * frozen_work(current.points, frozen.conormal, frozen.weights, not inputs.frozen_grad)

    def extra_repr(self) -> str:
        return f"mu_pull={self.mu_pull}"


class Volume(nn.Module):
    """E_vol = mu_vol int_{M*} r . n* dsigma* (eq. 4), the pressure that keeps the volume.

    Reads ``EnergyInputs.geometry`` (current) and ``frozen_geometry`` (M*), both at
    the membrane's quadrature points.

    Args:
        mu_vol: pressure (Lagrange multiplier) in pN/nm^2; > 0 pushes inward.
    """

    requires = frozenset({"frozen_geometry"})

    def __init__(self, mu_vol: float):
        super().__init__()
        self.mu_vol = _checks.positive("mu_vol", mu_vol)

    def forward(self, inputs: EnergyInputs) -> torch.Tensor:
        current = required(inputs, "geometry", "Volume")
        frozen = required(inputs, "frozen_geometry", "Volume")
        _same_samples(current, frozen, "geometries", "Volume")
        return self.mu_vol * frozen_work(current.points, frozen.normals, frozen.weights, not inputs.frozen_grad)

    def extra_repr(self) -> str:
        return f"mu_vol={self.mu_vol}"
