"""A sparse preconditioner from the projected Hessian of the local energy terms.

Most terms of the membrane energy are sums over quadrature points of a density that
depends on that point's 18 numbers D_i = (r, r_1, r_2, r_11, r_12, r_22)(s_i) only
(bending, local area, tangential friction, and push/tether distances taken at a
fixed nearest point).  Their Hessian with respect to D is block diagonal, 18 x 18 per
point, so 18 Hessian-vector products with the probe vectors e_k repeated at every
point give all blocks at once (one batched pass, optim.hessian.block_hessians).  Each block is projected onto the positive
semidefinite cone (negative eigenvalues set to zero), mapped to the 12 control points
of its triangle,

    K_e = sum_{p in e} Phi_p^T H_p^+ Phi_p,     Phi_p: (18, 36), entries phi_{d,p,k},

and assembled into a sparse (3C, 3C) matrix, to which ``shift`` times its mean
diagonal is added.  Its sparse LU factors give ``apply(v) = P^{-1} v``.  Non-local
terms (the global area, the rear boundary) are left to the quasi-Newton updates.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from .banded import BAND_FLOPS, band_order, definite_cholesky, shifts
from .hessian import block_hessians  # the per-point blocks, one batched pass (also the Newton solver's)


def definite_lu(mat: scipy.sparse.spmatrix, shift: float = 1e-6, max_tries: int = 12):
    """Sparse LU of ``mat + tau I``, with tau the smallest tried shift that makes it positive definite.

    The matrix is symmetric: a symmetric ordering and diagonal pivots make the LU an
    L D L^T, and by Sylvester's law of inertia the signs of diag(U) = D are those of
    the eigenvalues.  ``tau = shift * mean |diag|`` first, then 1e-4, 1e-3, ... times it
    (a Levenberg-Marquardt shift) until no pivot is negative or zero.

    Returns:
        (lu, tau): the factors (scipy SuperLU) and the absolute shift used.
    """
    eye = scipy.sparse.identity(mat.shape[0], format="csc")
    for tau in shifts(mat, shift, max_tries):
        lu = scipy.sparse.linalg.splu((mat + tau * eye).tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                      options={"SymmetricMode": True})
        pivots = lu.U.diagonal()
        if np.array_equal(lu.perm_r, lu.perm_c) and bool(np.all(pivots > 0)):
            return lu, tau


def definite_factor(mat: scipy.sparse.spmatrix, shift: float = 1e-6):
    """(factor, tau): ``mat + tau I`` factorized with the smallest tried shift that makes it definite.

    The banded Cholesky (optim.banded.definite_cholesky) while its n b^2 flops stay below
    ``BAND_FLOPS``, else SuperLU (:func:`definite_lu`); both shift alike, and ``factor.solve`` is
    (mat + tau I)^-1 either way.
    """
    order = band_order(mat)
    if mat.shape[0] * float(order[1]) ** 2 <= BAND_FLOPS:
        return definite_cholesky(mat, shift, order=order)
    return definite_lu(mat, shift)


def project_psd(blocks: torch.Tensor) -> torch.Tensor:
    """Blocks (N, n, n) with their negative eigenvalues set to zero."""
    vals, vecs = torch.linalg.eigh(blocks)
    return (vecs * vals.clamp(min=0.0)[:, None, :]) @ vecs.transpose(1, 2)


def assemble(membrane, blocks: torch.Tensor) -> scipy.sparse.csc_matrix:
    """Sparse (3C, 3C) matrix sum_e K_e from per-point blocks in the membrane's point order."""
    basis = membrane.basis
    index = basis.index  # (2, 12, E)
    e, p = basis.num_cells, basis.points_per_triangle
    phi = basis.phi.detach().reshape(2, 6, p, 12)  # (2, 6, P, 12)
    h = blocks.reshape(2, p, e, 6, 3, 6, 3)
    k = torch.einsum("opedcfg,odpk,ofpl->oekclg", h, phi, phi)  # (2, E, 12, 3, 12, 3)
    dof = (index.transpose(1, 2)[..., None] * 3 + torch.arange(3, device=index.device)).reshape(2, e, 36)  # (2, E, 36)
    rows = dof[..., :, None].expand(2, e, 36, 36)
    cols = dof[..., None, :].expand(2, e, 36, 36)
    n = 3 * membrane.grid.num_control
    values = k.reshape(2, e, 36, 36)
    mat = scipy.sparse.coo_matrix(
        (values.reshape(-1).cpu().double().numpy(), (rows.reshape(-1).cpu().numpy(), cols.reshape(-1).cpu().numpy())),
        shape=(n, n),
    )
    return mat.tocsc()


def point_gram(grid, params: np.ndarray, weights: np.ndarray, directions: np.ndarray,
               basis: tuple[np.ndarray, np.ndarray] | None = None) -> scipy.sparse.csc_matrix:
    """Sparse (3C, 3C) matrix sum_k w_k (phi_k phi_k^T) kron (d_k d_k^T) of the values at parameter points.

    The Gauss-Newton Hessian of  sum_k w_k (r(s_k) . d_k)^2 / 2  with respect to the control
    points: the local part of the rear-boundary penalty, or a point contact with normal d_k.

    Args:
        params: (M, 2) parameter points; weights: (M,); directions: (3,) or (M, 3).
        basis: ``point_basis(grid, params)`` when the caller keeps it for fixed points.
    """
    from ..geometry.basis import point_basis

    index, phi = point_basis(grid, params) if basis is None else basis  # (M, 12), (6, M, 12)
    val = phi[0]  # (M, 12)
    n = 3 * grid.num_control
    directions = np.asarray(directions, dtype=np.float64)
    if directions.ndim == 1:  # one direction d for all points: (sum_k w_k phi_k phi_k^T) kron (d d^T)
        return scipy.sparse.kron(scalar_point_gram(grid, index, val, weights), np.outer(directions, directions),
                                 format="csc")
    dd = directions[:, :, None] * directions[:, None, :]  # (M, 3, 3)
    blocks = (weights[:, None, None, None, None] * val[:, :, None, None, None] * val[:, None, :, None, None]
              * dd[:, None, None])  # (M, 12, 12, 3, 3)
    dof = index[..., None] * 3 + np.arange(3)  # (M, 12, 3)
    rows = np.broadcast_to(dof[:, :, None, :, None], blocks.shape)
    cols = np.broadcast_to(dof[:, None, :, None, :], blocks.shape)
    return scipy.sparse.coo_matrix((blocks.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(n, n)).tocsc()


def scalar_point_gram(grid, index: np.ndarray, val: np.ndarray, weights: np.ndarray) -> scipy.sparse.csc_matrix:
    """Sparse (C, C) sum_k w_k phi_k phi_k^T of the basis values val (M, 12) at control points index (M, 12)."""
    rows = np.broadcast_to(index[:, :, None], (index.shape[0], 12, 12)).reshape(-1)
    cols = np.broadcast_to(index[:, None, :], (index.shape[0], 12, 12)).reshape(-1)
    values = (weights[:, None, None] * val[:, :, None] * val[:, None, :]).reshape(-1)
    c = grid.num_control
    return scipy.sparse.coo_matrix((values, (rows, cols)), shape=(c, c)).tocsc()


def isotropic_point_gram(grid, params: np.ndarray, weights: np.ndarray) -> scipy.sparse.csc_matrix:
    """Sparse (3C, 3C) sum_k w_k (phi_k phi_k^T) kron I: the Hessian of sum_k w_k |r(s_k) - r0_k|^2 / 2.

    One scalar Gram matrix, then its Kronecker product with I: nine times fewer entries to sort than
    the three axes' :func:`point_gram` summed (36 to 4-9 ms a re-parametrization at the section 4 size).
    """
    from ..geometry.basis import point_basis

    index, phi = point_basis(grid, params)
    return scipy.sparse.kron(scalar_point_gram(grid, index, phi[0], weights), scipy.sparse.identity(3), format="csc")


@dataclasses.dataclass(frozen=True)
class HessianApproximation:
    """A sparse PSD approximation P (3C, 3C) of the Hessian plus low-rank terms U U^T (U: (3C, r))."""

    matrix: scipy.sparse.csc_matrix
    low_rank: np.ndarray | None = None
    definite: bool = True  # False: P may be indefinite (exact blocks); factorize shifts it until it is not
    #: with rigid modes (QuasistaticProblem.exact_hessian(modes=...)): the border V^T H M (n, K) and the
    #: corner M^T H M (K, K), torch tensors
    modes: tuple | None = None

    def factorize(self, reference: torch.Tensor, shift: float = 1e-6,
                  reduction: scipy.sparse.spmatrix | None = None) -> Callable[[torch.Tensor], torch.Tensor]:
        """``apply(v) ~ (P + U U^T)^{-1} v`` by sparse LU and the Woodbury identity.

        Args:
            reference: a tensor whose dtype and device the results take.
            shift: relative diagonal shift, times the mean diagonal of the matrix.
            reduction: V (3C, n) when the unknowns are u with X = X_base + V u (e.g. normal
                displacements): the matrix becomes V^T P V and U becomes V^T U.
        """
        mat, u = self.matrix, self.low_rank
        if reduction is not None:
            reduction = scipy.sparse.csc_matrix(reduction)
            mat = (reduction.T @ mat @ reduction).tocsc()
            u = None if u is None else reduction.T @ u
        if self.definite:
            diag = mat.diagonal()
            scale = float(np.mean(np.abs(diag))) if diag.size else 1.0
            mat = mat + scipy.sparse.identity(mat.shape[0], format="csc") * (shift * max(scale, 1e-300))
            lu = scipy.sparse.linalg.splu(mat.tocsc())
        else:
            lu, tau = definite_factor(mat, shift)
            mat = mat + scipy.sparse.identity(mat.shape[0], format="csc") * tau
        if u is not None:
            pu = lu.solve(u)  # P^{-1} U
            core = np.linalg.inv(np.eye(u.shape[1]) + u.T @ pu)  # (r, r)

        def apply(v: torch.Tensor) -> torch.Tensor:
            x = lu.solve(v.detach().cpu().double().numpy())
            if u is not None:
                x = x - pu @ (core @ (u.T @ x))
            return torch.as_tensor(x, dtype=reference.dtype, device=reference.device)

        apply.matrix = mat  # for tests and diagnostics
        return apply


def local_hessian(membrane, local_energy: Callable[[torch.Tensor], torch.Tensor], extra: list | None = None,
                  low_rank: list | None = None) -> HessianApproximation:
    """The projected local Hessian (see the module docstring) plus ``extra`` and ``low_rank`` terms.

    Args:
        membrane: the Membrane (element backend).
        local_energy: maps the periodic derivatives D (6, N, 3) (as ``membrane.derivatives()``)
            to the sum of the local energy terms.
        extra: further sparse (3C, 3C) PSD matrices to add (e.g. :func:`point_gram`).
        low_rank: vectors u (3C,) whose outer products u u^T are added, applied with the
            Woodbury identity (e.g. sqrt(2 mu_area) dA/dX for the global area penalty).
    """
    with torch.no_grad():
        derivs = membrane.derivatives()
    mat = assemble(membrane, project_psd(block_hessians(local_energy, derivs)))
    for m in extra or []:
        mat = mat + m
    u = np.stack([v.detach().cpu().double().numpy() for v in low_rank], axis=1) if low_rank else None
    return HessianApproximation(mat.tocsc(), u)


def local_hessian_preconditioner(membrane, local_energy: Callable[[torch.Tensor], torch.Tensor], shift: float = 1e-6,
                                 extra: list | None = None, low_rank: list | None = None,
                                 reduction: scipy.sparse.spmatrix | None = None,
                                 ) -> Callable[[torch.Tensor], torch.Tensor]:
    """``apply(v) ~ H^{-1} v``: :func:`local_hessian` factorized (see HessianApproximation.factorize)."""
    approx = local_hessian(membrane, local_energy, extra=extra, low_rank=low_rank)
    return approx.factorize(membrane.control_points, shift=shift, reduction=reduction)
