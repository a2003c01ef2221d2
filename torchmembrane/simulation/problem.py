"""The energy of one quasistatic step as a function of the control points.

A :class:`QuasistaticProblem` owns the frozen state of a step, which the paper's
fixed-point formulation needs and the solver updates between minimizations:

* the frozen shape M* (geometry and rear boundary) read by Pull and Volume;
* the contact point of every obstacle: its closest point on the spline surface,
  found by searching the fine grid and projecting (``distance.project``), held fixed
  in parameter space within one minimization and re-projected between them.  Within
  a minimization the distance d = (r(s*) - F) . n(s*) is then a smooth function of
  the control points (the paper's nearest-grid-point distance switches between
  grid points and makes the optimizer chatter); at the fixed point s* is the exact
  closest point and d the signed Euclidean distance (``method="exact"``);
* the reference shape of the tangential friction (the last accepted shape).

Only what the terms ask for (their ``requires``) is computed: no boundary lines, no
distance search and no frozen shape unless a term reads them.  The problem names no
concrete term: it sums the terms of its effects, asks each effect for its share of the
preconditioner and its obstacle forces, and lets each reset its state at the start of a
solve (torchmembrane.effects).
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np
import scipy.sparse
import torch
from torch import nn

from .. import distance as _distance
from ..effects import Effect
from ..energies import EnergyInputs, EnergySum
from ..geometry.basis import PointBasis
from ..geometry.surface import Geometry, geometry_from_derivatives
from ..membrane import Membrane
from ..obstacles import Obstacles
from ..optim.closure import DeferredClosure
from ..optim.closed_form import (invariant_blocks, invariant_derivatives, invariants, scalar_derivatives,
                                  surface_hessian)
from ..optim.distance_blocks import distance_blocks
from ..optim.hessian import (assemble, block_hessians, element_index, element_points, mode_coupling, point_hessian,
                             reduce_matrix)
from ..optim.preconditioner import HessianApproximation, local_hessian


def parameter_moves(a: torch.Tensor, b: torch.Tensor, x_max: float) -> torch.Tensor:
    """(M,) |a - b| of (M, 2) parameter points, the s1 difference taken across the periodic seam."""
    ds = a - b
    ds[:, 0] = torch.remainder(ds[:, 0] + x_max / 2, x_max) - x_max / 2
    return torch.linalg.vector_norm(ds, dim=-1)


@dataclasses.dataclass(frozen=True)
class ContactPoints:
    """Frozen contact points of the obstacles.

    Attributes:
        basis: the basis at the parameter points s* of the closest surface points (``params``
            (M, 2), ``index`` (M, 12), ``phi`` (6, M, 12)), cached for the evaluations.
        images: (M, 3) obstacle images F - k x_max e_x nearest to them.
    """

    basis: PointBasis
    images: torch.Tensor

    @property
    def params(self) -> torch.Tensor:
        return self.basis.params

    @property
    def index(self) -> torch.Tensor:
        return self.basis.index

    @property
    def phi(self) -> torch.Tensor:
        return self.basis.phi


class QuasistaticProblem(nn.Module):
    """Energy terms plus the frozen state of a step.

    Args:
        membrane: the Membrane (for obstacles: ``rule="paper"``, whose quadrature points are the fine grid).
        effects: the effects of the scene (torchmembrane.effects.build_effects), in order; their
            terms are summed in that order.
        obstacles: the obstacle buffers, required when a term reads distances.
        points_per_cell: boundary samples per cell edge for terms that read the rear boundary.
    """

    def __init__(self, membrane: Membrane, effects: list[Effect], obstacles: Obstacles | None = None,
                 points_per_cell: int = 4):
        super().__init__()
        self.membrane = membrane
        self.effects = list(effects)
        terms = {}
        for effect in self.effects:
            for name, term in effect.terms.items():
                if name in terms:
                    raise ValueError(f"two effects add a term named {name!r}")
                terms[name] = term
        if not terms:
            raise ValueError("the problem has no energy term")
        self.energy = EnergySum(**terms)
        self.obstacles = obstacles
        self.requires = self.energy.requires
        if "distances" in self.requires and obstacles is None:
            raise ValueError("a term reads obstacle distances but no obstacles were given")
        self.points_per_cell = points_per_cell
        self.contact: ContactPoints | None = None
        self._loaded: torch.Tensor | None = None  # (M,) the contacts that carried a force at the last freeze
        self.frozen_geometry: Geometry | None = None
        self.frozen_boundary = None
        self.counts = collections.Counter()  # evaluations of each term and of each input
        #: second derivatives (and curvatures) only when a term needs them
        self.second_order = any(getattr(t, "needs_second_derivatives", False) for t in self.energy.terms.values())
        self._local = [t for e in self.effects for t in e.local_terms()]
        self._contact = [t for e in self.effects if e.contact_local for t in e.terms.values()]

    @classmethod
    def of(cls, membrane: Membrane, effects: dict, obstacles: Obstacles | None = None,
           points_per_cell: int = 4) -> "QuasistaticProblem":
        """The problem of ``effects`` (name -> config dict, as in a scene's [effects]) on ``membrane``.

        The membrane's current shape is the initial one (area target, references).
        ``QuasistaticProblem.of(mem, {"bending": {"mu_bend": 82.0}, "area": {"mu_area": 1e-3}})``.
        """
        from ..effects import BuildContext, build_effects

        context = BuildContext.initial(membrane, obstacles, points_per_cell)
        x = membrane.control_points
        return cls(membrane, build_effects(effects, context, dtype=x.dtype, device=x.device), obstacles,
                   points_per_cell)

    # ------------------------------------------------------------ frozen state
    @property
    def needs_frozen_shape(self) -> bool:
        return bool({"frozen_geometry", "frozen_boundary"} & self.requires)

    def contacts(self) -> ContactPoints | None:
        """Closest surface points of the obstacles on the current shape (no gradients)."""
        if "distances" not in self.requires:
            return None
        mem = self.membrane
        pts = self.obstacles.points
        with torch.no_grad():
            if pts.shape[0] == 0:
                s = torch.zeros(0, 2, dtype=pts.dtype, device=pts.device)
                images = pts
            else:
                geo = mem(second_order=False)
                near = _distance.nearest_grid_point(geo.points, geo.params, pts, mem.grid.num_cells, float(mem.grid.x_max))
                shift = torch.zeros_like(pts)
                shift[:, 0] = near.image.to(pts.dtype) * float(mem.grid.x_max)
                images = pts - shift
                s = _distance.project(mem, images, near.params)
        self.counts["search"] += 1
        return ContactPoints(mem.basis.at(s), images)  # s2 of a projection lies in [0, L2]

    def freeze(self) -> float:
        """Freeze M* and the contact points at the current shape.

        Returns the largest move (nm, in parameter space) since the last freeze of a contact
        point that carries a force at either freeze (:meth:`contact_loads`; 0 without
        obstacles, inf at the first freeze).  Every effect may first
        update what it keeps per freeze (Effect.before_freeze: the coupled growth moves the obstacles).
        """
        with torch.no_grad():
            for effect in self.effects:
                effect.before_freeze(self)
            if "frozen_geometry" in self.requires:
                self.frozen_geometry = self.membrane(second_order=False)
            if "frozen_boundary" in self.requires:
                self.frozen_boundary = self.membrane.boundary(self.points_per_cell)
        new = self.contacts()
        if new is None:
            return 0.0
        old, self.contact = self.contact, new
        old_loaded, self._loaded = self._loaded, self.contact_loads()
        if old is None or old.params.shape != new.params.shape:
            return float("inf")
        if new.params.shape[0] == 0:
            return 0.0
        moves = parameter_moves(new.params, old.params, float(self.membrane.grid.x_max))
        if old_loaded is not None and old_loaded.shape == self._loaded.shape:
            moves = torch.where(old_loaded | self._loaded, moves, torch.zeros_like(moves))
        return float(moves.max())

    @property
    def loaded(self) -> torch.Tensor | None:
        """(M,) bool: the contacts that carried a force at the last freeze (:meth:`contact_loads`), or None."""
        return self._loaded

    def contact_loads(self) -> torch.Tensor:
        """(M,) bool: the frozen contacts that carry a force, dE/dd_i != 0 (all of them when unsure).

        The energy depends on a contact point only through its distance d_i, so a contact that
        carries no force at the last freeze nor at this one (an end far inside the cell, a tether
        not stretched) cannot move the equilibrium: :meth:`freeze` leaves its move out of the
        fixed point's test.  Decided by autograd on the contact-local terms (push, tether,
        coupled growth); where another term reads the distances, every contact counts.
        """
        m = self.contact.params.shape[0]
        others = [t for t in self.energy.terms.values()
                  if "distances" in getattr(t, "requires", ()) and t not in self._contact]
        if others or not self._contact or m == 0:
            return torch.ones(m, dtype=torch.bool, device=self.contact.params.device)
        with torch.no_grad():
            geo = self.membrane.evaluate_points(self.contact.basis)
            d = _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images)
        with torch.enable_grad():
            d = d.detach().requires_grad_(True)
            total = self._contact_terms(geo, d)
            (grad,) = torch.autograd.grad(total, d, allow_unused=True) if total.requires_grad else (None,)
        return torch.zeros(m, dtype=torch.bool, device=d.device) if grad is None else grad != 0

    def start_solve(self) -> None:
        """Let every effect reset what it keeps per solve (a friction's reference shape)."""
        for effect in self.effects:
            effect.start_solve(self)

    # ------------------------------------------------------------ evaluation
    def contact_geometry(self) -> Geometry:
        """Differentiable Geometry (M points) of the membrane at the frozen contact points."""
        if self.contact is None:
            self.freeze()
        return self.membrane.evaluate_points(self.contact.basis)

    def distances(self, geometry: Geometry | None = None) -> torch.Tensor:
        """Signed distances (M,) at the frozen contact points: (r(s*) - F) . n(s*), > 0 inside."""
        geo = self.contact_geometry()
        return _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images)

    def inputs(self, geometry: Geometry, distances: torch.Tensor | None = None,
               frozen: tuple | None = None) -> EnergyInputs:
        """EnergyInputs with exactly the fields the terms require.

        ``distances`` (M,) and ``frozen`` (frozen geometry, frozen boundary) replace the frozen state's
        (the implicit gradient passes them as differentiable functions of the shape, torchmembrane.implicit);
        with ``frozen`` given, the inputs keep its gradient (``EnergyInputs.frozen_grad``).
        """
        req = self.requires
        fields = {}
        if "boundary" in req:
            fields["boundary"] = self.membrane.boundary(self.points_per_cell)
            self.counts["boundary"] += 1
        if "distances" in req:
            fields["distances"] = self.distances(geometry) if distances is None else distances
            fields["tethered"] = self.obstacles.tethered
            fields["obstacles"] = self.obstacles
        if frozen is not None:
            fields["frozen_grad"] = True
        if "frozen_geometry" in req:
            if frozen is None and self.frozen_geometry is None:
                self.freeze()
            fields["frozen_geometry"] = self.frozen_geometry if frozen is None else frozen[0]
        if "frozen_boundary" in req:
            if frozen is None and self.frozen_boundary is None:
                self.freeze()
            fields["frozen_boundary"] = self.frozen_boundary if frozen is None else frozen[1]
        lines = sorted(key for key in req if key.startswith("line@"))  # "line@c": the samples of s2 = c
        if lines:
            fields["extra"] = {key: self.membrane.line(float(key[5:]), self.points_per_cell) for key in lines}
            self.counts["lines"] += len(lines)
        return EnergyInputs(geometry=geometry, **fields)

    def forward(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total energy (pN nm) and its named parts at the current control points."""
        geo = self.membrane(second_order=self.second_order)
        self.counts["geometry"] += 1
        for name in self.energy.terms:
            self.counts[name] += 1
        return self.energy(self.inputs(geo))

    def objective(self, coordinates) -> DeferredClosure:
        """The solve's closure over the unknowns of ``coordinates`` (simulation.coordinates), its backward
        pass deferrable (optim.closure): calling it is ``coordinates.closure(self.closure)``."""
        def forward():
            coordinates.apply()
            self.membrane.zero_grad(set_to_none=True)
            return self()

        def backward(total):
            total.backward()
            coordinates.pull_gradient()

        return DeferredClosure(forward, backward)

    def closure(self):
        """For the optimizer: zero the gradient, evaluate, backpropagate; returns (total, parts)."""
        self.membrane.zero_grad(set_to_none=True)
        total, parts = self()
        total.backward()
        return total.detach(), {k: v.detach() for k, v in parts.items()}

    # ------------------------------------------------------------ preconditioner
    def local_energy(self, derivs: torch.Tensor) -> torch.Tensor:
        """Sum of the local effects' terms as a function of the periodic derivatives D (6, N, 3)."""
        geo = self.membrane.geometry_from_periodic(derivs)
        if not self._local:
            return 0.0 * derivs.sum()
        inputs = EnergyInputs(geometry=geo, frozen_geometry=self.frozen_geometry)
        return torch.stack([t(inputs) for t in self._local]).sum()

    def contact_energy(self, derivs: torch.Tensor) -> torch.Tensor:
        """Sum of the contact-local effects' terms as a function of D (6, M, 3) at the frozen contact points."""
        geo = self.membrane.geometry_at(derivs, self.contact.basis)
        return self._contact_terms(geo, _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images))

    def contact_blocks(self, derivs: torch.Tensor) -> torch.Tensor:
        """(M, 18, 18) Hessians in D (6, M, 3) of the contact-local terms at the frozen contact points.

        Each obstacle's term is a function phi_i of its own distance d_i (Effect.contact_local), so the
        blocks are phi_i'' grad d grad d^T + phi_i' grad^2 d in closed form (optim.distance_blocks), phi_i'
        and phi_i'' by autograd in the M distances alone: the same as :meth:`contact_energy`'s autograd
        blocks (optim.hessian.block_hessians) to round-off, without 18 Hessian-vector products through the
        geometry.
        """
        with torch.no_grad():
            geo = self.membrane.geometry_at(derivs[:3], self.contact.basis)  # r, r_1, r_2: the terms read d alone
            d = _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images)
        first, second = scalar_derivatives(lambda x: self._contact_terms(geo, x), d)
        return distance_blocks(geo.points, geo.r1, geo.r2, geo.normals, self.contact.images, first, second)

    def _contact_terms(self, geometry: Geometry, distances: torch.Tensor) -> torch.Tensor:
        """The contact-local terms' sum at the frozen contacts, with these distances (M,)."""
        inputs = EnergyInputs(geometry=geometry, distances=distances, tethered=self.obstacles.tethered,
                              obstacles=self.obstacles)
        return torch.stack([t(inputs) for t in self._contact]).sum()

    def exact_hessian(self, directions: torch.Tensor, reduction=None, modes: torch.Tensor | None = None
                      ) -> HessianApproximation:
        """The Hessian of the energy in the unknowns, with the frozen state held (optim.hessian).

        Exact for the local effects' terms and the contact-local ones (their block Hessians
        at the quadrature and the contact points) and for every share an effect gives in
        :meth:`Effect.exact_hessian` (the global area's rank one and its curvature density,
        the rear and edge penalties); the frozen forces (pull, pressure) are linear in X.

        Args:
            directions: (C, m, 3) the unknowns' directions (coordinates.directions()).
            reduction: V (3C, C m), the same map as a sparse matrix, for the shares given in X.
            modes: (K, C, 3) fields of rigid modes at the control points (coordinates.fields()):
                their border V^T H M and corner M^T H M go to ``.modes`` (optim.hessian.mode_coupling
                for the point blocks, products for the shares in X), in place of one Hessian-vector
                product of the whole energy per mode.  The terms the Hessian leaves out (the edge
                symmetry, intrinsic) are invariant under rigid motions and add nothing.
        """
        self.counts["hessian"] += 1
        mem, basis = self.membrane, self.membrane.basis
        n = directions.shape[0] * directions.shape[1]
        if modes is not None:
            modes = modes.detach().reshape(modes.shape[0], -1, 3)  # (K, C, 3)
        matrices, low_rank, densities = [], [], []  # matrices in X (3C, 3C)
        reduced = []  # matrices in the unknowns (n, n)
        couplings = []  # (border (n, K), corner (K, K)) of the point blocks, with modes
        for effect in self.effects:
            share = effect.exact_hessian(self)
            if share is not None:
                matrices += share.matrices
                low_rank += share.low_rank
                densities += share.densities
        if self._local or densities:
            with torch.no_grad():
                derivs = mem.derivatives()
                full = mem._with_affine(derivs, basis.params[:, 0])  # D with r = (s1, 0, 0) + ...
            # closed-form blocks (optim.closed_form) for a term with a ``bending_modulus`` and for a
            # density g(J) w of the area element alone (``area_element_derivatives``: g', g''), in one
            # pass; autograd blocks for the rest.  Computed in element order (optim.hessian.element_points).
            bending = [t for t in self._local if hasattr(t, "bending_modulus")]
            of_jac = [t for t in self._local + densities if hasattr(t, "area_element_derivatives")]
            of_q = [t for t in self._local if hasattr(t, "invariant_density") and t not in bending + of_jac]
            traced = [t for t in self._local if t not in bending and t not in of_jac and t not in of_q]
            traced_densities = [f for f in densities if f not in of_jac]
            order, phi, index = element_points(basis)
            group = basis.points_per_triangle
            slope = curvature = None
            if of_jac:
                jac = torch.linalg.vector_norm(torch.linalg.cross(full[1], full[2], dim=-1), dim=-1)
                slope, curvature = (sum(parts)[order]
                                    for parts in zip(*(t.area_element_derivatives(jac) for t in of_jac)))
            pieces = []  # (rows (K,) in element order or None for all, blocks (K, 18, 18)) reduced point by point
            if bending or of_jac:
                surface = surface_hessian(full[:, order], basis.param_weights[order],
                                          sum(t.bending_modulus for t in bending), slope, curvature)
                if modes is None:  # to the unknowns element by element, without the (N, 18, 18) blocks
                    mats = surface.element_matrices(phi, index, directions, group)
                    reduced.append(assemble(element_index(index, group), mats, directions.shape[1], n, keep=True))
                else:
                    pieces.append((None, surface.result()))
            if of_q:  # closed-form blocks at the terms' supports only
                pieces.append(self._invariant_blocks(of_q, full, order))
            if traced or traced_densities:
                pieces.append(self._traced_blocks(traced, traced_densities, derivs, order))
            if modes is not None and pieces:  # one (N, 18, 18) array, as the rigid modes' coupling reads it
                blocks = full.new_zeros(full.shape[1], 18, 18)
                for rows, part in pieces:
                    blocks = blocks + part if rows is None else blocks.index_add_(0, rows, part)
                pieces = [(None, blocks)]
            for rows, blocks in pieces:
                if not blocks.shape[0]:
                    continue
                at = (phi, index) if rows is None else (phi[:, rows], index[rows])
                reduced.append(point_hessian(blocks, *at, directions, group=group if rows is None else 1))
                if modes is not None:
                    couplings.append(mode_coupling(blocks, *at, directions, modes))
        if self._contact and self.contact is not None and self.contact.params.shape[0]:
            cb = self.contact.basis
            with torch.no_grad():
                derivs = basis.evaluate(mem.periodic_part(), cb)
            blocks = self.contact_blocks(derivs)
            reduced.append(point_hessian(blocks, cb.phi, cb.index, directions))
            if modes is not None:
                couplings.append(mode_coupling(blocks, cb.phi, cb.index, directions, modes))
        mat = scipy.sparse.csc_matrix((n, n))
        for m in reduced + [reduce_matrix(m, reduction) for m in matrices]:
            mat = mat + m
        u = None
        if low_rank:
            u = np.stack([v.detach().cpu().double().numpy() for v in low_rank], axis=1)
        coupling = None
        if modes is not None:
            coupling = self._shares_coupling(matrices, u, reduction, modes, n)
            for border, corner in couplings:
                coupling = (coupling[0] + border, coupling[1] + corner)
        if u is not None and reduction is not None:
            u = np.asarray(scipy.sparse.csc_matrix(reduction).T @ u)
        return HessianApproximation(mat.tocsc(), u, definite=False, modes=coupling)

    @staticmethod
    def _shares_coupling(matrices: list, u: np.ndarray | None, reduction, modes: torch.Tensor,
                         n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The border (n, K) and corner (K, K) of the shares in X: matrices S (3C, 3C) and U U^T (U (3C, r))."""
        fields = modes.reshape(modes.shape[0], -1).T.detach().cpu().double().numpy()  # M (3C, K)
        products = sum((m @ fields for m in matrices), np.zeros_like(fields))  # S M
        if u is not None:
            products = products + u @ (u.T @ fields)
        border = products if reduction is None else np.asarray(scipy.sparse.csc_matrix(reduction).T @ products)
        like = dict(dtype=modes.dtype, device=modes.device)
        return (torch.as_tensor(border, **like).reshape(n, -1), torch.as_tensor(fields.T @ products, **like))

    def _invariant_blocks(self, terms: list, full: torch.Tensor, order: torch.Tensor
                          ) -> tuple[torch.Tensor | None, torch.Tensor]:
        """Closed-form blocks of the terms with an ``invariant_density``: rows (K,) in element order (None: every
        point), blocks (K, 18, 18).

        Each such term is sum_i w_i h(q_i) over its support (all points without ``support``), h a
        function of the invariants q = (E, F, G, T_11, T_12, T_22) (optim.closed_form.invariants):
        the blocks are w [sum_ab h_ab gq_a gq_b^T + sum_a h_a Hq_a] (optim.closed_form.invariant_blocks),
        with h's derivatives by autograd on the six numbers, at the union of the supports only; the
        blocks elsewhere are zero.  ``full`` (6, N, 3) is D with the affine part in point order, ``order``
        (N,) the element order.
        """
        basis = self.membrane.basis
        params, weights = basis.params[order], basis.param_weights[order]
        everywhere = not all(hasattr(t, "support") for t in terms)
        inside = torch.ones_like(params[:, 0], dtype=torch.bool)
        if not everywhere:
            inside = torch.zeros_like(inside)
            for t in terms:
                inside = inside | t.support(params)
        rows = torch.nonzero(inside).reshape(-1)
        if not rows.numel():
            return rows, full.new_zeros(0, 18, 18)
        s = params[rows]
        masks = [t.support(s).to(full.dtype) if hasattr(t, "support") else None for t in terms]

        def density(q):  # (K,) the terms' integrand per unit parameter area at the rows
            return sum(t.invariant_density(q) if m is None else m * t.invariant_density(q) for t, m in zip(terms, masks))

        d = full[:, order[rows]]
        first, second = invariant_derivatives(density, invariants(d))
        return None if everywhere else rows, invariant_blocks(d, weights[rows], first, second)

    def _traced_blocks(self, traced: list, densities: list, derivs: torch.Tensor,
                       order: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor]:
        """Block Hessians of the local terms without a closed form, by autograd: rows, blocks (K, 18, 18).

        Where every such term names its ``support(params)`` (the points where its density can be
        non-zero, as the leading-edge band does), the blocks are differentiated at the union of the
        supports only, whose rows (K,) in element order are returned, and are zero elsewhere; otherwise
        at every point, in element order, with rows None.  ``derivs`` (6, N, 3) is D in point order,
        ``order`` (N,) the element order (optim.hessian.element_points).
        """
        mem, basis = self.membrane, self.membrane.basis
        params, weights = basis.params[order], basis.param_weights[order]
        everywhere = any(not hasattr(t, "support") for t in traced + densities)
        if everywhere:
            inverse = torch.argsort(order)

            def energy(d):  # d (6, N, 3) in element order
                geo = mem.geometry_from_periodic(d[:, inverse])
                inputs = EnergyInputs(geometry=geo, frozen_geometry=self.frozen_geometry)
                return sum(t(inputs) for t in traced) + sum(f(geo) for f in densities)

            return None, block_hessians(energy, derivs[:, order])
        inside = torch.zeros_like(params[:, 0], dtype=torch.bool)
        for t in traced + densities:
            inside = inside | t.support(params)
        rows = torch.nonzero(inside).reshape(-1)
        s = params[rows]

        def energy_inside(d):  # d (6, K, 3) at the support's points
            geo = geometry_from_derivatives(mem._with_affine(d, s[:, 0]), s, weights[rows])
            inputs = EnergyInputs(geometry=geo, frozen_geometry=self.frozen_geometry)
            return sum(t(inputs) for t in traced) + sum(f(geo) for f in densities)

        if not rows.numel():
            return rows, derivs.new_zeros(0, 18, 18)
        return rows, block_hessians(energy_inside, derivs[:, order[rows]])

    def preconditioner(self, shift: float = 1e-6, reduction=None):
        """``apply(v) ~ H^{-1} v``: :meth:`hessian` factorized (``reduction`` (3C, n) maps it to other unknowns)."""
        return self.hessian().factorize(self.membrane.control_points, shift=shift, reduction=reduction)

    def hessian(self) -> HessianApproximation:
        """The sparse projected-Hessian approximation at the current shape (see optim.preconditioner).

        The per-point blocks of the local effects' terms, plus every other effect's share
        (Effect.hessian: sparse PSD matrices and low-rank terms), in the effects' order.
        """
        self.counts["preconditioner"] += 1
        extra, low_rank = [], []
        for effect in self.effects:
            share = effect.hessian(self)
            if share is not None:
                extra += share.matrices
                low_rank += share.low_rank
        return local_hessian(self.membrane, self.local_energy, extra=extra, low_rank=low_rank)

    # ------------------------------------------------------------ diagnostics
    @torch.no_grad()
    def contact_distances(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distances (M,) and unit normals (M, 3) at the frozen contact points (no gradients)."""
        geo = self.contact_geometry()
        return _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images), geo.normals

    @torch.no_grad()
    def obstacle_forces(self) -> dict[str, torch.Tensor]:
        """Per obstacle (M,): the distance d (nm), and each obstacle effect's force on the membrane (pN, > 0 pushes)."""
        d = self.distances()  # at the frozen contact points: no geometry of the whole surface needed
        out = {"distance": d}
        for effect in self.effects:
            force = effect.obstacle_forces(self, d)
            if force is not None:
                out[effect.name] = force
        return out

    def net_obstacle_forces(self) -> torch.Tensor:
        """(M,) the sum of the effects' forces of each obstacle on the membrane (pN, > 0 pushes)."""
        forces = self.obstacle_forces()
        total = torch.zeros_like(forces["distance"])
        for name, force in forces.items():
            if name != "distance":
                total = total + force
        return total
