"""Quadrature rules on the triangles of the three-direction mesh.

A rule is a set of barycentric points with weights that sum to one; integrating
over a parameter triangle of area |e| multiplies the weights by |e|.

Rules:
    ``"paper"``   the paper's refinement: every triangle is cut into q**2 congruent
                  sub-triangles and each contributes its centroid with weight 1/q**2
                  (exact for linear integrands only; second order for smooth ones).
    ``"radon7"``  Radon's symmetric 7-point rule, exact for polynomials of degree 5,
                  applied on each of the q**2 sub-triangles (q = 1: on the triangle).
    ``"gauss"``   the collapsed (conical) Gauss product rule with m x m points, exact
                  for degree 2m - 1, on each of the q**2 sub-triangles.  Not symmetric.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import roots_jacobi, roots_legendre

RULES = ("paper", "radon7", "gauss")


@dataclasses.dataclass(frozen=True)
class Quadrature:
    """Barycentric quadrature on a triangle.

    Attributes:
        name: rule name, as accepted by :func:`make_rule`.
        q: number of sub-triangles along an edge (the rule is composite for q > 1).
        bary: (P, 3) barycentric coordinates of the points.
        weights: (P,) weights, summing to one.
        degree: highest polynomial degree integrated exactly.
    """

    name: str
    q: int
    bary: np.ndarray
    weights: np.ndarray
    degree: int

    @property
    def size(self) -> int:
        return len(self.weights)


def _radon7():
    s = math.sqrt(15.0)
    a1, a2 = (6 - s) / 21, (6 + s) / 21
    w1, w2 = (155 - s) / 1200, (155 + s) / 1200
    pts = [(1 / 3, 1 / 3, 1 / 3)]
    wts = [9 / 40]
    for a, w in ((a1, w1), (a2, w2)):
        b = 1 - 2 * a
        pts += [(a, a, b), (a, b, a), (b, a, a)]
        wts += [w, w, w]
    return np.array(pts), np.array(wts), 5


def _collapsed_gauss(m: int):
    """Stroud's conical product: x = (1 - y) t, with Gauss-Jacobi in y and Gauss-Legendre in t."""
    ty, wy = roots_jacobi(m, 1.0, 0.0)  # weight (1 - y) on [-1, 1]
    y = (ty + 1) / 2
    wy = wy / 4  # (dy = dty/2) * ((1 - y) = (1 - ty)/2)
    tt, wt = roots_legendre(m)
    t = (tt + 1) / 2
    wt = wt / 2
    yy, tt2 = np.meshgrid(y, t, indexing="ij")
    x = (1 - yy) * tt2
    w = np.outer(wy, wt) * 2  # normalise: triangle area 1/2
    pts = np.stack([1 - x - yy, x, yy], axis=-1).reshape(-1, 3)
    return pts, w.reshape(-1), 2 * m - 1


def _sub_triangles(q: int) -> np.ndarray:
    """Barycentric vertices (q**2, 3, 3) of the congruent refinement of a triangle."""
    h = 1.0 / q
    tris = []
    for i in range(q):
        for j in range(q - i):
            p = lambda ii, jj: (ii * h, jj * h, 1 - (ii + jj) * h)  # noqa: E731
            tris.append((p(i, j), p(i + 1, j), p(i, j + 1)))
            if i + j <= q - 2:
                tris.append((p(i + 1, j), p(i + 1, j + 1), p(i, j + 1)))
    return np.array(tris)


def make_rule(rule: str = "paper", q: int = 4, order: int = 4) -> Quadrature:
    """Build a quadrature rule.

    Args:
        rule: one of :data:`RULES`.
        q: sub-triangles per edge (q >= 1); for ``"paper"`` this is the paper's q.
        order: points per direction of the ``"gauss"`` rule (m >= 1).
    """
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    if not isinstance(q, (int, np.integer)) or isinstance(q, bool) or q < 1:
        raise ValueError(f"q must be an integer >= 1, got {q!r}")
    if rule == "paper":
        base_pts, base_w, degree = np.array([[1 / 3, 1 / 3, 1 / 3]]), np.array([1.0]), 1
    elif rule == "radon7":
        base_pts, base_w, degree = _radon7()
    else:
        if not isinstance(order, (int, np.integer)) or order < 1:
            raise ValueError(f"order must be an integer >= 1, got {order!r}")
        base_pts, base_w, degree = _collapsed_gauss(int(order))
    subs = _sub_triangles(int(q))  # (S, 3, 3)
    bary = np.einsum("pk,skc->spc", base_pts, subs).reshape(-1, 3)
    weights = np.tile(base_w, len(subs)) / len(subs)
    return Quadrature(name=rule, q=int(q), bary=bary, weights=weights, degree=degree)


#: vertices (a, b) of the two triangle orientations in local cell coordinates
TRIANGLE_VERTICES = np.array(
    [
        [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]],  # orientation 0: 0 <= b <= a <= 1
        [[0.0, 0.0], [1.0, 1.0], [0.0, 1.0]],  # orientation 1: 0 <= a <= b <= 1
    ]
)


def local_points(rule: Quadrature, orientation: int) -> np.ndarray:
    """Local cell coordinates (P, 2) of the rule's points on a triangle of one orientation."""
    return rule.bary @ TRIANGLE_VERTICES[orientation]
