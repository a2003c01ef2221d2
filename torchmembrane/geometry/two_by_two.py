"""Closed forms for batches of 2 x 2 matrices (metrics, their inverses and mixed traces).

A batched ``torch.linalg.solve`` of 2 x 2 systems is one library call per use but costs, with its
backward pass, about a third of a re-parametrization's evaluation at the section 4 size; these are
a few elementwise products.  Shapes: a, b (..., 2, 2); vectors as their two components (...).
"""
from __future__ import annotations

import torch


def determinant(a: torch.Tensor) -> torch.Tensor:
    """det a (...) = a11 a22 - a12 a21."""
    return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]


def adjugate_trace(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """tr(adj(a) b) (...) = det(a) tr(a^-1 b), symmetric in a and b.

    With adj(a) = [[a22, -a12], [-a21, a11]]: a22 b11 + a11 b22 - a12 b21 - a21 b12.
    """
    return (a[..., 1, 1] * b[..., 0, 0] + a[..., 0, 0] * b[..., 1, 1]
            - a[..., 0, 1] * b[..., 1, 0] - a[..., 1, 0] * b[..., 0, 1])


def solve(a: torch.Tensor, b1: torch.Tensor, b2: torch.Tensor) -> torch.Tensor:
    """x (..., 2) with a x = (b1, b2): adj(a) b / det a."""
    return torch.stack([a[..., 1, 1] * b1 - a[..., 0, 1] * b2, a[..., 0, 0] * b2 - a[..., 1, 0] * b1], -1) \
        / determinant(a)[..., None]


def quadratic_form(a: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """x^T a x (...) for x (..., 2): a11 x1^2 + (a12 + a21) x1 x2 + a22 x2^2 (a sum over the 2 x 2 entries
    would reduce over two dimensions of 2, which costs PyTorch's CPU kernels more than the arithmetic)."""
    x1, x2 = x[..., 0], x[..., 1]
    return a[..., 0, 0] * x1 * x1 + (a[..., 0, 1] + a[..., 1, 0]) * x1 * x2 + a[..., 1, 1] * x2 * x2
