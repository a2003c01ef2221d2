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
distance search and no frozen shape unless a term reads them.
"""
from __future__ import annotations

import collections
import dataclasses

import torch
from torch import nn

from .. import distance as _distance
from ..energies import AreaGlobal, AreaLocal, Bending, EnergyInputs, EnergySum, Tension
from ..energies.boundary import EdgeHold, RearBoundary
from ..energies.contact import Push, Tether
from ..energies.forces import Volume
from ..energies.regularization import MeshRegularity, TangentialFriction
from ..geometry.basis import point_basis
from ..geometry.surface import Geometry
from ..membrane import Membrane
from ..obstacles import Obstacles
from ..optim.preconditioner import HessianApproximation, isotropic_point_gram, local_hessian, point_gram

#: terms whose energy is a sum of per-point densities of D (see optim.preconditioner)
LOCAL_TERMS = (Bending, AreaLocal, Tension, TangentialFriction, MeshRegularity, Volume)


@dataclasses.dataclass(frozen=True)
class ContactPoints:
    """Frozen contact points of the obstacles.

    Attributes:
        params: (M, 2) parameter points s* of the closest surface points.
        images: (M, 3) obstacle images F - k x_max e_x nearest to them.
        index, phi: (M, 12) and (6, M, 12) basis at s* (cached for the evaluations).
    """

    params: torch.Tensor
    images: torch.Tensor
    index: torch.Tensor
    phi: torch.Tensor


class QuasistaticProblem(nn.Module):
    """Energy terms plus the frozen state of a step.

    Args:
        membrane: the Membrane (for obstacles: ``rule="paper"``, whose quadrature points are the fine grid).
        terms: named energy terms (nn.Modules taking EnergyInputs).
        obstacles: the obstacle buffers, required when a term reads distances.
        points_per_cell: boundary samples per cell edge for terms that read the rear boundary.
    """

    def __init__(self, membrane: Membrane, terms: dict[str, nn.Module], obstacles: Obstacles | None = None,
                 points_per_cell: int = 4):
        super().__init__()
        self.membrane = membrane
        self.energy = EnergySum(**terms)
        self.obstacles = obstacles
        self.requires = self.energy.requires
        if "distances" in self.requires and obstacles is None:
            raise ValueError("a term reads obstacle distances but no obstacles were given")
        self.points_per_cell = points_per_cell
        self.contact: ContactPoints | None = None
        self.frozen_geometry: Geometry | None = None
        self.frozen_boundary = None
        self.counts = collections.Counter()  # evaluations of each term and of each input
        #: second derivatives (and curvatures) only when a term needs them
        self.second_order = any(getattr(t, "needs_second_derivatives", False) for t in self.energy.terms.values())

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
        index, phi = point_basis(mem.grid, s.cpu().double().numpy())
        return ContactPoints(s, images, torch.as_tensor(index, device=pts.device),
                             torch.as_tensor(phi, dtype=pts.dtype, device=pts.device))

    def freeze(self) -> float:
        """Freeze M* and the contact points at the current shape.

        Returns the largest move (nm, in parameter space) of a contact point since the
        last freeze (0 without obstacles, inf at the first freeze).
        """
        with torch.no_grad():
            if "frozen_geometry" in self.requires:
                self.frozen_geometry = self.membrane(second_order=False)
            if "frozen_boundary" in self.requires:
                self.frozen_boundary = self.membrane.boundary(self.points_per_cell)
        new = self.contacts()
        if new is None:
            return 0.0
        old, self.contact = self.contact, new
        if old is None or old.params.shape != new.params.shape:
            return float("inf")
        if new.params.shape[0] == 0:
            return 0.0
        ds = new.params - old.params
        ds[:, 0] = torch.remainder(ds[:, 0] + self.membrane.grid.x_max / 2, self.membrane.grid.x_max) - self.membrane.grid.x_max / 2
        return float(torch.linalg.vector_norm(ds, dim=-1).max())

    def set_friction_reference(self) -> None:
        """Make the current shape the reference of every TangentialFriction term."""
        with torch.no_grad():
            geo = self.membrane(second_order=False)
        for term in self.energy.terms.values():
            if isinstance(term, TangentialFriction):
                term.set_reference(geo)

    @torch.no_grad()
    def follow_engaged_tethers(self, new_points: torch.Tensor) -> int:
        """Move the surface at every engaged tether by its obstacle's coming move; returns how many moved.

        A tether is engaged when it is tethered and 0 < d < d_c = F_max / k at the contact
        point s* (re-projected here).  For an obstacle moving by Delta, the control points of the
        contact's element get the least-norm change that moves r(s*) by Delta,

            Delta X_j = phi_j(s*) Delta / sum_k phi_k(s*)^2,

        so the next solve starts with the tether as stretched as it was (a predictor: the
        minimization then smooths the dent).  This keeps the shape on the branch that
        depends continuously on time (paper, section 2) when an obstacle moves further in
        one step than the tether's cap length.
        """
        tether = self.tether_term()
        if tether is None or self.obstacles is None or not bool(self.obstacles.tethered.any()):
            return 0
        self.freeze()  # contact points of the current shape (a re-parametrization may have moved s*)
        d = self.distances()
        engaged = self.obstacles.tethered & (d > 0) & (d < tether.breaking_distances(d))
        delta = new_points - self.obstacles.points
        engaged &= torch.linalg.vector_norm(delta, dim=-1) > 0
        if not bool(engaged.any()):
            return 0
        phi = self.contact.phi[0][engaged]  # (K, 12) basis values at s*
        index = self.contact.index[engaged]  # (K, 12)
        change = phi[..., None] * (delta[engaged] / (phi**2).sum(-1, keepdim=True))[:, None, :]  # (K, 12, 3)
        flat = self.membrane.control_points.view(-1, 3)
        flat.index_add_(0, index.reshape(-1), change.reshape(-1, 3))
        return int(engaged.sum())

    # ------------------------------------------------------------ evaluation
    def contact_geometry(self) -> Geometry:
        """Differentiable Geometry (M points) of the membrane at the frozen contact points."""
        if self.contact is None:
            self.freeze()
        c = self.contact
        return self.membrane._evaluate_basis(c.index, c.phi, c.params)

    def distances(self, geometry: Geometry | None = None) -> torch.Tensor:
        """Signed distances (M,) at the frozen contact points: (r(s*) - F) . n(s*), > 0 inside."""
        geo = self.contact_geometry()
        return _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images)

    def inputs(self, geometry: Geometry) -> EnergyInputs:
        """EnergyInputs with exactly the fields the terms require."""
        req = self.requires
        fields = {}
        if "boundary" in req:
            fields["boundary"] = self.membrane.boundary(self.points_per_cell)
            self.counts["boundary"] += 1
        if "distances" in req:
            fields["distances"] = self.distances(geometry)
            fields["tethered"] = self.obstacles.tethered
        if "frozen_geometry" in req:
            if self.frozen_geometry is None:
                self.freeze()
            fields["frozen_geometry"] = self.frozen_geometry
        if "frozen_boundary" in req:
            if self.frozen_boundary is None:
                self.freeze()
            fields["frozen_boundary"] = self.frozen_boundary
        return EnergyInputs(geometry=geometry, **fields)

    def forward(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Total energy (pN nm) and its named parts at the current control points."""
        geo = self.membrane(second_order=self.second_order)
        self.counts["geometry"] += 1
        for name in self.energy.terms:
            self.counts[name] += 1
        return self.energy(self.inputs(geo))

    def closure(self):
        """For the optimizer: zero the gradient, evaluate, backpropagate; returns (total, parts)."""
        self.membrane.zero_grad(set_to_none=True)
        total, parts = self()
        total.backward()
        return total.detach(), {k: v.detach() for k, v in parts.items()}

    # ------------------------------------------------------------ preconditioner
    def local_energy(self, derivs: torch.Tensor) -> torch.Tensor:
        """Sum of the local terms as a function of the periodic derivatives D (6, N, 3)."""
        geo = self.membrane.geometry_from_periodic(derivs)
        local = [t for t in self.energy.terms.values() if isinstance(t, LOCAL_TERMS)]
        if not local:
            return 0.0 * derivs.sum()
        inputs = EnergyInputs(geometry=geo, frozen_geometry=self.frozen_geometry)
        return torch.stack([t(inputs) for t in local]).sum()

    def preconditioner(self, shift: float = 1e-6, reduction=None):
        """``apply(v) ~ H^{-1} v``: :meth:`hessian` factorized (``reduction`` (3C, n) maps it to other unknowns)."""
        return self.hessian().factorize(self.membrane.control_points, shift=shift, reduction=reduction)

    def hessian(self) -> HessianApproximation:
        """The sparse projected-Hessian approximation at the current shape (see optim.preconditioner).

        Besides the local terms it includes the local part of the rear-boundary penalty,
        2 mu_rear sum_k w_k (phi_k phi_k^T) kron (d d^T), the exact Hessian of the edge hold,
        2 mu_edge sum_k w0_k (phi_k phi_k^T) kron I, the rank-one Gauss-Newton
        part 2 mu_area (dA/dX)(dA/dX)^T of the global area penalty, and the Gauss-Newton
        blocks of the active contacts (2 mu_push, or k for a stretched tether, times
        (phi phi^T) kron (n n^T) at the contact point).
        """
        self.counts["preconditioner"] += 1
        extra, low_rank = [], []
        for term in self.energy.terms.values():
            if isinstance(term, RearBoundary):
                with torch.no_grad():
                    line = self.membrane.boundary(self.points_per_cell)
                params = line.geometry.params.cpu().double().numpy()
                weights = 2 * term.mu_rear * line.weights.cpu().double().numpy()
                extra.append(point_gram(self.membrane.grid, params, weights, term.direction.cpu().double().numpy()))
            if isinstance(term, EdgeHold):
                with torch.no_grad():
                    line = self.membrane.boundary(self.points_per_cell)
                params = line.geometry.params.cpu().double().numpy()
                weights = 2 * term.mu_edge * term.ref_weights.cpu().double().numpy()
                extra.append(isotropic_point_gram(self.membrane.grid, params, weights))
            if isinstance(term, AreaGlobal):
                x = self.membrane.control_points
                with torch.enable_grad():
                    (grad,) = torch.autograd.grad(self.membrane().area, x)
                low_rank.append((2 * term.mu_area) ** 0.5 * grad.reshape(-1))
            if isinstance(term, (Push, Tether)):
                with torch.no_grad():
                    geo = self.contact_geometry()
                    d = _distance.normal_plane_distance(geo.points, geo.normals, self.contact.images)
                if isinstance(term, Push):
                    weight = torch.where(d < 0, 2 * term.mu_push, 0.0)
                else:  # the spring acts while 0 < d < d_c on tethered obstacles
                    active = self.obstacles.tethered & (d > 0) & (d < term.breaking_distances(d))
                    weight = torch.where(active, term.mu_tether, 0.0)
                if bool((weight > 0).any()):
                    extra.append(point_gram(self.membrane.grid, self.contact.params.cpu().double().numpy(),
                                            weight.cpu().double().numpy(), geo.normals.cpu().double().numpy()))
        return local_hessian(self.membrane, self.local_energy, extra=extra, low_rank=low_rank)

    # ------------------------------------------------------------ diagnostics
    def obstacle_forces(self) -> dict[str, torch.Tensor]:
        """Per obstacle (M,): distance d (nm), push force 2 mu_push d_- and tether tension k d_+ (pN)."""
        with torch.no_grad():
            geo = self.membrane()
            d = self.distances(geo)
            out = {"distance": d, "push": torch.zeros_like(d), "tether": torch.zeros_like(d)}
            for term in self.energy.terms.values():
                if isinstance(term, Push):
                    out["push"] = 2 * term.mu_push * torch.clamp(-d, min=0.0)
                if isinstance(term, Tether):
                    out["tether"] = term.force(d, self.obstacles.tethered)
        return out

    def tether_term(self) -> Tether | None:
        return next((t for t in self.energy.terms.values() if isinstance(t, Tether)), None)
