"""Contact points s*(X) as differentiable functions of the shape, for the Jacobian of the fixed point.

Within a minimization the contact points are held (QuasistaticProblem.contact); at the fixed point
each is the closest surface point of its obstacle image F, the root of the stationarity condition

    c_a(s; X, F) = (r(s; X) - F) . r_a(s; X) = 0,                a = 1, 2,

so by the implicit function theorem, with the 2 x 2 matrix A_ab = dc_a/ds_b = r_a . r_b + (r - F) . r_ab,

    ds*/dX = -A^-1 dc/dX,        ds*/dF = -A^-1 dc/dF.

:func:`contact_shift` returns delta = -A^-1 c - (the same, detached): zero in value (s* is kept
exactly), with the derivative above (A itself is detached: its derivative multiplies c = 0).  On an
edge s2 = 0 or L2, where the projection is held on the edge, only s1 moves: delta_1 = -c_1 / A_11.

:func:`shifted_basis` moves the basis by delta to second order,

    phi(s* + delta)   = phi + phi_a delta_a + 1/2 phi_ab delta_a delta_b,
    phi_a(s* + delta) = phi_a + phi_ab delta_b,

exact in value (delta = 0) and in the first derivative in delta, which is all the Jacobian needs:
the distance terms read r and n, so their gradient in X reads phi and phi_a, whose derivatives in s
are phi_a and phi_ab.
"""
from __future__ import annotations

import torch

from ..geometry.basis import PointBasis


def contact_shift(geometry, images: torch.Tensor, params: torch.Tensor, L2: float) -> torch.Tensor:
    """delta (M, 2): zero, with the derivative of s* in the shape and the images (see the module docstring).

    Args:
        geometry: the Geometry (M points, second order) at the contact points s* of the shape X.
        images: (M, 3) the obstacle images F (differentiable where the obstacles are parameters).
        params: (M, 2) s*, to find the contacts on an edge.
    """
    e = geometry.points - images  # (M, 3)
    c = torch.stack([(e * geometry.r1).sum(-1), (e * geometry.r2).sum(-1)], -1)  # (M, 2)
    with torch.no_grad():
        r1, r2 = geometry.r1, geometry.r2
        a11 = (r1 * r1).sum(-1) + (e * geometry.r11).sum(-1)
        a12 = (r1 * r2).sum(-1) + (e * geometry.r12).sum(-1)
        a22 = (r2 * r2).sum(-1) + (e * geometry.r22).sum(-1)
        inverse = torch.stack([torch.stack([a22, -a12], -1), torch.stack([-a12, a11], -1)], -2)
        inverse = inverse / (a11 * a22 - a12**2)[:, None, None]  # (M, 2, 2)
        on_edge = (params[:, 1] <= 1e-12 * L2) | (params[:, 1] >= L2 * (1 - 1e-12))
        edge = torch.zeros_like(inverse)
        edge[:, 0, 0] = 1.0 / a11
        inverse = torch.where(on_edge[:, None, None], edge, inverse)
    shift = -torch.einsum("mab,mb->ma", inverse, c)
    return shift - shift.detach()


def shifted_basis(basis: PointBasis, delta: torch.Tensor) -> PointBasis:
    """The basis at s* + delta (M points), to second order in delta (see the module docstring)."""
    phi = basis.phi  # (6, M, 12): value, d1, d2, d11, d12, d22
    d1, d2 = delta[:, 0, None], delta[:, 1, None]  # (M, 1)
    value = phi[0] + phi[1] * d1 + phi[2] * d2 + 0.5 * (phi[3] * d1**2 + 2 * phi[4] * d1 * d2 + phi[5] * d2**2)
    first = phi[1] + phi[3] * d1 + phi[4] * d2
    second = phi[2] + phi[4] * d1 + phi[5] * d2
    return PointBasis(basis.index, torch.stack([value, first, second, phi[3], phi[4], phi[5]]), basis.params + delta)
