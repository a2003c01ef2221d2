"""The adjoint solve J^T lambda = b of the fixed point, and the checks that refuse a meaningless one.

J (residual.Linearization) is not symmetric and is never formed: GMRES (scipy) runs on the products
J^T v, preconditioned by the inverse of the exact sparse Hessian with the frozen state held,
H_frozen = QuasistaticProblem.exact_hessian (symmetric, so its inverse also preconditions J^T).  J
differs from H_frozen by the derivatives of the frozen shape and of the contact points, small
against the elastic terms, so GMRES needs a few products (tests/test_implicit.py counts them).

Before the solve :func:`smallest_eigenvalue` checks that H_frozen is positive definite in the
unknowns: a zero or negative eigenvalue (a free gauge direction, a saddle) makes dX*/dtheta
undefined, and :class:`~torchmembrane.implicit.errors.EquilibriumError` names the eigenvalue.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
import torch

from .errors import EquilibriumError

DENSE_LIMIT = 4000  # unknowns up to which the eigenvalues come from a dense eigensolver


def bordered(approx):
    """The Hessian in u = (w, u_M) with rigid modes as one HessianApproximation (n + K, n + K):

        [[A, B], [B^T, K]],     A = P + U U^T in w,  (B, K) = approx.modes,

    the border and corner already holding the low-rank shares (QuasistaticProblem.exact_hessian), so the
    low rank of the whole is U padded with K zero rows.  ``approx`` without modes is returned as it is.
    """
    if approx.modes is None:
        return approx
    border, corner = (t.detach().cpu().double().numpy() for t in approx.modes)
    matrix = scipy.sparse.bmat([[approx.matrix, scipy.sparse.csc_matrix(border)],
                                [scipy.sparse.csc_matrix(border.T), scipy.sparse.csc_matrix(0.5 * (corner + corner.T))]],
                               format="csc")
    low = approx.low_rank
    if low is not None:
        low = np.vstack([low, np.zeros((corner.shape[0], low.shape[1]))])
    return type(approx)(matrix, low, definite=approx.definite)


def hessian_extremes(approx) -> tuple[float, float]:
    """(smallest, largest) eigenvalue of P + U U^T (HessianApproximation in the unknowns)."""
    mat, u = approx.matrix, approx.low_rank
    n = mat.shape[0]
    if n <= DENSE_LIMIT:
        dense = mat.toarray()
        if u is not None:
            dense = dense + u @ u.T
        values = scipy.linalg.eigvalsh(0.5 * (dense + dense.T))
        return float(values[0]), float(values[-1])
    op = scipy.sparse.linalg.aslinearoperator(mat)
    if u is not None:
        op = op + scipy.sparse.linalg.aslinearoperator(u) @ scipy.sparse.linalg.aslinearoperator(u.T)
    large = scipy.sparse.linalg.eigsh(op, k=1, which="LA", return_eigenvectors=False)[0]
    small = scipy.sparse.linalg.eigsh(op, k=1, which="SA", return_eigenvectors=False, tol=1e-8)[0]
    return float(small), float(large)


def check_definite(approx, rel_tol: float) -> tuple[float, float]:
    """Refuse (EquilibriumError) unless the smallest eigenvalue exceeds ``rel_tol`` times the largest."""
    small, large = hessian_extremes(approx)
    if small <= rel_tol * abs(large):
        kind = "indefinite" if small < -rel_tol * abs(large) else "singular"
        raise EquilibriumError(
            f"the Hessian in the free unknowns is {kind} at the equilibrium: smallest eigenvalue {small:.3e} "
            f"against a largest of {large:.3e} pN/nm (tolerance {rel_tol:.1e} of it), so dX*/dtheta is not "
            "defined there; hold the free directions (a gauge term such as [effects.mesh], or normal coordinates)",
            kind)
    return small, large


def solve_adjoint(product, rhs: torch.Tensor, precondition, rtol: float, max_products: int = 500):
    """lambda with J^T lambda = rhs by preconditioned GMRES; (lambda, products used).

    Args:
        product: v -> J^T v on (n,) tensors.
        rhs: (n,) the loss's gradient in the unknowns.
        precondition: v -> H_frozen^-1 v on (n,) tensors.
        rtol: relative residual |J^T lambda - rhs| / |rhs| to reach (checked on the true residual).
    """
    n = rhs.numel()
    like = rhs
    b = rhs.detach().cpu().double().numpy()
    norm = float(np.linalg.norm(b))
    if norm == 0.0:
        return torch.zeros_like(rhs), 0
    count = [0]

    def matvec(v):
        count[0] += 1
        out = product(torch.as_tensor(np.asarray(v).reshape(-1), dtype=like.dtype, device=like.device))
        return out.detach().cpu().double().numpy()

    def psolve(v):
        out = precondition(torch.as_tensor(np.asarray(v).reshape(-1), dtype=like.dtype, device=like.device))
        return out.detach().cpu().double().numpy()

    op = scipy.sparse.linalg.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    pre = scipy.sparse.linalg.LinearOperator((n, n), matvec=psolve, dtype=np.float64)
    restart = min(n, 50)
    x, info = scipy.sparse.linalg.gmres(op, b, M=pre, rtol=rtol, atol=0.0, restart=restart,
                                        maxiter=max(1, max_products // restart))
    residual = float(np.linalg.norm(matvec(x) - b)) / norm
    if info != 0 or not residual <= 10 * rtol:
        raise EquilibriumError(
            f"the adjoint system J^T lambda = dL/du did not solve: relative residual {residual:.2e} after "
            f"{count[0]} products (GMRES info {info}, target {rtol:.1e}); the fixed point's Jacobian is singular "
            "or too ill-conditioned here", "adjoint")
    return torch.as_tensor(x, dtype=like.dtype, device=like.device), count[0]
