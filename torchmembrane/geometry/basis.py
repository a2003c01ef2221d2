"""The control grid and the fixed basis matrices that map control points to the surface.

Control grid (paper section 3.2): n1 x n2 parameter points with h_i = L_i / (n_i - 1),
box-spline centres at (j1 h1, j2 h2) for j1 = 0 .. n1 - 1 and j2 = -1 .. n2.  The
periodic identification x((n1 - 1) h1, j2) = x(0, j2) + (x_max, 0, 0) leaves
(n1 - 1) x (n2 + 2) free control points X.

How the shift enters.  Write X_j = Y_j + (j1 h1, 0, 0).  Because the box splines
reproduce linear functions and L1 = x_max, the shifted identification of X is the
plain periodic identification of Y, and

    r(s) = (s1, 0, 0) + sum_j Y_j M(s / h - j),        Y periodic in j1 with period n1 - 1.

So every basis matrix acts on Y = X - offset, and the affine part (s1, 0, 0) is
added to the value (and e_x to the s1-derivative).

Shape legend: C = (n1 - 1)(n2 + 2) control points, N quadrature points,
P points per triangle, E_c = (n1 - 1)(n2 - 1) cells (2 E_c triangles), M arbitrary
parameter points, 6 quantities (value, d1, d2, d11, d12, d22 with respect to s).

The numpy functions (:func:`element_basis`, :func:`point_basis`, :func:`sparse_basis`)
build the tables in float64; :class:`Basis` (an ``nn.Module`` of non-persistent
buffers, so it follows ``.to()`` and stays out of every state dict) and
:class:`PointBasis` hold them as torch tensors and do the products with Y.
"""
from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import scipy.sparse
import torch
from torch import nn

from . import boxspline
from .fused import point_product
from .quadrature import Quadrature, local_points

#: the smallest valid grid: two distinct control columns per period, one row of cells
MIN_N1, MIN_N2 = 3, 2


@dataclasses.dataclass(frozen=True)
class ControlGrid:
    """The parameter grid of a membrane (lengths in nm).

    Attributes:
        n1, n2: parameter points in s1 (periodic) and s2.
        x_max: period in x, equal to L1.
        L2: parameter length in s2.
    """

    n1: int
    n2: int
    x_max: float
    L2: float

    def __post_init__(self):
        for name, value, low in (("n1", self.n1, MIN_N1), ("n2", self.n2, MIN_N2)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool):
                raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
            if value < low:
                raise ValueError(f"{name} must be >= {low} (the smallest valid grid), got {value}")
        for name, value in (("x_max", self.x_max), ("L2", self.L2)):
            if not isinstance(value, (int, float, np.floating, np.integer)) or isinstance(value, bool):
                raise TypeError(f"{name} must be a number in nm, got {type(value).__name__}")
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a positive finite length in nm, got {value}")

    @property
    def L1(self) -> float:
        return float(self.x_max)

    @property
    def h1(self) -> float:
        return self.x_max / (self.n1 - 1)

    @property
    def h2(self) -> float:
        return self.L2 / (self.n2 - 1)

    @property
    def shape(self) -> tuple[int, int]:
        """(columns, rows) of free control points: (n1 - 1, n2 + 2)."""
        return (self.n1 - 1, self.n2 + 2)

    @property
    def num_control(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def num_cells(self) -> int:
        return (self.n1 - 1) * (self.n2 - 1)

    def offset(self) -> np.ndarray:
        """(n1 - 1, n2 + 2, 3) the affine part (j1 h1, 0, 0) with X = Y + offset."""
        out = np.zeros(self.shape + (3,))
        out[:, :, 0] = np.arange(self.shape[0])[:, None] * self.h1
        return out

    def flat_control_points(self) -> np.ndarray:
        """(n1 - 1, n2 + 2, 3) control points of the flat sheet r(s) = (s1, s2, 0)."""
        out = self.offset()
        out[:, :, 1] = (np.arange(self.shape[1]) - 1)[None, :] * self.h2
        return out


def _scales(grid: ControlGrid) -> np.ndarray:
    """Chain-rule factors (6,) from lattice derivatives to derivatives with respect to s."""
    h1, h2 = grid.h1, grid.h2
    return np.array([1.0, 1 / h1, 1 / h2, 1 / h1**2, 1 / (h1 * h2), 1 / h2**2])


def control_index(grid: ControlGrid, i: np.ndarray, j: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Flat control indices (..., 12) of the box splines acting on triangles of cells (i, j)."""
    table = np.stack([boxspline.offsets(0), boxspline.offsets(1)])  # (2, 12, 2)
    off = table[orientation]  # (..., 12, 2)
    col = np.mod(i[..., None] + off[..., 0], grid.shape[0])
    row = j[..., None] + off[..., 1] + 1  # rows j2 = -1 .. n2 are stored as 0 .. n2 + 1
    return col * grid.shape[1] + row


@dataclasses.dataclass(frozen=True)
class ElementBasis:
    """Basis of a quadrature rule on every triangle of a grid (identical per orientation).

    Attributes:
        index: (2, E_c, 12) flat control indices of each triangle's box splines.
        phi: (2, 6, P, 12) basis quantities at the rule's points, derivatives in s.
        params: (N, 2) parameter coordinates s of the points, N = 2 E_c P,
            ordered (orientation, point, cell).
        param_weights: (N,) parameter-space quadrature weights (sum = L1 L2).
    """

    index: np.ndarray
    phi: np.ndarray
    params: np.ndarray
    param_weights: np.ndarray


def element_basis(grid: ControlGrid, rule: Quadrature) -> ElementBasis:
    """Assemble the per-orientation basis of ``rule`` on ``grid`` (numpy, float64)."""
    ci, cj = np.meshgrid(np.arange(grid.n1 - 1), np.arange(grid.n2 - 1), indexing="ij")
    ci, cj = ci.reshape(-1), cj.reshape(-1)  # (E_c,)
    scale = _scales(grid)[:, None, None]
    index, phi, params = [], [], []
    for o in (0, 1):
        loc = local_points(rule, o)  # (P, 2)
        vals = boxspline.local_basis(torch.from_numpy(loc[:, 0]), torch.from_numpy(loc[:, 1]), o)  # (P, 6, 12)
        phi.append(vals.numpy().transpose(1, 0, 2) * scale)  # (6, P, 12)
        index.append(control_index(grid, ci, cj, np.full(ci.shape, o)))
        s1 = (ci[None, :] + loc[:, 0:1]) * grid.h1  # (P, E_c)
        s2 = (cj[None, :] + loc[:, 1:2]) * grid.h2
        params.append(np.stack([s1, s2], axis=-1).reshape(-1, 2))
    area = grid.h1 * grid.h2 / 2
    weights = np.tile(np.repeat(rule.weights * area, grid.num_cells), 2)
    return ElementBasis(np.stack(index), np.stack(phi), np.concatenate(params), weights)


def point_basis(grid: ControlGrid, s: np.ndarray):
    """Basis at arbitrary parameter points.

    s1 is wrapped into the period; s2 must lie in [0, L2] (points on the ends belong to
    the first and last cell row).

    Args:
        s: (M, 2) parameter coordinates in nm.

    Returns:
        index (M, 12) flat control indices and phi (6, M, 12) basis quantities in s.
    """
    s = np.asarray(s, dtype=np.float64)
    u = np.mod(s[:, 0] / grid.h1, grid.n1 - 1)
    v = s[:, 1] / grid.h2
    i = np.clip(np.floor(u), 0, grid.n1 - 2)
    j = np.clip(np.floor(v), 0, grid.n2 - 2)
    a, b = u - i, v - j
    orientation = (b > a).astype(np.int64)
    vals = boxspline.local_basis(torch.from_numpy(a), torch.from_numpy(b), torch.from_numpy(orientation))
    phi = vals.numpy().transpose(1, 0, 2) * _scales(grid)[:, None, None]
    return control_index(grid, i.astype(np.int64), j.astype(np.int64), orientation), phi


def sparse_basis(basis: ElementBasis, num_control: int, quantities: int = 6) -> scipy.sparse.csr_matrix:
    """The stacked (quantities N, C) matrix of an element basis, in its point order (float64).

    Row ``k N + i`` maps the periodic coefficients Y to quantity k (value, d1, d2, d11,
    d12, d22) at point i; 12 non-zeros a row (repeated columns on the smallest grids are
    summed).
    """
    idx, phi = basis.index, basis.phi[:, :quantities]  # (2, E, 12), (2, k, P, 12)
    e, p = idx.shape[1], phi.shape[2]
    index = np.broadcast_to(idx[:, None], (2, p, e, 12)).reshape(-1, 12)  # (N, 12)
    values = np.broadcast_to(phi[:, :, :, None], (2, quantities, p, e, 12)).transpose(1, 0, 2, 3, 4)
    values = values.reshape(quantities, -1, 12)  # (k, N, 12)
    n = index.shape[0]
    rows = np.broadcast_to(np.arange(quantities * n).reshape(quantities, n, 1), values.shape)
    cols = np.broadcast_to(index[None], values.shape)
    return scipy.sparse.csr_matrix((values.reshape(-1), (rows.reshape(-1), cols.reshape(-1))),
                                   shape=(quantities * n, num_control))


# ---------------------------------------------------------------------- torch basis
BACKENDS = ("element", "sparse")


@dataclasses.dataclass(frozen=True)
class PointBasis:
    """The basis at M arbitrary parameter points, as torch tensors on one device.

    Attributes:
        index: (M, 12) int64 flat control indices of each point's box splines.
        phi: (6, M, 12) basis quantities (value, d1, d2, d11, d12, d22) in s.
        params: (M, 2) the parameter points s (nm), in the dtype of ``phi``.
    """

    index: torch.Tensor
    phi: torch.Tensor
    params: torch.Tensor

    def __len__(self) -> int:
        return self.params.shape[0]


def point_basis_torch(grid: ControlGrid, s, dtype: torch.dtype = torch.float64,
                      device: torch.device | str | None = None) -> PointBasis:
    """:func:`point_basis` at s (M, 2) (tensor or array) as a :class:`PointBasis`.

    The tables are computed in float64 (on the host, with numpy) and then cast to
    ``dtype`` on ``device``; ``params`` is s itself in that dtype.  No range checks:
    s1 is wrapped, s2 outside [0, L2] is extrapolated from the end cells.
    """
    s_np = np.asarray(torch.as_tensor(s).detach().cpu(), dtype=np.float64)
    index, phi = point_basis(grid, s_np)
    return PointBasis(
        torch.as_tensor(index, device=device),
        torch.as_tensor(phi, dtype=dtype, device=device),
        torch.as_tensor(s_np, dtype=dtype, device=device),
    )


class _SparseProduct(torch.autograd.Function):
    """y -> B y with a transpose stored once, so backward builds nothing."""

    @staticmethod
    def forward(ctx, matrix, matrix_t, y):
        ctx.matrix_t = matrix_t
        return matrix @ y

    @staticmethod
    def backward(ctx, grad):
        return None, None, ctx.matrix_t @ grad.contiguous()


def _to_torch_csr(mat: scipy.sparse.spmatrix, dtype, device) -> torch.Tensor:
    mat = mat.tocsr()
    mat.sort_indices()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(
            torch.as_tensor(mat.indptr, dtype=torch.int64),
            torch.as_tensor(mat.indices, dtype=torch.int64),
            torch.as_tensor(mat.data),
            size=mat.shape,
            check_invariants=True,
        ).to(device=device, dtype=dtype)


class Basis(nn.Module):
    """The fixed basis of a membrane: ``rule`` on every triangle of ``grid``, as torch tensors.

    Everything here is derived from (grid, rule), so all buffers are non-persistent:
    they follow ``.to()`` (device, and dtype for the floating ones) but are in no state
    dict, and a state dict of control points loads whatever the rule.

    Buffers (point i = (o, p, e): orientation o, rule point p, cell e; N = 2 P E_c):
        offset: (n1 - 1, n2 + 2, 3) the affine part (j1 h1, 0, 0), X = Y + offset.
        index: (2, 12, E_c) int64 flat control indices of each triangle's box splines
            (the gather layout of :meth:`derivatives`).
        phi: (2, 6 P, 12) basis quantities, row k P + p = quantity k at rule point p.
        params: (N, 2) parameter points s of the quadrature points.
        param_weights: (N,) parameter-space quadrature weights (sum = L1 L2).
        matrix, matrix_t: (6 N, C) stacked sparse CSR basis and its transpose with
            ``backend="sparse"``; None with ``backend="element"``.

    Args:
        grid, rule: the control grid and quadrature rule.
        dtype, device: of the floating buffers (index is int64 on ``device``).
        backend: ``"element"`` (gather + batched dense product) or ``"sparse"``.
    """

    def __init__(self, grid: ControlGrid, rule: Quadrature, *, dtype: torch.dtype = torch.float64,
                 device: torch.device | str | None = None, backend: str = "element"):
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.grid, self.rule, self.backend = grid, rule, backend
        element = element_basis(grid, rule)
        p = element.phi.shape[2]
        to = dict(dtype=dtype, device=device)
        self.register_buffer("offset", torch.as_tensor(grid.offset(), **to), persistent=False)
        index = element.index.transpose(0, 2, 1).copy()  # (2, 12, E_c)
        self.register_buffer("index", torch.as_tensor(index, device=device), persistent=False)
        self.register_buffer("phi", torch.as_tensor(element.phi.reshape(2, 6 * p, 12), **to), persistent=False)
        self.register_buffer("params", torch.as_tensor(element.params, **to), persistent=False)
        self.register_buffer("param_weights", torch.as_tensor(element.param_weights, **to), persistent=False)
        matrix = sparse_basis(element, grid.num_control) if backend == "sparse" else None
        for name, mat in (("matrix", matrix), ("matrix_t", None if matrix is None else matrix.T)):
            self.register_buffer(name, None if mat is None else _to_torch_csr(mat, dtype, device), persistent=False)

    @property
    def num_points(self) -> int:
        """N, the number of quadrature points."""
        return self.params.shape[0]

    @property
    def points_per_triangle(self) -> int:
        """P, the rule's points on each triangle."""
        return self.phi.shape[1] // 6

    @property
    def num_cells(self) -> int:
        """E_c, the number of cells (each two triangles)."""
        return self.index.shape[2]

    def extra_repr(self) -> str:
        return f"rule={self.rule.name!r}, points={self.num_points}, backend={self.backend!r}"

    def periodic_part(self, control_points: torch.Tensor) -> torch.Tensor:
        """(C, 3) the periodic coefficients Y = X - offset of control points X (n1 - 1, n2 + 2, 3)."""
        return (control_points - self.offset).reshape(-1, 3)

    def derivatives(self, y: torch.Tensor, second_order: bool = True) -> torch.Tensor:
        """(6, N, 3) the periodic part D of r and its derivatives at the quadrature points.

        D_{k, (o, p, e)} = sum_{j < 12} phi[o, k P + p, j] Y[index[o, j, e]]  for quantity k
        (value, d1, d2, d11, d12, d22); with ``second_order=False`` only k < 3: (3, N, 3).

        Args:
            y: (C, 3) periodic coefficients (:meth:`periodic_part`).
        """
        n = self.num_points
        k = 6 if second_order else 3
        if self.matrix is not None:
            return _SparseProduct.apply(self.matrix, self.matrix_t, y).reshape(6, n, 3)[:k]
        e, p = self.num_cells, self.points_per_triangle
        # index_select, not y[index]: its backward (index_add_) costs half the scatter of advanced indexing
        g = y.index_select(0, self.index.reshape(-1)).reshape(2, 12, 3 * e)  # (2, 12, 3 E_c)
        out = torch.matmul(self.phi[:, : k * p], g)  # (2, k P, 3 E_c)
        return out.reshape(2, k, -1, e, 3).transpose(0, 1).reshape(k, n, 3)

    def at(self, s) -> PointBasis:
        """The basis at parameter points s (M, 2), in this module's dtype and device (see :func:`point_basis_torch`)."""
        return point_basis_torch(self.grid, s, dtype=self.phi.dtype, device=self.phi.device)

    @staticmethod
    def evaluate(y: torch.Tensor, points: PointBasis) -> torch.Tensor:
        """(6, M, 3) the periodic part of r and its derivatives at ``points``.

        D_{k, m} = sum_{j < 12} phi[k, m, j] Y[index[m, j]].

        Args:
            y: (C, 3) periodic coefficients; points: the basis at M points.
        """
        return point_product(points.phi, points.index, y)  # (6, M, 3); compiled where it applies (geometry.fused)
