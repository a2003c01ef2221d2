"""Quadrature rules integrate the polynomials they claim to, and no more."""
import math

import numpy as np
import pytest

from torchmembrane.geometry.quadrature import TRIANGLE_VERTICES, local_points, make_rule


def monomial_integral(p, r):
    """int_T x^p y^r over the unit triangle {x, y >= 0, x + y <= 1}, divided by its area."""
    return 2 * math.factorial(p) * math.factorial(r) / math.factorial(p + r + 2)


def rule_integral(rule, p, r):
    x, y = rule.bary[:, 1], rule.bary[:, 2]
    return (rule.weights * x**p * y**r).sum()


@pytest.mark.parametrize(
    "name, q, order, degree",
    [("paper", 1, 4, 1), ("paper", 4, 4, 1), ("radon7", 1, 4, 5), ("radon7", 3, 4, 5), ("gauss", 1, 3, 5), ("gauss", 2, 5, 9)],
)
def test_exact_up_to_degree(name, q, order, degree):
    rule = make_rule(name, q=q, order=order)
    assert rule.degree == degree
    assert math.isclose(rule.weights.sum(), 1.0, abs_tol=1e-15)
    for d in range(degree + 1):
        for p in range(d + 1):
            assert abs(rule_integral(rule, p, d - p) - monomial_integral(p, d - p)) < 1e-14, (p, d - p)
    # one degree higher is not exact (so the check above can fail)
    errs = [abs(rule_integral(rule, p, degree + 1 - p) - monomial_integral(p, degree + 1 - p)) for p in range(degree + 2)]
    assert max(errs) > 1e-12


def test_paper_rule_is_the_centroid_refinement():
    rule = make_rule("paper", q=3)
    assert rule.size == 9
    np.testing.assert_allclose(rule.weights, 1 / 9)
    # the q^2 centroids lie on the lattice (i + k/3)/q of the paper
    scaled = rule.bary[:, :2] * 3 * 3
    assert np.allclose(scaled, np.round(scaled))
    assert len({tuple(np.round(b, 12)) for b in rule.bary}) == 9


def test_points_lie_in_their_triangle():
    rule = make_rule("gauss", q=2, order=3)
    for o in (0, 1):
        a, b = local_points(rule, o).T
        assert np.all((a >= 0) & (a <= 1) & (b >= 0) & (b <= 1))
        assert np.all(b <= a + 1e-15) if o == 0 else np.all(a <= b + 1e-15)
    assert TRIANGLE_VERTICES.shape == (2, 3, 2)


@pytest.mark.parametrize("kwargs, match", [(dict(q=0), "q must"), (dict(q=1.5), "q must"), (dict(rule="simpson"), "rule must"),
                                           (dict(rule="gauss", order=0), "order must")])
def test_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_rule(**kwargs)
