"""The banded Cholesky factors (optim.banded): the band order and storage, solves against dense algebra,
the definite shift against SuperLU's, and the fallback to SuperLU for wide bands."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

from torchmembrane.optim import banded, preconditioner
from torchmembrane.optim.banded import BandedCholesky, band_order, definite_cholesky, upper_band
from torchmembrane.optim.preconditioner import definite_factor, definite_lu


def periodic_grid_matrix(n1=16, n2=12, reach=3, seed=0, definite=True) -> scipy.sparse.csc_matrix:
    """A symmetric (n1 n2, n1 n2) matrix that couples grid points within ``reach`` in both directions,
    periodic in the first (the control points' coupling), numbered i1-major as the membrane numbers them."""
    rng = np.random.default_rng(seed)
    i1, i2 = np.meshgrid(np.arange(n1), np.arange(n2), indexing="ij")
    i1, i2 = i1.ravel(), i2.ravel()
    d1 = np.abs(i1[:, None] - i1[None, :])
    d1 = np.minimum(d1, n1 - d1)
    near = (d1 <= reach) & (np.abs(i2[:, None] - i2[None, :]) <= reach)
    a = np.where(near, rng.standard_normal(near.shape), 0.0)
    a = a + a.T
    if definite:
        a = a + (1.0 - np.linalg.eigvalsh(a)[0]) * np.eye(a.shape[0])
    return scipy.sparse.csc_matrix(a)


def test_the_band_order_narrows_the_periodic_grid_and_its_width_is_the_largest_offset():
    mat = periodic_grid_matrix()
    perm, width = band_order(mat)
    assert sorted(perm.tolist()) == list(range(mat.shape[0]))
    reordered = mat[perm][:, perm].tocoo()
    assert width == int(np.abs(reordered.row - reordered.col).max())
    natural = mat.tocoo()
    assert width < 0.6 * int(np.abs(natural.row - natural.col).max())  # the periodic wrap spans the matrix


def test_the_order_depends_on_the_pattern_alone_and_is_handed_out_as_a_copy():
    mat = periodic_grid_matrix()
    perm, width = band_order(mat)
    perm[:] = 0  # the caller may change what it got
    again, width_again = band_order(mat * 3.0 + scipy.sparse.identity(mat.shape[0]))  # same pattern, new values
    assert width_again == width and sorted(again.tolist()) == list(range(mat.shape[0]))
    assert np.array_equal(again, band_order(mat)[0])
    narrower = periodic_grid_matrix(reach=1)
    assert band_order(narrower)[1] < width  # another pattern, another order


def test_the_upper_band_holds_the_reordered_upper_triangle_and_the_shift():
    mat = periodic_grid_matrix(n1=8, n2=6, reach=2)
    perm, width = band_order(mat)
    band = upper_band(mat, perm, width, tau=0.25)
    reordered = mat[perm][:, perm].toarray() + 0.25 * np.eye(mat.shape[0])
    rebuilt = np.zeros_like(reordered)
    for i in range(mat.shape[0]):
        for j in range(i, min(mat.shape[0], i + width + 1)):
            rebuilt[i, j] = band[width + i - j, j]
    assert np.array_equal(rebuilt, np.triu(reordered))


@pytest.mark.parametrize("columns", [None, 3])
def test_the_banded_solve_is_the_dense_solve(columns):
    mat = periodic_grid_matrix()
    factor, tau = definite_cholesky(mat, shift=1e-6)
    rng = np.random.default_rng(1)
    rhs = rng.standard_normal(mat.shape[0] if columns is None else (mat.shape[0], columns))
    expected = np.linalg.solve(mat.toarray() + tau * np.eye(mat.shape[0]), rhs)
    got = factor.solve(rhs)
    assert got.shape == rhs.shape
    assert np.allclose(got, expected, rtol=0, atol=1e-12 * np.abs(expected).max())


def slightly_indefinite(relative: float) -> scipy.sparse.csc_matrix:
    """The grid matrix shifted so that its lowest eigenvalue is about -relative times its mean |diagonal|."""
    mat = periodic_grid_matrix()
    lowest = np.linalg.eigvalsh(mat.toarray())[0]
    scale = np.abs(mat.diagonal() - lowest).mean()
    return scipy.sparse.csc_matrix(mat - (lowest + relative * scale) * scipy.sparse.identity(mat.shape[0]))


@pytest.mark.parametrize("shift, make", [(1e-3, lambda: periodic_grid_matrix(definite=False)),
                                         (1e-6, lambda: slightly_indefinite(3e-5))])
def test_an_indefinite_matrix_gets_the_shift_superlu_gets(shift, make):
    """Far from definite (many tries), and just below (the schedule's jump from shift to 1e-4)."""
    mat = make()
    lowest = np.linalg.eigvalsh(mat.toarray())[0]
    assert lowest < 0
    factor, tau = definite_cholesky(mat, shift=shift)
    lu, tau_lu = definite_lu(mat, shift=shift)
    assert tau == tau_lu and tau > -lowest  # the same schedule, and only a shift past the lowest eigenvalue
    if shift == 1e-6:
        assert tau == pytest.approx(1e-4 * np.abs(mat.diagonal()).mean(), rel=1e-12)
    rhs = np.ones(mat.shape[0])
    assert np.allclose(factor.solve(rhs), lu.solve(rhs), rtol=0, atol=1e-10 * np.abs(lu.solve(rhs)).max())


def test_no_shift_within_the_tries_raises():
    mat = scipy.sparse.csc_matrix(np.diag([1.0, -1e9, 1.0]))
    with pytest.raises(np.linalg.LinAlgError, match="positive definite"):
        definite_cholesky(mat, shift=1e-6, max_tries=2)


def test_definite_factor_bands_narrow_matrices_and_leaves_wide_ones_to_superlu(monkeypatch):
    mat = periodic_grid_matrix(definite=False)
    factor, tau = definite_factor(mat, shift=1e-3)
    assert isinstance(factor, BandedCholesky)
    monkeypatch.setattr(preconditioner, "BAND_FLOPS", 0.0)
    wide, tau_wide = definite_factor(mat, shift=1e-3)
    assert isinstance(wide, scipy.sparse.linalg.SuperLU) and tau_wide == tau
    rhs = np.arange(mat.shape[0], dtype=float)
    assert np.allclose(factor.solve(rhs), wide.solve(rhs), rtol=0, atol=1e-10 * np.abs(wide.solve(rhs)).max())
    assert banded.BAND_FLOPS > 0  # the module's own budget is untouched
