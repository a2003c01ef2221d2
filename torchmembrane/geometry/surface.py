"""Surface quantities of a parametrized membrane at a set of parameter points.

Conventions (lengths in nm):
    normal       n = (r_1 x r_2) / |r_1 x r_2|, the unit normal pointing out of the cell.
                 Shapes are built so that the cell lies on the side of -n (for the
                 lamellipodial hairpin the profile turns towards -z).
    metric       a_ij = r_i . r_j; area element sqrt(a) = |r_1 x r_2| (pointwise,
                 dimensionless: d sigma = sqrt(a) ds1 ds2).
    2nd form     b_ij = r_ij . n.
    curvature    principal curvatures are the eigenvalues of -a^{-1} b, positive where the
                 surface bends away from the outward normal (a sphere of radius R seen
                 from outside has k1 = k2 = 1/R).  H = (k1 + k2)/2 = -tr(a^{-1} b)/2,
                 K = k1 k2 = det b / det a, and k1 <= k2.  Units 1/nm, 1/nm^2.
    weights      quadrature weights including the area element: sum(weights) = area (nm^2).

All fields except ``weights`` are pointwise values.  A first-order Geometry
(``membrane(second_order=False)``) has None for r11, r12, r22, second_form and the curvatures.
"""
from __future__ import annotations

import dataclasses

import torch

from .fused import surface_fields, torch_fields


@dataclasses.dataclass(frozen=True)
class Geometry:
    """Membrane quantities at N points (see the module docstring for conventions).

    Attributes:
        params: (N, 2) parameter coordinates s.
        points: (N, 3) positions r.
        r1, r2: (N, 3) tangents dr/ds1, dr/ds2.
        r11, r12, r22: (N, 3) second derivatives of r.
        normals: (N, 3) unit outward normals.
        metric: (N, 2, 2) first fundamental form a_ij.
        second_form: (N, 2, 2) second fundamental form b_ij.
        area_element: (N,) sqrt(a).
        weights: (N,) quadrature weight times sqrt(a).
        mean_curvature, gaussian_curvature: (N,) H and K.
        k1, k2: (N,) principal curvatures, k1 <= k2.
    """

    params: torch.Tensor
    points: torch.Tensor
    r1: torch.Tensor
    r2: torch.Tensor
    r11: torch.Tensor
    r12: torch.Tensor
    r22: torch.Tensor
    normals: torch.Tensor
    metric: torch.Tensor
    second_form: torch.Tensor
    area_element: torch.Tensor
    weights: torch.Tensor
    mean_curvature: torch.Tensor
    gaussian_curvature: torch.Tensor
    k1: torch.Tensor
    k2: torch.Tensor

    @property
    def area(self) -> torch.Tensor:
        """Total area sum(weights), a scalar in nm^2."""
        return self.weights.sum()

    def __len__(self) -> int:
        return self.points.shape[0]


def geometry_from_derivatives(derivs: torch.Tensor, params: torch.Tensor, param_weights: torch.Tensor) -> Geometry:
    """Geometry from the position and its derivatives.

    Args:
        derivs: six (N, 3) tensors (or a (6, N, 3) tensor) r, r_1, r_2, r_11, r_12, r_22, or
            only the first three, in which case the second-order fields are None.
        params: (N, 2) parameter coordinates.
        param_weights: (N,) parameter-space weights (nm^2 for areas, nm for lines).

    Returns:
        Geometry with ``weights = param_weights * sqrt(a)``.
    """
    fields = surface_fields(derivs)  # one compiled pass where it applies (geometry.fused), else torch
    r, r1, r2, *second = derivs
    if fields is None:
        fields = torch_fields(r1, r2, tuple(second))
    n, metric, jac, *curved = fields
    first = dict(params=params, points=r, r1=r1, r2=r2, normals=n, metric=metric, area_element=jac,
                 weights=param_weights * jac)
    if not second:  # first order only: no second form, no curvatures
        return Geometry(**first, r11=None, r12=None, r22=None, second_form=None, mean_curvature=None,
                        gaussian_curvature=None, k1=None, k2=None)
    r11, r12, r22 = second
    second_form, mean, gauss, k1, k2 = curved
    return Geometry(**first, r11=r11, r12=r12, r22=r22, second_form=second_form, mean_curvature=mean,
                    gaussian_curvature=gauss, k1=k1, k2=k2)
