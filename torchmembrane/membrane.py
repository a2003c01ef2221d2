"""The box-spline membrane as an ``nn.Module``.

The parameter is the (n1 - 1, n2 + 2, 3) array of free control points X (nm);
``forward()`` maps it through the fixed :class:`~torchmembrane.geometry.basis.Basis`
(``membrane.basis``) to a :class:`Geometry` at the quadrature points.  Nothing derived
from X is cached between calls, and the state dict holds X only: the basis is derived
from the grid and rule and rebuilt by the constructor.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np
import scipy.sparse
import torch
from torch import nn

from . import _checks
from . import distance as _distance
from .geometry.basis import BACKENDS, Basis, ControlGrid, PointBasis, element_basis, sparse_basis
from .geometry.fit import fit_control_points
from .geometry.quadrature import RULES, Quadrature, make_rule
from .geometry.surface import Geometry, geometry_from_derivatives

#: buffers that state dicts saved before the basis became non-persistent still carry;
#: they are derived from the grid and rule, so loading skips them
_LEGACY_BUFFERS = ("_offset", "_index", "_phi", "_params", "_param_weights", "_matrix", "_matrix_t")


@dataclasses.dataclass(frozen=True)
class LineSamples:
    """Samples of a parameter line s2 = c (or of the rear boundary).

    Attributes:
        geometry: Geometry at the M line points; its ``weights`` are length weights
            (|r_1| times the Gauss weight in s1), so ``weights.sum()`` is the length in nm.
        tangent: (M, 3) unit tangent r_1 / |r_1| of the line.
        conormal: (M, 3) unit vector in the tangent plane, normal to the line and
            pointing into the membrane (towards larger s2 at s2 = 0, smaller at s2 = L2;
            towards larger s2 for an interior line).
        basis: the basis at the M line points (kept by the membrane: the points are fixed in s).
    """

    geometry: Geometry
    tangent: torch.Tensor
    conormal: torch.Tensor
    basis: PointBasis | None = None

    @property
    def points(self) -> torch.Tensor:
        return self.geometry.points

    @property
    def weights(self) -> torch.Tensor:
        return self.geometry.weights


class Membrane(nn.Module):
    """A membrane periodic in x, represented by three-direction quartic box splines.

    Args:
        n1, n2: parameter grid points in s1 (periodic, h1 = x_max/(n1 - 1)) and s2.
        x_max: period in x (nm), equal to the parameter length L1.
        L2: parameter length in s2 (nm).
        q: sub-triangles per element edge; for ``rule="paper"`` the paper's refinement.
        rule: quadrature rule, one of ``"paper"`` (centroids of the q^2 sub-triangles),
            ``"radon7"`` (symmetric 7-point, degree 5, on each sub-triangle) or
            ``"gauss"`` (collapsed Gauss with ``order`` x ``order`` points on each).
        order: points per direction of the ``"gauss"`` rule.
        control_points: (n1 - 1, n2 + 2, 3) initial X; default the flat sheet (s1, s2, 0).
            NaN or infinite entries are refused here, in :meth:`like` and in
            ``load_state_dict``; ``forward()`` does not check them (that would cost a
            host synchronisation per evaluation), the solver reports non-finite energies.
        dtype, device: of the parameter and buffers: torch.float64 (the default) or
            torch.float32; half precision is refused, here and in ``.to()``.
        backend: ``"element"`` (gather 12 control points per triangle and a small dense
            product; the default) or ``"sparse"`` (the stacked sparse basis matrix).
    """

    def __init__(
        self,
        n1: int,
        n2: int,
        x_max: float,
        L2: float,
        *,
        q: int = 4,
        rule: str = "paper",
        order: int = 4,
        control_points: torch.Tensor | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        backend: str = "element",
    ):
        super().__init__()
        _checks.float_dtype("dtype", dtype)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if rule not in RULES:
            raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
        self.grid = ControlGrid(n1, n2, x_max, L2)
        self.rule: Quadrature = make_rule(rule, q, order)
        self.backend = backend
        self._options = dict(q=q, rule=rule, order=order, backend=backend)
        if control_points is None:
            control_points = torch.as_tensor(self.grid.flat_control_points(), dtype=dtype, device=device)
        else:
            _checks.finite_tensor("control_points", control_points, self.grid.shape + (3,))
            if device is not None and control_points.device != torch.device(device):
                raise ValueError(
                    f"control_points is on {control_points.device} but device={device!r}; pass one or move it"
                )
            control_points = control_points.detach().to(dtype=dtype).clone()
        self.control_points = nn.Parameter(control_points)
        #: the fixed basis (non-persistent buffers: follows .to(), in no state dict)
        self.basis = Basis(self.grid, self.rule, dtype=dtype, device=self.control_points.device, backend=backend)
        self._line_cache: dict = {}

    # ------------------------------------------------------------------ basics
    @property
    def num_points(self) -> int:
        """N, the number of quadrature points."""
        return self.basis.num_points

    def extra_repr(self) -> str:
        g = self.grid
        return (
            f"n1={g.n1}, n2={g.n2}, x_max={g.x_max}, L2={g.L2}, rule={self.rule.name!r}, q={self.rule.q}, "
            f"points={self.num_points}, backend={self.backend!r}"
        )

    def like(self, control_points: torch.Tensor) -> "Membrane":
        """A new membrane on the same grid, rule and backend with other control points."""
        g = self.grid
        return type(self)(g.n1, g.n2, g.x_max, g.L2, control_points=control_points,
                          dtype=control_points.dtype, device=control_points.device, **self._options)

    def periodic_part(self) -> torch.Tensor:
        """(C, 3) the periodic coefficients Y = X - (j1 h1, 0, 0), flattened."""
        return self.basis.periodic_part(self.control_points)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in _LEGACY_BUFFERS:  # derived from grid and rule: rebuilt, never loaded
            state_dict.pop(prefix + name, None)
        control = state_dict.get(prefix + "control_points")
        if isinstance(control, torch.Tensor) and control.is_floating_point() and not torch.isfinite(control).all():
            raise ValueError(f"the state dict's {prefix}control_points contains NaN or infinite values")
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _apply(self, fn, recurse=True):
        # .to(dtype), .half(), .bfloat16() and the like: refuse a dtype the geometry cannot use
        # before anything is converted (one probe of an empty tensor per call, not per evaluation)
        probe = fn(torch.empty(0, dtype=self.control_points.dtype, device=self.control_points.device))
        if isinstance(probe, torch.Tensor) and probe.is_floating_point():
            _checks.float_dtype("dtype", probe.dtype)
        return super()._apply(fn, recurse)

    def sparse_matrix(self) -> scipy.sparse.csr_matrix:
        """The stacked (6 N, C) basis matrix (value, d1, d2, d11, d12, d22 blocks), float64.

        Row ``k N + i`` maps Y to quantity k at quadrature point i, in the point order of
        ``forward()``.  Built from the same tables as the element path; 12 non-zeros a row
        (fewer after merging repeated columns on the smallest grids).
        """
        return sparse_basis(element_basis(self.grid, self.rule), self.grid.num_control)

    # ------------------------------------------------------------------ forward
    def derivatives(self, second_order: bool = True) -> torch.Tensor:
        """(6, N, 3) periodic part D of r and its derivatives at the quadrature points.

        With ``second_order=False`` only (3, N, 3): r, r_1, r_2 (half the products).
        r itself is (s1, 0, 0) + D[0] and r_1 = e_x + D[1] (see :meth:`geometry_from_periodic`).
        """
        return self.basis.derivatives(self.periodic_part(), second_order)

    @staticmethod
    def _with_affine(derivs: torch.Tensor, s1: torch.Tensor) -> torch.Tensor:
        """(k, M, 3) r and its derivatives from the periodic part D (k, M, 3): (s1, 0, 0) added to r, e_x to r_1."""
        offset = torch.zeros(derivs.shape, dtype=derivs.dtype, device=derivs.device)
        offset[0, :, 0] = s1
        offset[1, :, 0] = 1.0
        return derivs + offset

    def forward(self, second_order: bool = True) -> Geometry:
        """Geometry at the quadrature points (N of them, ordered orientation, point, cell).

        ``second_order=False`` skips the second derivatives and everything built on them
        (second form, curvatures: None) for terms that need positions and normals only.
        """
        return self.geometry_from_periodic(self.derivatives(second_order))

    def geometry_from_periodic(self, derivs: torch.Tensor) -> Geometry:
        """Geometry at the quadrature points from the periodic part D (6, N, 3) of r and its derivatives.

        ``forward()`` is ``geometry_from_periodic(D)`` with D from the basis products; the
        solver's preconditioner differentiates the local energy terms with respect to D.
        """
        return geometry_from_derivatives(self._with_affine(derivs, self.basis.params[:, 0]), self.basis.params,
                                         self.basis.param_weights)

    def evaluate(self, s: torch.Tensor | np.ndarray, param_weights: torch.Tensor | None = None) -> Geometry:
        """Geometry at arbitrary parameter points s (M, 2); s1 may lie outside [0, L1).

        ``param_weights`` (M,) default to ones, so ``weights`` is then the area element.
        The same as ``evaluate_points(point_basis(s), param_weights)``.
        """
        return self.evaluate_points(self.point_basis(s), param_weights)

    def point_basis(self, s: torch.Tensor | np.ndarray) -> PointBasis:
        """The basis at parameter points s (M, 2) in the membrane's dtype and device.

        s1 may lie outside [0, L1) (it is wrapped); s2 must lie in [0, L2].  Build it
        once for points that stay fixed while X changes, then :meth:`evaluate_points`.
        """
        s_np = np.asarray(torch.as_tensor(s).detach().cpu(), dtype=np.float64)
        if s_np.ndim != 2 or s_np.shape[1] != 2:
            raise ValueError(f"s must have shape (M, 2), got {s_np.shape}")
        if not np.isfinite(s_np).all():
            raise ValueError("s contains NaN or infinite values")
        if (s_np[:, 1] < -1e-9 * self.grid.L2).any() or (s_np[:, 1] > self.grid.L2 * (1 + 1e-9)).any():
            raise ValueError(f"s[:, 1] must lie in [0, L2] = [0, {self.grid.L2}]")
        return self.basis.at(s_np)

    def evaluate_points(self, points: PointBasis, param_weights: torch.Tensor | None = None) -> Geometry:
        """Differentiable Geometry at the M points of ``points`` (from :meth:`point_basis`).

        ``param_weights`` (M,) default to ones, so ``weights`` is then the area element.
        """
        return self.geometry_at(self.basis.evaluate(self.periodic_part(), points), points, param_weights)

    def geometry_at(self, derivs: torch.Tensor, points: PointBasis,
                    param_weights: torch.Tensor | None = None) -> Geometry:
        """Geometry at the M points of ``points`` from the periodic part D (6, M, 3) of r there.

        ``evaluate_points(points)`` is ``geometry_at(D, points)`` with D from the basis; the
        Newton solver differentiates the contact terms with respect to D.
        """
        s = points.params
        if param_weights is None:
            param_weights = torch.ones_like(s[:, 0])
        return geometry_from_derivatives(self._with_affine(derivs, s[:, 0]), s, param_weights)

    # ------------------------------------------------------------------ lines
    def line(self, c: float, points_per_cell: int = 4) -> LineSamples:
        """Samples of the parameter line s2 = c, Gauss-Legendre in s1 on every cell."""
        c = _checks.finite_real("c", c)
        if not 0 <= c <= self.grid.L2:
            raise ValueError(f"c must lie in [0, L2] = [0, {self.grid.L2}], got {c}")
        sign = -1.0 if c == self.grid.L2 else 1.0
        return self._lines((c,), (sign,), points_per_cell)

    def boundary(self, points_per_cell: int = 4) -> LineSamples:
        """Samples of the rear boundary Gamma_r: s2 = 0 followed by s2 = L2."""
        return self._lines((0.0, self.grid.L2), (1.0, -1.0), points_per_cell)

    def _lines(self, values, signs, points_per_cell) -> LineSamples:
        if not isinstance(points_per_cell, int) or points_per_cell < 1:
            raise ValueError(f"points_per_cell must be an integer >= 1, got {points_per_cell!r}")
        key = (values, signs, points_per_cell, self.basis.phi.device, self.basis.phi.dtype)
        if key not in self._line_cache:
            t, w = np.polynomial.legendre.leggauss(points_per_cell)
            h1 = self.grid.h1
            s1 = ((np.arange(self.grid.n1 - 1)[:, None] + (t[None, :] + 1) / 2) * h1).reshape(-1)
            w1 = np.tile(w * h1 / 2, self.grid.n1 - 1)
            s = np.concatenate([np.stack([s1, np.full_like(s1, v)], -1) for v in values])
            sgn = np.concatenate([np.full_like(s1, g) for g in signs])
            to = dict(dtype=self.basis.phi.dtype, device=self.basis.phi.device)
            self._line_cache[key] = (
                self.basis.at(s),
                torch.as_tensor(np.tile(w1, len(values)), **to),
                torch.as_tensor(sgn, **to),
            )
        points, w1, sgn = self._line_cache[key]
        geo = self.evaluate_points(points)
        speed = torch.linalg.vector_norm(geo.r1, dim=-1)
        tangent = geo.r1 / speed[:, None]
        along = geo.r2 - (geo.r2 * tangent).sum(-1, keepdim=True) * tangent
        conormal = sgn[:, None] * along / torch.linalg.vector_norm(along, dim=-1, keepdim=True)
        geo = dataclasses.replace(geo, weights=w1 * speed)
        return LineSamples(geometry=geo, tangent=tangent, conormal=conormal, basis=points)

    # ------------------------------------------------------------------ summaries
    def area(self) -> torch.Tensor:
        """Surface area (nm^2) by the membrane's quadrature rule."""
        return self().area

    def signed_distance(
        self,
        points: torch.Tensor,
        method: str = "grid",
        geometry: Geometry | None = None,
        search_q: int | None = None,
    ) -> torch.Tensor:
        """Signed distances (M,) of points (M, 3) to the membrane in nm, > 0 inside the cell.

        ``method="grid"`` is the paper's distance to the tangent plane at the nearest
        fine grid point; ``method="exact"`` projects onto the spline surface.  Both are
        differentiable with respect to the control points (the search is not).
        ``geometry`` may pass ``self()`` already computed (used with the paper rule);
        ``search_q`` picks the paper refinement searched (default the membrane's q).
        See :mod:`torchmembrane.distance`.
        """
        return _distance.signed_distance(self, points, method=method, geometry=geometry, search_q=search_q)

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(
        cls,
        fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        n1: int,
        n2: int,
        x_max: float,
        L2: float,
        *,
        fit_order: int = 4,
        periodic_tol: float = 1e-8,
        **kwargs,
    ) -> "Membrane":
        """Least-squares fit of the control points to a parametrized surface.

        Minimises  int_S |r(s) - fn(s)|^2 ds  (a Gauss rule with ``fit_order`` x
        ``fit_order`` points on every triangle), i.e. the L2 projection onto the spline
        space, solved with a sparse Cholesky-free direct solve of the normal equations.

        Args:
            fn: ``fn(s1, s2) -> (..., 3)`` positions in nm for float64 tensors s1, s2;
                must satisfy fn(L1, s2) = fn(0, s2) + (x_max, 0, 0).
            n1, n2, x_max, L2: as for :class:`Membrane`.
            fit_order: Gauss points per direction used for the projection.
            periodic_tol: relative tolerance of the periodicity check.
            **kwargs: forwarded to :class:`Membrane` (q, rule, order, dtype, device, backend).
        """
        control = torch.as_tensor(fit_control_points(fn, ControlGrid(n1, n2, x_max, L2), fit_order, periodic_tol))
        device = kwargs.pop("device", None)
        if device is not None:
            control = control.to(device)
        return cls(n1, n2, x_max, L2, control_points=control, device=device, **kwargs)

    # ------------------------------------------------------------------ export
    def vertex_params(self, q: int | None = None) -> np.ndarray:
        """(V1, V2, 2) parameter grid of the refined triangulation's vertices (q per cell edge)."""
        q = self.rule.q if q is None else q
        if not isinstance(q, int) or q < 1:
            raise ValueError(f"q must be an integer >= 1, got {q!r}")
        s1 = np.linspace(0.0, self.grid.L1, (self.grid.n1 - 1) * q + 1)
        s2 = np.linspace(0.0, self.grid.L2, (self.grid.n2 - 1) * q + 1)
        return np.stack(np.meshgrid(s1, s2, indexing="ij"), -1)

    def to_trimesh(self, q: int | None = None):
        """The surface on the refined triangulation as a ``trimesh.Trimesh``.

        Vertices are the paper's refinement vertices V of every element (shared between
        neighbours); faces follow the three-direction mesh, oriented so that face normals
        point out of the cell.  The periodic seam is left open: the column s1 = L1 is a
        copy of s1 = 0 shifted by x_max, so tiling the mesh in x closes it.
        Vertex attributes: ``mean_curvature``, ``gaussian_curvature``, ``k1``, ``k2``,
        ``area_element``, ``s1``, ``s2``.
        """
        import trimesh

        grid = self.vertex_params(q)
        v1, v2 = grid.shape[:2]
        with torch.no_grad():
            geo = self.evaluate(grid.reshape(-1, 2))
        ids = np.arange(v1 * v2).reshape(v1, v2)
        a, b, c, d = ids[:-1, :-1], ids[1:, :-1], ids[1:, 1:], ids[:-1, 1:]
        faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        attrs = {
            "mean_curvature": geo.mean_curvature,
            "gaussian_curvature": geo.gaussian_curvature,
            "k1": geo.k1,
            "k2": geo.k2,
            "area_element": geo.area_element,
            "s1": geo.params[:, 0],
            "s2": geo.params[:, 1],
        }
        attrs = {k: v.detach().cpu().double().numpy() for k, v in attrs.items()}
        return trimesh.Trimesh(
            vertices=geo.points.detach().cpu().double().numpy(), faces=faces, vertex_attributes=attrs, process=False
        )

