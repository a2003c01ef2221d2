"""The three-direction quartic box spline (paper section 3.2), evaluated exactly.

Lattice units: u = s1 / h1, v = s2 / h2.  The unit cell [0,1]^2 with corner (i, j)
is cut by its diagonal into two triangles,

    orientation 0 (lower):  0 <= b <= a <= 1
    orientation 1 (upper):  0 <= a <= b <= 1

with local coordinates (a, b) = (u - i, v - j).  On either triangle exactly twelve
shifted box splines are non-zero; their polynomial pieces come from
``_boxspline_table.py`` (derived with ``scripts/derive_boxspline.py``).

Derivatives are exact: the coefficient tables are differentiated term by term.

Shape legend: ``...`` any batch shape; 12 the box splines of one triangle;
6 the quantities (value, d_a, d_b, d_aa, d_ab, d_bb).
"""
from __future__ import annotations

import functools

import numpy as np
import torch

from . import _boxspline_table as _table

#: names of the six quantities, in the order of the second-last axis of :func:`local_basis`
DERIVATIVES = ("value", "d1", "d2", "d11", "d12", "d22")
_ORDERS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))


@functools.lru_cache(maxsize=None)
def _coefficients() -> np.ndarray:
    """Coefficients (2, 6, 12, 15) of every derivative of every piece, in MONOMIALS order."""
    base = np.asarray(_table.NUMERATORS, dtype=np.float64) / _table.DENOMINATOR  # (2, 12, 15)
    index = {m: k for k, m in enumerate(_table.MONOMIALS)}
    out = np.zeros((2, 6, 12, len(_table.MONOMIALS)))
    for d, (da, db) in enumerate(_ORDERS):
        for k, (p, r) in enumerate(_table.MONOMIALS):
            if p < da or r < db:
                continue
            factor = np.prod(np.arange(p - da + 1, p + 1)) * np.prod(np.arange(r - db + 1, r + 1))
            out[:, d, :, index[(p - da, r - db)]] += factor * base[:, :, k]
    return out


def offsets(orientation: int) -> np.ndarray:
    """Centres (12, 2) of the box splines non-zero on a triangle, relative to the cell corner."""
    return np.asarray(_table.OFFSETS[orientation], dtype=np.int64)


def _monomials(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a**p * b**r for every monomial of degree <= 4: (..., 15)."""
    pa = torch.stack([a**p for p in range(5)], dim=-1)
    pb = torch.stack([b**r for r in range(5)], dim=-1)
    return torch.stack([pa[..., p] * pb[..., r] for p, r in _table.MONOMIALS], dim=-1)


def local_basis(a: torch.Tensor, b: torch.Tensor, orientation: torch.Tensor | int) -> torch.Tensor:
    """Values and derivatives of the twelve box splines at local points of a triangle.

    Args:
        a, b: (...) local coordinates in the unit cell (lattice units).
        orientation: (...) or int, 0 for the lower and 1 for the upper triangle.

    Returns:
        (..., 6, 12): quantity (value, d/da, d/db, d2/da2, d2/dadb, d2/db2) for each
        of the twelve box splines centred at ``offsets(orientation)``.
    """
    coeff = torch.as_tensor(_coefficients(), dtype=a.dtype, device=a.device)  # (2, 6, 12, 15)
    mono = _monomials(a, b)  # (..., 15)
    if isinstance(orientation, int):
        return torch.einsum("...m,dkm->...dk", mono, coeff[orientation])
    both = torch.einsum("...m,odkm->...odk", mono, coeff)  # (..., 2, 6, 12)
    idx = orientation.long()[..., None, None, None].expand(*orientation.shape, 1, 6, 12)
    return torch.gather(both, -3, idx).squeeze(-3)


def locate(u: torch.Tensor, v: torch.Tensor):
    """Cell corner, local coordinates and orientation of lattice points.

    Points on a cell edge are assigned to the cell on their lower-left side; the
    spline is C2, so the other side gives the same values up to second derivatives.

    Returns:
        i, j (...) integer cell corner; a, b (...) local coordinates; orientation (...) in {0, 1}.
    """
    i = torch.floor(u)
    j = torch.floor(v)
    a = u - i
    b = v - j
    orientation = (b > a).long()
    return i.long(), j.long(), a, b, orientation


def box_spline(u: torch.Tensor, v: torch.Tensor, derivative: str = "value") -> torch.Tensor:
    """The box spline M centred at the origin, or one of its derivatives, at lattice points.

    Args:
        u, v: (...) lattice coordinates.
        derivative: one of :data:`DERIVATIVES` (derivatives are with respect to u, v).

    Returns:
        (...) values; zero outside the hexagonal support.
    """
    if derivative not in DERIVATIVES:
        raise ValueError(f"derivative must be one of {DERIVATIVES}, got {derivative!r}")
    d = DERIVATIVES.index(derivative)
    i, j, a, b, orientation = locate(u, v)
    basis = local_basis(a, b, orientation)[..., d, :]  # (..., 12)
    table = torch.as_tensor(np.stack([offsets(0), offsets(1)]), device=u.device)  # (2, 12, 2)
    centre = table[orientation]  # (..., 12, 2)
    # the box spline centred at the origin is the one whose centre, seen from the cell, is (-i, -j)
    hit = (centre[..., 0] == -i[..., None]) & (centre[..., 1] == -j[..., None])
    return torch.where(hit, basis, torch.zeros_like(basis)).sum(-1)
