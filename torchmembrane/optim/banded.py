"""Banded Cholesky factors of the sparse Hessians, shifted until positive definite.

The Newton solve, its predictor and the re-parametrization factorize one symmetric
sparse matrix H (n, n) of the grid's control points a few times per time step.  A
control point couples to its neighbours within three cells, so under a bandwidth-reducing
order (reverse Cuthill-McKee, scipy.sparse.csgraph) H has a band of half-width b of a
few grid rows, and LAPACK's banded Cholesky (``scipy.linalg.cholesky_banded``) costs
n b^2 flops on dense band storage.  At the section 4 size (n = 432, b = 196; the
re-parametrization's n = 1296, b = 215) it factorizes 3-5 times faster than SuperLU with
its minimum-degree order, up to 33 x 49 (n = 4896, b = 431; benchmarks/README.md).  For
wider bands the sparse LU's fill grows slower than the band's n b^2, so above
``BAND_FLOPS`` optim.preconditioner.definite_factor leaves the matrix to SuperLU
(definite_lu there).

The shift is definite_lu's (:func:`shifts`, shared): tau = shift * mean |diag H| first, then
1e-4, 1e-3, ... times the mean diagonal, until the factorization exists.  A Cholesky factor
of H + tau I exists exactly when it is positive definite, which is what the LDL^T pivots'
signs test in definite_lu (Sylvester's law of inertia).
"""
from __future__ import annotations

import functools

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.sparse.csgraph import reverse_cuthill_mckee

BAND_FLOPS = 1e9  # n b^2 above which SuperLU factorizes instead (measured faster banded up to 9e8: 33 x 49)


def _canonical(mat: scipy.sparse.spmatrix) -> scipy.sparse.csc_matrix:
    """``mat`` as CSC with sorted, summed entries; summed on a copy, so the caller's matrix is left as it is."""
    csc = scipy.sparse.csc_matrix(mat)
    if not csc.has_canonical_format:
        csc = csc.copy()
        csc.sum_duplicates()
    return csc


def _entries(mat: scipy.sparse.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(rows, cols, values) of the stored entries of ``mat``, read off its CSC arrays (duplicates summed)."""
    csc = _canonical(mat)
    cols = np.repeat(np.arange(csc.shape[1]), np.diff(csc.indptr))
    return csc.indices, cols, csc.data


def band_order(mat: scipy.sparse.spmatrix) -> tuple[np.ndarray, int]:
    """(perm, b): a reverse Cuthill-McKee order of the symmetric ``mat`` (n, n) and the half-bandwidth
    b = max |pos(i) - pos(j)| over its entries (i, j), pos the inverse of perm.

    It depends on the pattern alone, which the solve keeps from build to build (optim.hessian.assemble
    with ``keep``), so the last few patterns' orders are kept (:func:`_pattern_order`).
    """
    csc = _canonical(mat)
    perm, width = _pattern_order(csc.shape[0], csc.indptr.tobytes(), csc.indices.tobytes())
    return perm.copy(), width


@functools.lru_cache(maxsize=8)
def _pattern_order(n: int, indptr: bytes, indices: bytes) -> tuple[np.ndarray, int]:
    """:func:`band_order` of the CSC pattern (n, indptr, indices), int32 or int64 arrays as bytes."""
    dtype = np.int64 if len(indptr) == 8 * (n + 1) else np.int32
    ptr, idx = np.frombuffer(indptr, dtype=dtype), np.frombuffer(indices, dtype=dtype)
    pattern = scipy.sparse.csc_matrix((np.ones(idx.size), idx, ptr), shape=(n, n))
    perm = reverse_cuthill_mckee(pattern.tocsr(), symmetric_mode=True).astype(np.int64)
    pos = np.empty_like(perm)
    pos[perm] = np.arange(n)
    cols = np.repeat(np.arange(n), np.diff(ptr))
    width = int(np.abs(pos[idx] - pos[cols]).max()) if idx.size else 0
    return perm, width


class BandedCholesky:
    """``solve(b) = (H + tau I)^-1 b`` from the banded Cholesky factor U^T U of the reordered matrix.

    Args:
        factor: (b + 1, n) upper band storage of U (``scipy.linalg.cholesky_banded``).
        perm: (n,) the order: row k of the factored matrix is row perm[k] of H.
    """

    def __init__(self, factor: np.ndarray, perm: np.ndarray):
        self.factor, self.perm = factor, perm

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x (n,) or (n, k) with (H + tau I) x = rhs."""
        rhs = np.asarray(rhs, dtype=np.float64)
        out = np.empty_like(rhs)
        out[self.perm] = scipy.linalg.cho_solve_banded((self.factor, False), rhs[self.perm], check_finite=False)
        return out


def upper_band(mat: scipy.sparse.spmatrix, perm: np.ndarray, width: int, tau: float = 0.0) -> np.ndarray:
    """(width + 1, n) LAPACK upper band storage of P (H + tau I) P^T: entry (i, j), i <= j, at [width + i - j, j].

    Only the upper triangle of the reordered matrix is read (H is symmetric).
    """
    rows, cols, values = _entries(mat)
    pos = np.empty_like(perm)
    pos[perm] = np.arange(perm.size)
    row, col = pos[rows], pos[cols]
    upper = row <= col
    band = np.zeros((width + 1, mat.shape[0]))
    band[width + row[upper] - col[upper], col[upper]] = values[upper]
    band[width] += tau  # the diagonal: the band's last row
    return band


def shifts(mat: scipy.sparse.spmatrix, shift: float = 1e-6, max_tries: int = 12):
    """The absolute shifts tau to try, in order: shift * mean |diag|, then 1e-4, 1e-3, ... times it
    (a Levenberg-Marquardt schedule); raises LinAlgError when ``max_tries`` were not enough."""
    diag = mat.diagonal()
    scale = max(float(np.mean(np.abs(diag))) if diag.size else 1.0, 1e-300)
    relative = shift
    for _ in range(max_tries):
        tau = relative * scale
        yield tau
        relative = max(10 * relative, 1e-4)
    raise np.linalg.LinAlgError(f"no shift up to {tau:.3g} makes the Hessian approximation positive definite")


def definite_cholesky(mat: scipy.sparse.spmatrix, shift: float = 1e-6, max_tries: int = 12,
                      order: tuple[np.ndarray, int] | None = None) -> tuple[BandedCholesky, float]:
    """(factor, tau): the banded Cholesky factor of ``mat + tau I``, tau the first of :func:`shifts` that
    makes it positive definite.

    Args:
        mat: symmetric sparse (n, n).
        shift: the first relative shift (times mean |diag|).
        order: (perm, b) from :func:`band_order`, if already known for this pattern.
    """
    perm, width = order if order is not None else band_order(mat)
    for tau in shifts(mat, shift, max_tries):
        band = upper_band(mat, perm, width, tau)  # built again on a retry: cheaper than copying every time
        try:
            factor = scipy.linalg.cholesky_banded(band, overwrite_ab=True, lower=False, check_finite=False)
        except np.linalg.LinAlgError:  # a non-positive pivot: not definite at this shift
            continue
        return BandedCholesky(factor, perm), tau
