"""Least-squares fit of the control points to a parametrized surface (the L2 projection)."""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import scipy.sparse.linalg
import torch

from .basis import ControlGrid, element_basis, sparse_basis
from .quadrature import make_rule


def fit_control_points(fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], grid: ControlGrid,
                       fit_order: int = 4, periodic_tol: float = 1e-8) -> np.ndarray:
    """The control points X (n1 - 1, n2 + 2, 3) that minimise int_S |r(s) - fn(s)|^2 ds (float64).

    A Gauss rule with ``fit_order`` x ``fit_order`` points on every triangle; the normal
    equations B^T W B Y = B^T W (f - (s1, 0, 0)) are solved by sparse LU, and X = Y + offset.

    Args:
        fn: ``fn(s1, s2) -> (..., 3)`` positions in nm for float64 tensors s1, s2; must satisfy
            fn(L1, s2) = fn(0, s2) + (x_max, 0, 0) to ``periodic_tol`` relative.
    """
    if not callable(fn):
        raise TypeError(f"fn must be callable fn(s1, s2) -> (..., 3), got {type(fn).__name__}")
    _check_periodic(fn, grid, periodic_tol)
    basis = element_basis(grid, make_rule("gauss", q=1, order=fit_order))
    s = torch.as_tensor(basis.params)
    target = _call_surface(fn, s[:, 0], s[:, 1], "fn").numpy()
    mat = sparse_basis(basis, grid.num_control, quantities=1)  # (N, C) values
    weighted = mat.T.multiply(basis.param_weights[None, :]).tocsr()
    normal = (weighted @ mat).tocsc()
    affine = np.zeros_like(target)
    affine[:, 0] = basis.params[:, 0]  # the (s1, 0, 0) part of r
    rhs = weighted @ (target - affine)
    y = scipy.sparse.linalg.splu(normal).solve(rhs)
    return y.reshape(grid.shape + (3,)) + grid.offset()


def _call_surface(fn, s1: torch.Tensor, s2: torch.Tensor, name: str) -> torch.Tensor:
    out = fn(s1, s2)
    if not isinstance(out, torch.Tensor):
        out = torch.as_tensor(np.asarray(out))
    if out.shape != s1.shape + (3,):
        raise ValueError(f"{name}(s1, s2) must return shape {tuple(s1.shape) + (3,)}, got {tuple(out.shape)}")
    out = out.detach().to(torch.float64).cpu()
    if not torch.isfinite(out).all():
        raise ValueError(f"{name} returned NaN or infinite values")
    return out


def _check_periodic(fn, grid: ControlGrid, tol: float) -> None:
    s2 = torch.linspace(0.0, grid.L2, 17, dtype=torch.float64)
    left = _call_surface(fn, torch.zeros_like(s2), s2, "fn")
    right = _call_surface(fn, torch.full_like(s2, grid.L1), s2, "fn")
    shift = torch.tensor([grid.x_max, 0.0, 0.0], dtype=torch.float64)
    gap = (right - left - shift).abs().max().item()
    scale = max(grid.x_max, grid.L2, left.abs().max().item())
    if not math.isfinite(gap) or gap > tol * scale:
        raise ValueError(
            f"fn is not periodic as required: fn(L1, s2) - fn(0, s2) must equal (x_max, 0, 0) = "
            f"({grid.x_max}, 0, 0); the largest deviation is {gap:.3g} nm"
        )
