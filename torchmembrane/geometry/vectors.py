"""Row-wise products of 3-vectors, the most frequent small operation of the geometry.

PyTorch's CPU reduction over a last dimension of size 3 is slow: ``(a * b).sum(-1)`` over
5376 rows takes about 200 us, of which the product is 20; the same sum as a matrix-vector
product with ones takes 40 us, and its backward pass is an outer product instead of an
expand and a reduction.  For three terms both add in order, so the two agree bit for bit
(tests/test_membrane.py).  Shapes: a, b (..., 3).
"""
from __future__ import annotations

import torch


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a . b (...) for a, b (..., 3): (a * b).sum(-1), computed as (a * b) @ (1, 1, 1)."""
    prod = a * b
    return prod @ prod.new_ones(3)


__all__ = ["dot"]
