"""The exact sparse Hessian of per-point energy densities, assembled in the solver's unknowns.

A term that is a sum over points of a density of the point's 18 numbers
D_i = (r, r_1, r_2, r_11, r_12, r_22)(s_i) has a Hessian in D that is block diagonal,
one 18 x 18 block H_i per point (:func:`block_hessians`, all blocks from one batched
pass).  With r(s_i) = sum_k phi_k(s_i) X_{j_k} and unknowns u that move control point j
along m directions, X_j = X_j^base + sum_a u_{j,a} v_{j,a}, the chain rule maps the
block to the 12 m unknowns of the point's control points,

    K_i = Psi_i^T H_i Psi_i,    Psi_i[(d, c), (k, a)] = phi_{d,k}(s_i) (v_{j_k, a})_c,   (18, 12 m)

and the Hessian is sum_i K_i scattered to the rows and columns of those unknowns
(:func:`assemble`).  X is linear in u, so nothing else enters: this is the exact Hessian
of the densities, indefinite where they are (a shift makes it definite, see
optim.preconditioner.definite_lu).  For the normal displacements m = 1 (v = nu), for
free control points m = 3 (v = e_x, e_y, e_z).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse
import torch


def block_hessians(energy: Callable[[torch.Tensor], torch.Tensor], derivs: torch.Tensor) -> torch.Tensor:
    """Per-point Hessians (N, 18, 18) of a sum of per-point densities of D (6, N, 3).

    The 18 Hessian-vector products with the probes e_k repeated at every point give
    column k of every block; they run as one batched backward pass.
    """
    d = derivs.detach().clone().requires_grad_(True)
    n = derivs.shape[1]
    probes = torch.zeros((18,) + tuple(derivs.shape), dtype=derivs.dtype, device=derivs.device)
    k = torch.arange(18, device=derivs.device)
    probes[k, k // 3, :, k % 3] = 1.0  # probe k: e_(k % 3) in quantity k // 3 at every point
    with torch.enable_grad():
        (grad,) = torch.autograd.grad(energy(d), d, create_graph=True)
        if not grad.requires_grad:  # the energy is linear in D
            return torch.zeros(n, 18, 18, dtype=derivs.dtype, device=derivs.device)
        (hv,) = torch.autograd.grad(grad, d, probes, is_grads_batched=True, allow_unused=True)
    h = hv.detach().permute(2, 1, 3, 0).reshape(n, 18, 18)  # (N, row (d, c), column k)
    return 0.5 * (h + h.transpose(1, 2))


def reduced_blocks(phi: torch.Tensor, index: torch.Tensor, blocks: torch.Tensor,
                   directions: torch.Tensor) -> torch.Tensor:
    """K_i = Psi_i^T H_i Psi_i (M, 12 m, 12 m): the blocks in the unknowns (see the module docstring).

    Args:
        phi: (6, M, 12) basis quantities at the points; index: (M, 12) their control points.
        blocks: (M, 18, 18) Hessians in D, rows and columns ordered (quantity, xyz).
        directions: (C, m, 3) the directions v_{j, a} of each control point's unknowns.
    """
    m = directions.shape[1]
    v = directions[index]  # (M, 12, m, 3)
    psi = phi.permute(1, 0, 2)[:, :, None, :, None] * v.permute(0, 3, 1, 2)[:, None]  # (M, 6, 3, 12, m)
    psi = psi.reshape(phi.shape[1], 18, 12 * m)
    return psi.transpose(1, 2) @ blocks @ psi


_PATTERNS: dict = {}  # (index tensor, m, n) -> the CSC pattern of assemble, for index tensors that are kept


def _pattern(index: torch.Tensor, m: int, n: int):
    """(indptr, indices, slot) of the CSC matrix assemble builds: entry e of the flattened matrices adds to
    data[slot[e]].  Kept for the last few index tensors (element_points keeps its own)."""
    for key, value in _PATTERNS.items():
        if key[0] is index and key[1:] == (m, n):
            return value
    dof = (index[..., None] * m + torch.arange(m, device=index.device)).reshape(index.shape[0], -1).cpu().numpy()
    rows = np.broadcast_to(dof[:, :, None], (dof.shape[0], dof.shape[1], dof.shape[1])).reshape(-1)
    cols = np.broadcast_to(dof[:, None, :], (dof.shape[0], dof.shape[1], dof.shape[1])).reshape(-1)
    keys, slot = np.unique(cols.astype(np.int64) * n + rows, return_inverse=True)  # column-major: CSC order
    indptr = np.searchsorted(keys // n, np.arange(n + 1))
    value = (indptr, (keys % n).astype(np.int32), slot.reshape(-1))
    if len(_PATTERNS) >= 4:
        _PATTERNS.pop(next(iter(_PATTERNS)))
    _PATTERNS[(index, m, n)] = value
    return value


def assemble(index: torch.Tensor, matrices: torch.Tensor, m: int, n: int, keep: bool = False) -> scipy.sparse.csc_matrix:
    """sum_i of the (12 m, 12 m) matrices scattered to the unknowns of their control points, (n, n).

    Args:
        index: (M, 12) control points of each matrix; unknown a of control point j is j m + a.
        matrices: (M, 12 m, 12 m).
        keep: ``index`` is kept and used again (element_points): its sparsity pattern is kept too,
            and the assembly is one weighted count into it instead of a sort.
    """
    values = matrices.reshape(-1).detach().cpu().double().numpy()
    if keep:
        indptr, indices, slot = _pattern(index, m, n)
        data = np.bincount(slot, weights=values, minlength=indices.shape[0])
        return scipy.sparse.csc_matrix((data, indices, indptr), shape=(n, n))
    dof = (index[..., None] * m + torch.arange(m, device=index.device)).reshape(index.shape[0], -1)  # (M, 12 m)
    rows = dof[:, :, None].expand(matrices.shape)
    cols = dof[:, None, :].expand(matrices.shape)
    return scipy.sparse.coo_matrix(
        (values, (rows.reshape(-1).cpu().numpy(), cols.reshape(-1).cpu().numpy())), shape=(n, n)).tocsc()


def identity_element_matrices(blocks: torch.Tensor, phi: torch.Tensor, points_per_triangle: int,
                              quantities: int = 6) -> torch.Tensor:
    """(2E, 36, 36) sum over each element's points of Phi^T H Phi for free control points (Phi = phi kron I).

    ``blocks`` (N, 18, 18) and ``phi`` (6, N, 12) in element order (:func:`element_points`).  The
    basis at the p-th point of every element of one orientation is the same, so with
    B_(p, d, f) = phi_(p, d) phi_(p, f)^T (12, 12), one table per orientation,

        out[(k, a), (l, b)] = sum_(p, d, f) H_p[(d, a), (f, b)] B_(p, d, f)[k, l]:

    one product (E 9, P k^2) x (P k^2, 144) per orientation, the coefficients of every element's
    nine (a, b) in its rows.  The same as ``reduced_blocks`` with identity directions, summed per
    element.  ``quantities``: only the first k of (r, r_1, r_2, r_11, r_12, r_22) enter (the blocks
    vanish beyond 3 k): a density of r and the first fundamental form (the re-parametrization's) has
    k = 3, a product of a quarter the size.  At k = 3 and the section 4 size this takes half the time
    of the two contractions (sum_d phi_d H, then with phi_f) it replaced; at k = 6 the same.
    """
    p, k = points_per_triangle, quantities
    e = blocks.shape[0] // (2 * p)
    h = blocks[:, :3 * k, :3 * k].reshape(2, e, p, k, 3, k, 3)  # (o, e, p, d, a, f, b)
    coef = h.permute(0, 1, 4, 6, 2, 3, 5).reshape(2, e * 9, p * k * k)
    f = phi[:k].reshape(k, 2, e, p, 12)[:, :, 0].permute(1, 2, 0, 3)  # (2, P, k, 12)
    table = (f[:, :, :, None, :, None] * f[:, :, None, :, None, :]).reshape(2, p * k * k, 144)  # B_(p, d, f)
    out = torch.bmm(coef, table).reshape(2, e, 3, 3, 12, 12).permute(0, 1, 4, 2, 5, 3)  # (o, e, k, a, l, b)
    return out.reshape(2 * e, 36, 36)


def point_hessian(blocks: torch.Tensor, phi: torch.Tensor, index: torch.Tensor, directions: torch.Tensor,
                  group: int = 1) -> scipy.sparse.csc_matrix:
    """The Hessian (n, n) in the unknowns of a sum of per-point densities with the blocks (M, 18, 18) in D.

    Args:
        blocks: (M, 18, 18) the densities' Hessians in D (block_hessians, or closed forms);
            phi (6, M, 12), index (M, 12) the points' basis.
        directions: (C, m, 3) the unknowns' directions; n = C m.
        group: consecutive runs of this many points share their control points (the
            quadrature points of one element): their matrices are summed before the scatter.
    """
    mats = reduced_blocks(phi, index, blocks, directions)
    if group > 1:
        mats = mats.reshape(-1, group, *mats.shape[1:]).sum(1)
    m = directions.shape[1]
    return assemble(element_index(index, group), mats, m, directions.shape[0] * m, keep=group > 1)


def mode_coupling(blocks: torch.Tensor, phi: torch.Tensor, index: torch.Tensor, directions: torch.Tensor,
                  modes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The coupling of rigid modes to the per-point unknowns through per-point density Hessians.

    A mode moves the control points by a field M_k (X -> X + tau M_k), so the point's numbers by
    dD_i = Phi_i M_k (the spline with the field as coefficients; a translation t gives
    dD_i = (t, 0, 0, 0, 0, 0)).  With h_ik = H_i dD_ik the Hessian's border and corner are

        B[(j, a), k] = sum_i (Psi_i^T h_ik)_(j, a),     K_kl = sum_i dD_ik . h_il,

    the same as V^T H_X M and M^T H_X M of the densities (one Hessian-vector product per mode),
    from the blocks already built.

    Args:
        blocks: (N, 18, 18); phi (6, N, 12), index (N, 12): the points' basis.
        directions: (C, m, 3) the per-point unknowns' directions.
        modes: (K, C, 3) the mode fields at the control points.

    Returns:
        (B (C m, K), K (K, K)).
    """
    k, n = modes.shape[0], blocks.shape[0]
    m = directions.shape[1]
    moved = torch.einsum("dis,kisc->kidc", phi, modes[:, index]).reshape(k, n, 18)  # dD_ik
    h = torch.einsum("nab,knb->kna", blocks, moved)  # (K, N, 18)
    corner = torch.einsum("kna,lna->kl", moved, h)
    q = torch.einsum("dis,kidc->kisc", phi, h.reshape(k, n, 6, 3))  # sum_d phi_d h_d, (K, N, 12, 3)
    per_point = torch.einsum("isac,kisc->kisa", directions[index], q)  # Psi_i^T h_ik, (K, N, 12, m)
    dof = (index[..., None] * m + torch.arange(m, device=index.device)).reshape(-1)
    border = h.new_zeros(k, directions.shape[0] * m).index_add_(1, dof, per_point.reshape(k, -1))
    return border.T, corner


def element_index(index: torch.Tensor, group: int) -> torch.Tensor:
    """index[::group], kept with ``index`` (so that assemble finds its pattern again)."""
    if group == 1:
        return index
    cache = getattr(index, "_element_index", None)
    if cache is None or cache[0] != group:
        cache = (group, index[::group])
        index._element_index = cache
    return cache[1]


def element_points(basis):
    """The quadrature points in (orientation, cell, point) order, so that the P points of one element are
    consecutive: (order (N,), phi (6, N, 12), index (N, 12)) in the basis's device and dtype, kept on the basis."""
    key = (basis.phi.device, basis.phi.dtype)
    cache = basis.__dict__.get("_element_points")
    if cache is None or cache[0] != key:
        two, p, e = 2, basis.points_per_triangle, basis.num_cells
        order = torch.arange(two * p * e, device=basis.phi.device).reshape(two, p, e).transpose(1, 2).reshape(-1)
        phi = basis.phi.detach().reshape(two, 6, p, 12).permute(1, 0, 2, 3)[:, :, None]
        phi = phi.expand(6, two, e, p, 12).reshape(6, -1, 12)
        index = basis.index.permute(0, 2, 1)[:, :, None].expand(two, e, p, 12).reshape(-1, 12)
        cache = (key, (order, phi, index))
        basis.__dict__["_element_points"] = cache
    return cache[1]


def reduce_matrix(matrix: scipy.sparse.spmatrix, reduction: scipy.sparse.spmatrix | None) -> scipy.sparse.csc_matrix:
    """V^T M V for a matrix M (3C, 3C) in the control points and unknowns X = X_base + V u."""
    if reduction is None:
        return scipy.sparse.csc_matrix(matrix)
    reduction = scipy.sparse.csc_matrix(reduction)
    return (reduction.T @ matrix @ reduction).tocsc()


__all__ = ["assemble", "block_hessians", "element_index", "element_points", "identity_element_matrices",
           "mode_coupling", "point_hessian", "reduce_matrix", "reduced_blocks"]
