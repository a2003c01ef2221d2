"""The rear boundary in a plane normal to d (section 3.1, Penalty 3; d = (0, cos w, sin w) in section 5.1)."""
from __future__ import annotations

import numpy as np
import scipy.sparse
import torch
from pydantic import Field

from ..config import Config, Direction, Positive
from ..energies import RearBoundary
from ..geometry.basis import point_basis
from ..optim.preconditioner import point_gram
from .base import Effect, HessianShare, register_effect


class RearConfig(Config):
    """[effects.rear]: mu_rear in pN/nm^2 (Table 1: 1e2); direction d, non-zero, stored as given."""

    mu_rear: Positive = Field(description="weight of the penalty mu_rear int (r . d - mean)^2 ds holding both "
                                          "rear lines (s2 = 0 and s2 = L2) in one plane normal to d, pN/nm^2 "
                                          "(Table 1: 1e2)")
    direction: Direction = Field((0.0, 1.0, 0.0), description="the normal d of that plane, non-zero (normalised "
                                                              "when used)")



@register_effect
class RearEffect(Effect):
    """mu_rear int (r . d - mean)^2 ds over both rear lines."""

    name = "rear"
    Config = RearConfig

    def build(self, context):
        return {"rear": RearBoundary(self.config.mu_rear, self.config.direction)}

    def _line_basis(self, problem, params: np.ndarray):
        """point_basis at the rear lines' samples, kept while they stay (they are fixed in s)."""
        key = (params.shape, params.tobytes())
        if getattr(self, "_basis_key", None) != key:
            self._basis_key, self._basis = key, point_basis(problem.membrane.grid, params)
        return self._basis

    def _gram(self, problem, line) -> scipy.sparse.csc_matrix:
        """2 mu_rear sum_k w_k (phi_k phi_k^T) kron (d d^T) at the samples of ``line``."""
        params = line.geometry.params.cpu().double().numpy()
        weights = 2 * self.config.mu_rear * line.weights.cpu().double().numpy()
        direction = self.term.direction.cpu().double().numpy()
        return point_gram(problem.membrane.grid, params, weights, direction, basis=self._line_basis(problem, params))

    def hessian(self, problem) -> HessianShare:
        """The local part 2 mu_rear sum_k w_k (phi_k phi_k^T) kron (d d^T) of the penalty."""
        with torch.no_grad():
            line = problem.membrane.boundary(problem.points_per_cell)
        return HessianShare(matrices=[self._gram(problem, line)])

    def exact_hessian(self, problem) -> HessianShare:
        """2 mu_rear [sum_k w_k (phi_k phi_k^T) kron (d d^T) - u u^T / W], u = sum_k w_k phi_k kron d.

        With h_k = r(s_k) . d and the mean m = sum_k w_k h_k / W (W = sum_k w_k), the penalty
        mu_rear sum_k w_k (h_k - m)^2 has the Hessian 2 mu_rear (diag(w) - w w^T / W) in h: a
        common move of both rear lines along d costs nothing.  The length weights w_k are held
        (their change with the shape enters with (h_k - m), which vanishes for a planar rear).
        """
        with torch.no_grad():
            line = problem.membrane.boundary(problem.points_per_cell)
        share = HessianShare(matrices=[self._gram(problem, line)])
        grid = problem.membrane.grid
        index, phi = self._line_basis(problem, line.geometry.params.cpu().double().numpy())  # (B, 12), (6, B, 12)
        w = line.weights.cpu().double().numpy()
        direction = self.term.direction.cpu().double().numpy()
        u = np.zeros((grid.num_control, 3))
        np.add.at(u, index.reshape(-1), (w[:, None] * phi[0]).reshape(-1)[:, None] * direction)
        u = scipy.sparse.csc_matrix(u.reshape(-1, 1))
        share.matrices.append(-(2 * self.config.mu_rear / w.sum()) * (u @ u.T))
        return share
