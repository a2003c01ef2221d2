"""The box spline against its defining integral, and its structural properties."""
import itertools
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.integrate import quad

from torchmembrane.geometry import boxspline

ROOT = Path(__file__).resolve().parents[1]


def integral_formula(u, v):
    """The paper's M(s1, s2) in lattice units, by adaptive quadrature over tau."""
    f = lambda t: (1 - abs(t)) * max(0.0, 1 - abs(u - t)) * max(0.0, 1 - abs(v - t))  # noqa: E731
    return quad(f, -1, 1, points=[0, u - 1, u, u + 1, v - 1, v, v + 1], epsabs=1e-15, limit=200)[0]


def piece(u, v, d, cell, orientation):
    """Derivative d of M(u, v) evaluated with the polynomial of a forced cell and triangle."""
    i, j = cell
    k = [tuple(c) for c in boxspline.offsets(orientation)]
    if (-i, -j) not in k:
        return 0.0
    vals = boxspline.local_basis(torch.tensor([u - i], dtype=torch.float64), torch.tensor([v - j], dtype=torch.float64), orientation)
    return vals[0, d, k.index((-i, -j))].item()


def test_table_matches_derivation():
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "derive_boxspline.py"), "--check"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_matches_integral_formula():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-2.5, 2.5, size=(200, 2))
    ours = boxspline.box_spline(torch.tensor(pts[:, 0]), torch.tensor(pts[:, 1])).numpy()
    ref = np.array([integral_formula(u, v) for u, v in pts])
    np.testing.assert_allclose(ours, ref, atol=1e-13)
    assert (ref > 0).sum() > 50  # the sample reaches into the support


def test_support_is_the_hexagon():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-3, 3, size=(4000, 2))
    u, v = pts[:, 0], pts[:, 1]
    # support: |u| < 2, |v| < 2, |u - v| < 2 (Minkowski sum of the doubled three directions)
    inside = (np.abs(u) < 2) & (np.abs(v) < 2) & (np.abs(u - v) < 2)
    vals = boxspline.box_spline(torch.tensor(u), torch.tensor(v)).numpy()
    assert np.all(vals[~inside] == 0.0)
    assert np.all(vals[inside] > 0.0)


@pytest.mark.parametrize("orientation", [0, 1])
def test_partition_of_unity_and_linear_reproduction(orientation):
    rng = np.random.default_rng(3)
    a = rng.uniform(0, 1, 300)
    b = rng.uniform(0, 1, 300) * (a if orientation == 0 else 1)
    if orientation == 1:
        a = rng.uniform(0, 1, 300) * b
    vals = boxspline.local_basis(torch.tensor(a), torch.tensor(b), orientation).numpy()  # (P, 6, 12)
    off = boxspline.offsets(orientation)
    total = vals.sum(-1)
    np.testing.assert_allclose(total[:, 0], 1.0, atol=1e-14)
    np.testing.assert_allclose(total[:, 1:], 0.0, atol=1e-13)
    # sum_j j1 M(x - j) = u, sum_j j2 M(x - j) = v (exact for linear functions)
    np.testing.assert_allclose(vals[:, 0] @ off[:, 0], a, atol=1e-14)
    np.testing.assert_allclose(vals[:, 0] @ off[:, 1], b, atol=1e-14)


def test_cubic_polynomials_lie_in_the_spline_space():
    """Every polynomial of degree <= 3 is a combination of shifts (Pi_3 in S_M)."""
    rng = np.random.default_rng(4)
    centres = np.array(list(itertools.product(range(-3, 6), repeat=2)))
    pts = rng.uniform(0, 3, size=(400, 2))
    u = torch.tensor(pts[:, 0:1] - centres[None, :, 0])
    v = torch.tensor(pts[:, 1:2] - centres[None, :, 1])
    design = boxspline.box_spline(u, v).numpy()  # (400, 81)
    for p, r in [(p, r) for p in range(4) for r in range(4 - p)]:
        target = pts[:, 0] ** p * pts[:, 1] ** r
        coef, *_ = np.linalg.lstsq(design, target, rcond=None)
        assert np.abs(design @ coef - target).max() < 1e-9 * max(1.0, np.abs(target).max()), (p, r)
    # a quartic monomial is not reproduced: the check can fail
    target = pts[:, 0] ** 4
    coef, *_ = np.linalg.lstsq(design, target, rcond=None)
    assert np.abs(design @ coef - target).max() > 1e-4


EDGE_CASES = {
    # (point on the edge as function of t, the two (cell, orientation) pieces sharing it)
    "diagonal": (lambda t: (t, t), ((0, 0), 0), ((0, 0), 1)),
    "vertical": (lambda t: (1.0, t), ((0, 0), 0), ((1, 0), 1)),
    "horizontal": (lambda t: (t, 1.0), ((0, 0), 1), ((0, 1), 0)),
}


@pytest.mark.parametrize("edge", sorted(EDGE_CASES))
def test_c2_across_every_kind_of_edge(edge):
    point, side_a, side_b = EDGE_CASES[edge]
    jumps = []
    for shift in itertools.product(range(-2, 2), repeat=2):
        for t in (0.13, 0.5, 0.91):
            u, v = point(t)
            u, v = u + shift[0], v + shift[1]
            cell_a = (side_a[0][0] + shift[0], side_a[0][1] + shift[1])
            cell_b = (side_b[0][0] + shift[0], side_b[0][1] + shift[1])
            for d in range(6):
                va = piece(u, v, d, cell_a, side_a[1])
                vb = piece(u, v, d, cell_b, side_b[1])
                jumps.append(abs(va - vb))
    assert max(jumps) < 1e-13


def test_third_derivatives_do_jump():
    """The test above can fail: the spline is C2 but not C3 across a diagonal edge."""
    coeffs = boxspline._coefficients()
    # third derivative d^3/da^3 of the centre piece on both sides of the diagonal at (0.5, 0.5)
    a = b = 0.5

    def d3(o):
        k = [tuple(c) for c in boxspline.offsets(o)].index((0, 0))
        base = coeffs[o, 0, k]
        from torchmembrane.geometry._boxspline_table import MONOMIALS

        return sum(c * p * (p - 1) * (p - 2) * a ** (p - 3) * b**r for c, (p, r) in zip(base, MONOMIALS) if p >= 3)

    assert abs(d3(0) - d3(1)) > 1e-3


@pytest.mark.parametrize("d, lower, step_axis", [(1, 0, 0), (2, 0, 1), (3, 1, 0), (4, 1, 1), (5, 2, 1)])
def test_derivatives_against_finite_differences(d, lower, step_axis):
    rng = np.random.default_rng(5 + d)
    h = 1e-6
    for o in (0, 1):
        pts = []
        while len(pts) < 50:
            a, b = rng.uniform(0.05, 0.95, 2)
            if (o == 0 and b < a - 0.05) or (o == 1 and a < b - 0.05):
                pts.append((a, b))
        a, b = (torch.tensor(x) for x in zip(*pts))
        exact = boxspline.local_basis(a, b, o)[:, d]
        da, db = (h, 0.0) if step_axis == 0 else (0.0, h)
        fd = (boxspline.local_basis(a + da, b + db, o)[:, lower] - boxspline.local_basis(a - da, b - db, o)[:, lower]) / (2 * h)
        torch.testing.assert_close(exact, fd, atol=1e-8, rtol=1e-7)


def test_derivative_name_is_checked():
    with pytest.raises(ValueError, match="derivative"):
        boxspline.box_spline(torch.zeros(1), torch.zeros(1), "d3")


def test_integral_is_one():
    """int M = 1 over its support (box splines are normalised), by a fine composite rule."""
    from torchmembrane.geometry.quadrature import make_rule, TRIANGLE_VERTICES

    rule = make_rule("gauss", q=1, order=4)  # exact for each quartic piece
    total = 0.0
    for i, j in itertools.product(range(-2, 2), repeat=2):
        for o in (0, 1):
            loc = rule.bary @ TRIANGLE_VERTICES[o]
            vals = boxspline.box_spline(torch.tensor(loc[:, 0] + i), torch.tensor(loc[:, 1] + j)).numpy()
            total += 0.5 * (rule.weights * vals).sum()
    assert math.isclose(total, 1.0, rel_tol=0, abs_tol=1e-14)
